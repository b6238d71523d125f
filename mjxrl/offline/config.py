"""Offline run configuration: ``OfflineConfig``, the learner's own config, ``--set`` overrides, epochs.

``--set KEY=VALUE`` sets an ``OfflineConfig`` field; ``--set algo.KEY=VALUE`` sets a field of the
learner's config dataclass (``OfflineSpec.config_cls``). Both are strict, as the online configs
(mjxrl.config): an unknown key or a bad value is a ``ConfigError`` naming the valid keys/choices.

Epoch arithmetic (thesis 5.3.2): one epoch is ``dataset.size`` samples, i.e. ``size / batch_size``
updates; evaluations every ``eval_interval_epochs`` (rounded to whole updates).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from ..config import ConfigError, _build, _f, merge, parse_set, to_dict
from .registry import OFFLINE_ALGOS, get

#: Mini-batch size of a learner whose config has no ``batch_size`` field (and ``batch_size = 0``).
DEFAULT_BATCH_SIZE = 256


@dataclass(frozen=True)
class OfflineConfig:
    """One offline run: which data, which learner, how long, how it is evaluated and scored."""

    dataset: str = _f("", "dataset file (Minari / D4RL HDF5, read by mjxrl.offline.io.load)")
    env: str = _f(
        "",
        "env of the evaluations when the dataset's metadata names none (a D4RL file); empty = the "
        "metadata's env; given and the metadata names another: refused",
    )
    algo: str = _f("bail", "offline learner", choices=tuple(sorted(OFFLINE_ALGOS)))
    seeds: int = _f(1, "independent runs vmapped in one program (thesis: 5)", minimum=1)
    seed: int = _f(0, "seed of the first run; seeds are seed, seed+1, ...", minimum=0)
    epochs: float = _f(
        100.0, "training length in epochs; 1 epoch = dataset.size samples (thesis 5.3.2: 100)", minimum=0.0
    )
    batch_size: int = _f(
        0, f"mini-batch size (0 = the learner's own batch_size field, else {DEFAULT_BATCH_SIZE})", minimum=0
    )
    eval_interval_epochs: float = _f(
        0.5, "epochs between evaluations of the deterministic policy (thesis: 0.5)", minimum=0.0
    )
    eval_episodes: int = _f(10, "episodes per evaluation (thesis: 10)", minimum=1)
    score_evals: int = _f(
        10,
        "the score averages each seed's last this many evaluations (thesis: 10, epochs 95.5-100)",
        minimum=1,
    )
    out: str = _f("", "run directory (default runs/offline-ALGO-TIMESTAMP)")


class Schedule(NamedTuple):
    """Static lengths of a run (host numbers): updates per evaluation and how many evaluations."""

    batch_size: int
    updates_per_epoch: float  # dataset.size / batch_size (an epoch is dataset.size samples)
    updates_per_eval: int
    num_evals: int

    @property
    def total_updates(self) -> int:
        return self.updates_per_eval * self.num_evals

    def epoch(self, updates: int) -> float:
        """Epochs (dataset passes in samples) done after ``updates`` updates."""
        return updates / self.updates_per_epoch


def updates_per_epoch(dataset_size: int, batch_size: int) -> float:
    """Updates in one epoch of ``dataset_size`` samples: ``dataset_size / batch_size`` (maybe fractional)."""
    return dataset_size / batch_size


def batch_size_of(cfg: OfflineConfig, algo_cfg: Any) -> int:
    """``cfg.batch_size``, or the learner config's ``batch_size``, or ``DEFAULT_BATCH_SIZE``."""
    return cfg.batch_size or int(getattr(algo_cfg, "batch_size", DEFAULT_BATCH_SIZE))


def schedule(cfg: OfflineConfig, algo_cfg: Any, dataset_size: int) -> Schedule:
    """Updates per evaluation and the number of evaluations of ``cfg`` on a dataset.

    An evaluation interval of ``eval_interval_epochs * dataset_size`` samples is rounded to whole
    mini-batches; ConfigError when it is shorter than one mini-batch or the rounding changes the
    run's length by more than 1% (it would not be the number of epochs asked for).
    """
    batch = batch_size_of(cfg, algo_cfg)
    per_epoch = updates_per_epoch(dataset_size, batch)
    exact = per_epoch * cfg.eval_interval_epochs
    if exact < 1:
        raise ConfigError(
            f"an evaluation every eval_interval_epochs={cfg.eval_interval_epochs:g} epoch is "
            f"{exact * batch:g} samples of this {dataset_size}-row dataset, less than one mini-batch of "
            f"{batch}; valid: batch_size <= {int(dataset_size * cfg.eval_interval_epochs)} "
            "(--set batch_size=B) or a larger eval_interval_epochs"
        )
    if abs(round(exact) - exact) > 0.01 * exact:
        raise ConfigError(
            f"an evaluation every eval_interval_epochs={cfg.eval_interval_epochs:g} epoch is {exact:g} "
            f"mini-batches of {batch} on this {dataset_size}-row dataset; {round(exact)} per evaluation "
            f"would run {round(exact) * num_evals(cfg) / per_epoch:g} epochs instead of {cfg.epochs:g}. "
            "valid: a batch_size (--set batch_size=B) or eval_interval_epochs that gives a whole number"
        )
    return Schedule(batch, per_epoch, round(exact), num_evals(cfg))


