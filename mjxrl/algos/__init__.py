"""Online learners on one shared actor-critic update, registered, not listed.

A *learner* is a module of this package with a module-level ``LEARNER = base.Learner(name,
config_cls, make)`` (``sac``: tanh-Gaussian actor with adaptive temperature; ``dpg``: the
deterministic actors); modules are found on first use, so a new learner is one new module. An
*algo* is a preset, ``configs/algo/<algo>.toml``, that names its learner (``learner = "sac"``, or
inherited through ``extends``) and sets its fields (thesis Table 3.1 and the cited papers): AQE,
REDQ and TQC are presets of ``sac``; DDPG, TD3, SOP of ``dpg``.
"""

from __future__ import annotations

import importlib
import importlib.resources
import pkgutil
import tomllib

from ._action import ActionSpace
from .actor_critic import ActorSpec, Algorithm, CriticSpec, LearnerState
from .base import Learner, LearnerConfig

__all__ = [
    "ActionSpace",
    "ActorSpec",
    "Algorithm",
    "CriticSpec",
    "Learner",
    "LearnerConfig",
    "LearnerState",
    "learner_of",
    "learners",
    "list_algos",
    "make",
]

_LEARNERS: dict[str, Learner] = {}


def learners() -> dict[str, Learner]:
    """Every registered learner by name (imports each module of this package once)."""
    if not _LEARNERS:
        found = {}
        for info in pkgutil.iter_modules(__path__):
            if info.name.startswith("_"):
                continue
            module = importlib.import_module(f"{__name__}.{info.name}")
            learner = getattr(module, "LEARNER", None)
            if isinstance(learner, Learner):
                if learner.name in found:
                    raise RuntimeError(f"two modules register the learner {learner.name!r}")
                found[learner.name] = learner
        _LEARNERS.update(found)
    return dict(_LEARNERS)


def _preset_files() -> dict[str, str]:
    root = importlib.resources.files("mjxrl.configs").joinpath("algo")
    return {r.name[: -len(".toml")]: r.read_text() for r in root.iterdir() if r.name.endswith(".toml")}


def _declared_learner(name: str, texts: dict[str, str], seen: tuple = ()) -> str | None:
    """The ``learner`` a preset declares, or inherits through ``extends``; None if neither."""
    if name not in texts or name in seen:
        return None
    raw = tomllib.loads(texts[name])
    if "learner" in raw:
        return str(raw["learner"])
    return _declared_learner(raw["extends"], texts, (*seen, name)) if "extends" in raw else None


def algo_learners() -> dict[str, str]:
    """algo preset name -> its learner's name, for every shipped preset that names a registered
    learner."""
    texts, known = _preset_files(), learners()
    out = {}
    for name in texts:
        learner = _declared_learner(name, texts)
        if learner in known:
            out[name] = learner
    return out


def list_algos() -> list[str]:
    """Algo (preset) names, sorted."""
    return sorted(algo_learners())


def learner_of(algo: str) -> Learner:
    """The registered learner of the algo preset ``algo`` (ValueError naming the valid ones)."""
    table = algo_learners()
    if algo not in table:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(sorted(table))}")
    return learners()[table[algo]]


def make(cfg: LearnerConfig, space: ActionSpace) -> Algorithm:
    """Build the learner whose config ``cfg`` is, for actions in ``space``."""
    for learner in learners().values():
        if type(cfg) is learner.config_cls:
            return learner.make(cfg, space)
    raise ValueError(f"{type(cfg).__name__} is the config of no registered learner")
