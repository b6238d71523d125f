"""Weights & Biases tracking of a run (``train.wandb = PROJECT``; ``mjxrl train --wandb PROJECT``).

One W&B run per run directory, beside its files (never instead of them): the resolved config as the
W&B config, every train.csv row as ``train/<metric>`` and every eval.csv row as ``eval/<stat>``, each
per seed (``seed<S>/...``) and as the mean over seeds, at ``env_steps`` (offline runs: ``updates``).
``run.json`` and ``config.json`` are attached as files when the writer closes. The W&B run id is
kept in ``RUN_DIR/wandb_id``, so a resumed run (``--resume``) continues the same W&B run.

``train.wandb_mode``: ``online`` (W&B's servers), or ``offline`` (no network: W&B writes
``RUN_DIR/wandb/`` and ``wandb sync RUN_DIR/wandb/offline-run-*`` uploads it later). wandb is an
optional extra: ``pip install 'mjxrl[wandb]'``.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np


class TrackingError(RuntimeError):
    """W&B tracking cannot start (wandb is not installed, or its init failed); says what to do."""


def require_wandb(project: str) -> None:
    """TrackingError now (before anything compiles) if ``train.wandb`` is set and wandb is missing."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise TrackingError(
            f"train.wandb={project!r} needs the wandb package: pip install 'mjxrl[wandb]' (or leave "
            "train.wandb empty; eval.csv, train.csv and train.tensorboard work without it)"
        ) from None


class WandbTracker:
    """Logs a ``RunWriter``'s rows to one W&B run (see the module docstring)."""

    def __init__(
        self,
        out_dir: str,
        project: str,
        config: dict[str, Any],
        labels: list[dict[str, Any]],
        mode: str = "online",
        resume: bool = False,
    ):
        require_wandb(project)
        import wandb

        self.out_dir, self.labels = out_dir, labels
        id_file = os.path.join(out_dir, "wandb_id")
        run_id = None  # a new run (also one that --overwrite replaced) starts a new W&B run
        if resume and os.path.exists(id_file):
            with open(id_file) as f:
                run_id = f.read().strip() or None
        if run_id is None:
            run_id = wandb.util.generate_id()
            with open(id_file, "w") as f:
                f.write(run_id + "\n")
        try:
            self.run = wandb.init(
                project=project,
                name=os.path.basename(os.path.abspath(out_dir)),
                id=run_id,
                resume="allow" if resume else None,
                config=config,
                dir=out_dir,
                mode=mode,
            )
        except Exception as e:  # network, credentials, ...: the run itself must not be lost
            raise TrackingError(
                f"wandb.init failed ({type(e).__name__}: {e}); with no network use "
                "--set train.wandb_mode=offline (then `wandb sync`), or leave train.wandb empty"
            ) from None

    def _names(self) -> list[str]:
        return ["_".join(f"{k}{v}" for k, v in lab.items()) for lab in self.labels]

    def log_train(self, step: int, row: dict[str, np.ndarray], rate: float, rate_name: str) -> None:
        data: dict[str, float] = {f"train/{rate_name}": float(rate)}
        for k, values in row.items():
            values = np.asarray(values, np.float64).reshape(-1)
            finite = values[np.isfinite(values)]
            if finite.size:
                data[f"train/{k}"] = float(finite.mean())
            for name, v in zip(self._names(), values):
                if math.isfinite(v):
                    data[f"{name}/train/{k}"] = float(v)
        self.run.log(data, step=int(step))

    def log_eval(self, step: int, rows: list[dict[str, Any]], stats: tuple[str, ...]) -> None:
        data: dict[str, float] = {}
        for k in stats:
            values = np.asarray([r[k] for r in rows if k in r], np.float64)
            finite = values[np.isfinite(values)]
            if finite.size:
                data[f"eval/{k}"] = float(finite.mean())
                if k == "return_mean":
                    data["eval/return_mean_std_over_seeds"] = float(finite.std())
            for name, v in zip(self._names(), values):
                if math.isfinite(v):
                    data[f"{name}/eval/{k}"] = float(v)
        self.run.log(data, step=int(step))

    def close(self) -> None:
        if self.run is None:
            return
        for name in ("config.json", "run.json"):
            path = os.path.join(self.out_dir, name)
            if os.path.exists(path):
                self.run.save(path, base_path=self.out_dir, policy="now")
        self.run.finish()
        self.run = None
