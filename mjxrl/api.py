"""The Python API: configure, train and use a policy without the CLI (docs/api.md).

```
import mjxrl
cfg = mjxrl.Config.from_preset(env="point", algo="sac", overrides={"train.num_seeds": 2})
run = mjxrl.trainer(cfg)                      # in memory; out="runs/x" also writes the run files
run.eval_steps, run.eval_returns            # [N], [N, seeds]
params, act_fn = run.policy(seed=0)         # act_fn(params, obs) -> action, pure and jittable
params, act_fn = mjxrl.load_policy("runs/x")  # the same from a run directory
```

``train`` is the function behind ``mjxrl train``: with ``out`` it is one ``session.train`` (the run
directory, checkpoints, SIGINT/SIGTERM stop, progress), without it one ``trainer.run`` of the same
program with no files. Either way the results are the same for the same config (same seeds, same
backend): the files are written beside the computation, never into it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from .config import Config, ConfigError


class Callback(Protocol):
    """What ``train(callbacks=...)`` calls; implement either method (or both).

    ``on_chunk(env_steps, row, steps_per_s)``: after every chunk (``train.log_interval`` env steps per
    seed); ``row`` maps each train.csv metric to a host array [seeds]. ``on_eval(env_steps, result)``:
    after every evaluation; ``result["returns"]`` and ``["lengths"]`` are [seeds, episodes].
    """

    def on_chunk(self, env_steps: int, row: dict[str, np.ndarray], steps_per_s: float) -> None: ...

    def on_eval(self, env_steps: int, result: dict[str, np.ndarray]) -> None: ...


class TrainingStopped(RuntimeError):
    """``train`` ended before ``train.num_env_steps``: a signal (the run checkpointed and can be
    resumed: ``mjxrl train --resume OUT``) or an unsafe state (NaN learner, overflowed buffers)."""

    def __init__(self, message: str, run: Run | None = None):
        super().__init__(message)
        self.run = run


@dataclasses.dataclass
class Run:
    """A finished training run: its config, final state and what it measured (host arrays)."""

    config: Config
    out: str | None  # the run directory (None: trained in memory, no files)
    state: Any  # the final TrainState, leaves with a leading seed axis
    evals: list[dict[str, Any]]  # per evaluation: env_steps, returns / lengths [seeds, episodes], ...
    rows: list[tuple[int, dict[str, np.ndarray]]]  # per chunk: (env_steps, train.csv metrics [seeds])
    components: Any = dataclasses.field(default=None, repr=False)  # trainer.Components of the config

    @property
    def params(self) -> Any:
        """The learners of every seed (``LearnerState``: actor, critics, ...; leading seed axis)."""
        return self.state.learner

    @property
    def eval_steps(self) -> np.ndarray:
        """[N] env steps per seed of each evaluation."""
        return np.asarray([e["env_steps"] for e in self.evals], np.int64)

    @property
    def eval_returns(self) -> np.ndarray:
        """[N, seeds] each evaluation's mean return over its episodes (eval.csv's return_mean)."""
        if not self.evals:
            return np.zeros((0, self.config.train.num_seeds))
        return np.stack([np.asarray(e["returns"]).mean(axis=-1) for e in self.evals])

    @property
    def metrics(self) -> dict[str, np.ndarray]:
        """train.csv's metrics as arrays [chunks, seeds], plus ``env_steps`` [chunks]."""
        out: dict[str, np.ndarray] = {"env_steps": np.asarray([s for s, _ in self.rows], np.int64)}
        for name in self.rows[0][1] if self.rows else ():
            out[name] = np.stack([np.asarray(row[name]) for _, row in self.rows])
        return out

    def policy(self, seed: int = 0, deterministic: bool = True) -> tuple[Any, Callable]:
        """``(params, act_fn)`` of seed index ``seed`` (as ``mjxrl.load_policy`` gives for a run
        directory): ``act_fn(params, obs, key=None)`` returns actions in env units."""
        import jax

        from .policy import check_seed, make_act_fn, policy_params

        check_seed(self.config, seed)
        learner = jax.tree.map(lambda x: x[seed], self.state.learner)
        return policy_params(learner), make_act_fn(self.components.algo, deterministic)


class _Recorder:
    def __init__(self, callbacks: Sequence[Any], progress_fn: Callable | None):
        self.callbacks, self.progress_fn = list(callbacks), progress_fn
        self.rows: list[tuple[int, dict[str, np.ndarray]]] = []

    def on_chunk(self, env_steps: int, row: dict, sps: float) -> None:
        self.rows.append((env_steps, row))
        for cb in self.callbacks:
            if hasattr(cb, "on_chunk"):
                cb.on_chunk(env_steps, row, sps)

    def on_eval(self, env_steps: int, result: dict) -> None:
        for cb in self.callbacks:
            if hasattr(cb, "on_eval"):
                cb.on_eval(env_steps, result)
        if self.progress_fn is not None:  # Brax's progress_fn(num_steps, metrics)
            means = np.asarray(result["returns"]).mean(axis=-1)
            self.progress_fn(
                env_steps,
                {"eval/episode_reward": float(means.mean()), "eval/episode_reward_std": float(means.std())},
            )


def train(
    config: Config,
    out: str | None = None,
    *,
    callbacks: Sequence[Any] = (),
    progress_fn: Callable[[int, dict[str, float]], None] | None = None,
    overwrite: bool = False,
    init_from: str | None = None,
    quiet: bool = True,
) -> Run:
    """Train ``config`` (``Config.from_preset``) and return the ``Run``.

    ``out``: write the run directory there as ``mjxrl train --out`` does (config.json, eval.csv,
    train.csv, run.json, checkpoints; refuses an occupied directory unless ``overwrite``), else train
    in memory and write nothing. ``callbacks``: ``Callback`` objects; ``progress_fn(env_steps,
    metrics)``: Brax-style, after every evaluation, with ``eval/episode_reward`` (mean over seeds of
    each seed's mean return) and ``eval/episode_reward_std``. ``init_from``: a run directory whose
    newest learner starts this run (``--init-from``; needs ``out``). ``quiet=False`` prints the CLI's
    progress lines to stderr. Raises ConfigError for bad settings and ``TrainingStopped`` when the run
    ended early (signal, NaN); its ``.run`` holds what had been computed.
    """
    if not isinstance(config, Config):
        raise ConfigError(
            f"train(config=...) takes an mjxrl.Config (e.g. mjxrl.Config.from_preset(env='point')), "
            f"not {type(config).__name__}"
        )
    rec = _Recorder(callbacks, progress_fn)
    if out is None:
        if init_from is not None:
            raise ConfigError("train(init_from=...) needs out=DIR: a warm start is recorded in the run files")
        from . import trainer
        from .program import set_matmul_precision

        set_matmul_precision(config.train.matmul_precision)
        program = trainer.compile_program(config)
        state, evals = trainer.run(config, on_chunk=rec.on_chunk, on_eval=rec.on_eval, program=program)
        return Run(config, None, state, evals, rec.rows, program.components)
    from . import session, trainer

    outcome = session.train(
        config, out, init_from=init_from, overwrite=overwrite, quiet=quiet, callbacks=[rec]
    )
    run = Run(config, outcome.out, outcome.state, outcome.evals or [], rec.rows, trainer.build(config))
    if outcome.unsafe:
        raise TrainingStopped(f"training stopped: {outcome.error}", run)
    if outcome.signum is not None:
        raise TrainingStopped(
            f"training stopped by signal {outcome.signum} at a checkpoint; continue with: mjxrl train "
            f"--resume {outcome.out}",
            run,
        )
    return run