def num_evals(cfg: OfflineConfig) -> int:
    """Evaluations in the run: ``epochs / eval_interval_epochs``."""
    return round(cfg.epochs / cfg.eval_interval_epochs)


def resolve(
    algo: str | None = None, sets: list[str] | tuple = (), **fields: Any
) -> tuple[OfflineConfig, Any]:
    """Validated ``(OfflineConfig, learner config)`` from ``--set`` items and explicit fields.

    ``fields`` (e.g. from CLI flags: ``dataset``, ``seeds``, ``epochs``, ``out``) win over ``--set``;
    a ``None`` value is ignored. ``algo`` names the learner (default ``OfflineConfig.algo``).
    """
    top: dict[str, Any] = {}
    learner: dict[str, Any] = {}
    for item in sets:
        raw = parse_set(item)
        sub = raw.pop("algo", None)
        if isinstance(sub, dict):
            learner = merge(learner, sub)
        elif sub is not None:
            raw["algo"] = sub
        top = merge(top, raw)
    top.update({k: v for k, v in fields.items() if v is not None})
    if algo is not None:
        top["algo"] = algo
    cfg = _build(OfflineConfig, top, "")
    try:
        spec = get(cfg.algo)
    except ImportError as e:
        raise ConfigError(f"offline algo {cfg.algo!r} is registered but cannot be imported ({e})") from None
    algo_cfg = _build(spec.config_cls, learner, "algo.")
    validate(cfg, algo_cfg)
    return cfg, algo_cfg


def validate(cfg: OfflineConfig, algo_cfg: Any) -> None:
    """Cross-field checks; ConfigError names the fields and what is valid."""
    if cfg.env:
        from ..envs import list_envs

        if cfg.env not in list_envs():
            raise ConfigError(f"unknown env {cfg.env!r} (--env); valid: {', '.join(list_envs())}")
    if cfg.epochs <= 0 or cfg.eval_interval_epochs <= 0:
        raise ConfigError(
            f"epochs={cfg.epochs:g} and eval_interval_epochs={cfg.eval_interval_epochs:g} must be > 0"
        )
    evals = cfg.epochs / cfg.eval_interval_epochs
    if evals < 0.5 or not math.isclose(evals, round(evals), rel_tol=0, abs_tol=1e-6):
        raise ConfigError(
            f"epochs={cfg.epochs:g} must be a positive multiple of eval_interval_epochs="
            f"{cfg.eval_interval_epochs:g}"
        )
    envelope = getattr(algo_cfg, "envelope_epochs", None)
    if envelope is not None and envelope >= cfg.epochs:
        raise ConfigError(
            f"{cfg.algo} first fits its upper envelope for algo.envelope_epochs={envelope:g} epochs and "
            f"only then trains the policy, so epochs={cfg.epochs:g} (--epochs) leaves no policy epochs; "
            "valid: algo.envelope_epochs < epochs. The thesis runs 50 envelope epochs of 100; to keep "
            f"that share in a run of {cfg.epochs:g} epochs add --set algo.envelope_epochs="
            f"{cfg.epochs / 2:g}, or give --epochs > {envelope:g}"
        )


def run_config_dict(cfg: OfflineConfig, algo_cfg: Any, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """The resolved run as one JSON-safe dict (config.json): offline fields, learner, env, dataset."""
    meta = meta or {}
    out: dict[str, Any] = {
        "offline": to_dict(cfg),
        "algo": {"name": cfg.algo, **to_dict(algo_cfg)},
        "env": {"name": meta.get("env", "?"), "config": _json_safe(meta.get("env_config", {}))},
        "dataset": {k: _json_safe(v) for k, v in meta.items() if k not in ("env", "env_config")},
    }
    return out


def _json_safe(x: Any) -> Any:
    """Numbers, strings, lists and dicts as themselves; numpy scalars as numbers; anything else as text."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return to_dict(x)
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return x
    if isinstance(x, (int, float)):
        return x if not (isinstance(x, float) and not math.isfinite(x)) else str(x)
    if hasattr(x, "ndim") and getattr(x, "ndim", 1) == 0:
        return _json_safe(x.item())
    if hasattr(x, "shape"):
        return f"<array shape={tuple(x.shape)} dtype={getattr(x, 'dtype', '?')}>"
    return str(x)
