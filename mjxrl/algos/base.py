"""The learner contract: every online learner is a config dataclass plus a make function.

``LearnerConfig`` holds what the shared loop (``mjxrl.trainer``) reads of any learner: its name,
network widths, discount, update-to-data ratio and start-up schedule. A learner subclasses it
with its own fields and registers ``Learner(name, config_cls, make)`` from its module (as a
module-level ``LEARNER``); ``mjxrl.algos`` finds every such module of the package on first use,
so adding a learner edits no shared file. An *algo* is a TOML preset (``configs/algo/<algo>.toml``)
that names its learner (``learner = "sac"``) and sets its fields: AQE, REDQ and TQC are presets
of the ``sac`` learner, TD3 and SOP of ``dpg``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

from ..schema import ConfigError, _f


@dataclass(frozen=True)
class LearnerConfig:
    """Learner hyper-parameters the shared loop reads (each learner adds its own fields)."""

    #: The registered learner this config class belongs to (set by each learner's subclass).
    learner: ClassVar[str] = ""

    name: str = _f("sac", "algo preset (`mjxrl list` shows them)")
    hidden_sizes: tuple = _f((256, 256), "hidden units per layer of every network (actor and critics)")
    gamma: float = _f(0.99, "discount factor", minimum=0.0, maximum=1.0, vmappable=True)
    utd_ratio: int = _f(1, "gradient updates per collected transition, per seed", minimum=1)
    warmup_steps: int = _f(10_000, "env steps of uniform-random actions before the policy acts", minimum=0)
    update_after: int = _f(1_000, "env steps collected before the first gradient update", minimum=1)

    def check(self) -> None:
        """Cross-field checks of this learner's values; ConfigError names the fields and what is valid."""
        if len(self.hidden_sizes) < 1 or min(self.hidden_sizes) < 1:
            raise ConfigError(
                f"algo.hidden_sizes={self.hidden_sizes} must be a non-empty list of positive ints"
            )


class Learner(NamedTuple):
    """A registered online learner: ``make(cfg, space) -> Algorithm`` for ``cfg: config_cls``."""

    name: str
    config_cls: type
    make: Callable[[Any, Any], Any]
    summary: str = ""
