"""The offline trainer: ``jit(vmap over seeds(scan over updates))`` chunks, evaluated between chunks.

Per update, on the device: ``indices = algo.sample_indices(state, key)`` then ``algo.update(state,
dataset, indices, key, step)`` with ``step`` the UNBATCHED run-wide update index (phase switches such
as BAIL's envelope -> imitation are driven by it). One chunk is the ``updates_per_eval`` updates
between two evaluations (0.5 epoch by default; 1 epoch = ``dataset.size`` samples). The host runs the
chunks, evaluates the deterministic policy in the dataset's env (``eval_episodes`` episodes, the
online loop's ``mjxrl.train.make_evaluate``), writes the run files and prints progress. Chunks that
end before ``algo.policy_start`` (BAIL's envelope phase: the policy is still its initialisation) are
not evaluated; the first evaluation is the one at or after it (the thesis' BAIL curves start at
epoch 50), and the last chunk is always evaluated.

The protocol score (thesis 5.3.2): per seed, the mean of its last ``score_evals`` (10) evaluations
(epochs 95.5-100 of 100); reported as mean and (population) std over seeds.

Run directory: ``config.json`` (offline fields, the learner's config, env, dataset metadata),
``eval.csv`` (one row per seed per evaluation), ``train.csv`` (chunk means of the learner's metrics),
``score.json``.
"""

from __future__ import annotations

import csv
import functools
import json
import os
import sys
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any, NamedTuple, TextIO

import jax
import jax.numpy as jnp
import numpy as np

from ..config import ConfigError, merge
from ..envs import PHYSICS_PRESETS
from ..envs import make as make_env
from ..logging import EVAL_COLUMNS, _fmt, _hms, finish_overwrite, prepare_out_dir, undo_overwrite
from ..train import BackgroundCompile, background_compile, make_evaluate, pop_eval_overflow
from .base import Dataset, OfflineAlgorithm
from .config import OfflineConfig, Schedule, run_config_dict, schedule
from .registry import get
from .returns import check_returns, with_dataset_horizon

#: eval.csv columns: the online ones that apply offline (no env steps, no critic), x axis in epochs.
OFFLINE_EVAL_COLUMNS = ["seed", "epoch", "updates", *EVAL_COLUMNS[2:7], "wall_time_s"]


class RunState(NamedTuple):
    """One seed's run: the learner and the key every update's key is folded from."""

    learner: Any
    key: jax.Array


class OfflineResult(NamedTuple):
    """What ``run_offline`` returns: the final state (leading axis = seed), eval rows and the score."""

    state: RunState
    evals: list[dict[str, Any]]
    score: dict[str, Any]
    out_dir: str | None


def seed_keys(cfg: OfflineConfig) -> jax.Array:
    """One root PRNG key per seed: ``PRNGKey(seed + i)``."""
    return jax.vmap(jax.random.PRNGKey)(cfg.seed + jnp.arange(cfg.seeds))


def eval_key(cfg: OfflineConfig, seed_index: int, eval_index: int) -> jax.Array:
    """Evaluation keys are separate from training keys (as mjxrl.train.eval_key)."""
    root = jax.random.PRNGKey(cfg.seed + seed_index)
    return jax.random.fold_in(jax.random.fold_in(root, 0x5EED), eval_index)


def with_env(meta: dict[str, Any], cfg: OfflineConfig) -> dict[str, Any]:
    """``meta`` with ``cfg.env`` (``--env``) as its env, for a dataset whose metadata names none (a
    D4RL file); ConfigError if the metadata names another env. ``cfg.env`` empty: ``meta`` itself."""
    if not cfg.env:
        return meta
    named = meta.get("env")
    if named and named != cfg.env:
        raise ConfigError(
            f"--env {cfg.env}: the dataset {cfg.dataset or ''} was collected in {named!r} (its metadata); "
            f"leave out --env, or give --env {named}"
        )
    return meta if named else {**meta, "env": cfg.env}


def make_eval_env(meta: dict[str, Any]) -> tuple[Any, int]:
    """(raw task, time limit) of the env the dataset was made in, from ``meta["env"]``/``["env_config"]``.

    ``env_config`` is either an ``mjxrl train`` env section (``task``, ``physics``, ``physics_preset``,
    ``episode_length``, ...) or a flat dict of task-config overrides with optional ``physics`` and
    ``episode_length`` keys. The time limit is ``episode_length`` there, else ``meta["episode_length"]``,
    else the task's own.
    """
    name = meta.get("env")
    if not name:
        raise ConfigError(
            "the dataset's metadata names no env (meta['env']; e.g. a D4RL file), so its policies cannot "
            "be evaluated: give --env ENV (the env it was collected in; see `mjxrl list`)"
        )
    raw = dict(meta.get("env_config") or {})
    if any(k in raw for k in ("task", "physics_preset", "num_envs")):
        task = dict(raw.get("task") or {})
        preset = raw.get("physics_preset", "faithful")
        physics = merge(PHYSICS_PRESETS.get(preset, {}), dict(raw.get("physics") or {}))
    else:
        physics = dict(raw.pop("physics", None) or {})
        task = {k: v for k, v in raw.items() if k != "episode_length"}
    try:
        env = make_env(str(name), physics=physics or None, **task)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"dataset env {name!r} with env_config {raw}: {e}") from None
    length = int(raw.get("episode_length") or meta.get("episode_length") or env.episode_length)
    return env, length


def make_chunk(algo: OfflineAlgorithm, sched: Schedule) -> Callable:
    """Per-seed chunk ``(state, dataset, chunk_index) -> (state, row)``; vmap with in_axes (0, None, None).

    ``row`` holds each learner metric's mean over the chunk's updates (NaN-skipping: a phase's
    metrics are NaN outside it).
    """
    length, batch = sched.updates_per_eval, sched.batch_size

    def one(state: RunState, step: jax.Array, dataset: Dataset):
        key_sample, key_update = jax.random.split(jax.random.fold_in(state.key, step))
        indices = algo.sample_indices(state.learner, key_sample, batch)
        learner, metrics = algo.update(state.learner, dataset, indices, key_update, step)
        return state._replace(learner=learner), metrics

    def chunk(state: RunState, dataset: Dataset, chunk_index: jax.Array):
        steps = chunk_index * length + jnp.arange(length, dtype=jnp.int32)
        state, metrics = jax.lax.scan(lambda s, t: one(s, t, dataset), state, steps)
        return state, jax.tree.map(jnp.nanmean, metrics)

    return chunk


def make_evaluate_offline(algo: OfflineAlgorithm, env: Any, horizon: int, episodes: int) -> Callable:
    """Per-seed ``(learner, key) -> {"returns": [E], "lengths": [E]}`` via ``mjxrl.train.make_evaluate``.

    Policies act in [-1, 1] (the Dataset contract); actions are mapped affinely to the env's bounds.
    """
    low, high = np.asarray(env.action_low), np.asarray(env.action_high)
    center, half = jnp.asarray((high + low) / 2), jnp.asarray((high - low) / 2)
    shim = SimpleNamespace(
        # qbias_episodes = 0: no critic to diagnose
        cfg=SimpleNamespace(
            train=SimpleNamespace(eval_episodes=episodes, qbias_episodes=0, qbias_cutoff=1),
            algo=SimpleNamespace(gamma=1.0),
        ),
        train_env=SimpleNamespace(episode_length=horizon),
        env=env,
        algo=SimpleNamespace(act=lambda learner, obs: center + half * algo.act(learner, obs)),
    )
    evaluate = make_evaluate(shim)

    def run(learner, key):
        out = evaluate(learner, key)
        keep = ("returns", "lengths", "physics_overflow")  # the last on warp only (checked, then popped)
        return {k: v for k, v in out.items() if k in keep}

    return run


class Program(NamedTuple):
    """The compiled pieces of an offline run (built once; compiled lazily on first call)."""

    algo: OfflineAlgorithm
    algo_cfg: Any  # the learner config as run (``horizon = 0`` resolved to the eval env's time limit)
    schedule: Schedule
    init: Callable
    chunk: Callable
    evaluate: Callable
    env: Any = None  # the evaluation env (its physics sizes name the fields of an overflow error)


#: XLA compiler options of every offline program (``jax.jit(compiler_options=...)``); None = XLA's
#: defaults. The tests set ``{"xla_backend_optimization_level": 0}`` (CPU compiles ~3x faster).
COMPILER_OPTIONS: dict[str, Any] | None = None


def compile_program(
    cfg: OfflineConfig,
    algo_cfg: Any,
    dataset: Dataset,
    meta: dict[str, Any],
    compiler_options: dict[str, Any] | None = None,
) -> Program:
    """jit(vmap) of init, chunk and evaluation for ``cfg`` on ``dataset`` (evaluated in meta's env).

    ``compiler_options`` (default ``COMPILER_OPTIONS``) are passed to every ``jax.jit``. A learner
    asking for ``returns = "oracle"`` on a dataset without matching continuation returns is refused
    first (``returns.check_returns``: ConfigError naming ``cfg.dataset``).
    """
    meta = with_env(meta, cfg)
    check_returns(algo_cfg, dataset, meta, cfg.dataset or "(given in memory)")
    env, horizon = make_eval_env(meta)
    obs_size, action_size = int(dataset.obs.shape[-1]), int(dataset.action.shape[-1])
    if env.observation_size != obs_size or env.action_size != action_size:
        named = "--env" if cfg.env else "the dataset's metadata"
        raise ConfigError(
            f"dataset has obs/action sizes {obs_size}/{action_size} but env {meta.get('env')!r} (from "
            f"{named}) has {env.observation_size}/{env.action_size}: not the env it was collected in"
        )
    algo_cfg = with_dataset_horizon(algo_cfg, horizon)
    algo = get(cfg.algo).make(algo_cfg, obs_size, action_size)
    sched = schedule(cfg, algo_cfg, dataset.size)

    def init_one(key: jax.Array, data: Dataset) -> RunState:
        key_init, key_train = jax.random.split(key)
        return RunState(algo.init(key_init, data), key_train)

    if hasattr(env, "set_worlds"):  # warp: its shared contact buffer covers every evaluated episode
        env.set_worlds(cfg.seeds * cfg.eval_episodes)
    options = COMPILER_OPTIONS if compiler_options is None else compiler_options
    jit = functools.partial(jax.jit, compiler_options=options)
    init = jit(jax.vmap(init_one, in_axes=(0, None)))
    chunk = jit(jax.vmap(make_chunk(algo, sched), in_axes=(0, None, None)), donate_argnums=0)
    evaluate = jit(jax.vmap(make_evaluate_offline(algo, env, horizon, cfg.eval_episodes)))
    return Program(algo, algo_cfg, sched, init, chunk, evaluate, env)


def protocol_score(eval_means: np.ndarray, last: int) -> dict[str, Any]:
    """Section 5.3.2: per seed the mean of its last ``last`` evaluations, then mean/std over seeds.

    eval_means: [S, N] each evaluation's mean return per seed (N evaluations in order).
    """
    used = min(last, eval_means.shape[1])
    per_seed = eval_means[:, -used:].mean(axis=1)
    return {
        "score_mean": float(per_seed.mean()),
        "score_std": float(per_seed.std()),
        "per_seed": [float(x) for x in per_seed],
        "score_evals": used,
    }


class OfflineWriter:
    """config.json, eval.csv and train.csv of an offline run (rows flushed as they arrive)."""

    def __init__(self, out_dir: str, config: dict[str, Any], seeds: list[int]):
        self.out_dir, self.seeds, self.start = out_dir, seeds, time.time()
        with open(os.path.join(out_dir, "config.json"), "w") as f:
            json.dump(config, f, indent=2, sort_keys=True)
            f.write("\n")
        self._eval = open(os.path.join(out_dir, "eval.csv"), "w", newline="")
        self._eval_csv = csv.writer(self._eval)
        self._eval_csv.writerow(OFFLINE_EVAL_COLUMNS)
        self._train: TextIO | None = None
        self._train_csv: Any = None

    def eval_rows(self, epoch: float, updates: int, result: dict[str, np.ndarray]) -> None:
        """One eval.csv row per seed from returns/lengths [S, E]."""
        ret = np.asarray(result["returns"], np.float64)
        stats = {
            "return_mean": ret.mean(1),
            "return_std": ret.std(1),
            "return_min": ret.min(1),
            "return_max": ret.max(1),
            "length_mean": np.asarray(result["lengths"], np.float64).mean(1),
            "wall_time_s": np.full(len(self.seeds), time.time() - self.start),
        }
        for i, seed in enumerate(self.seeds):
            row = {
                "seed": seed,
                "epoch": _fmt(epoch),
                "updates": updates,
                **{k: _fmt(v[i]) for k, v in stats.items()},
            }
            self._eval_csv.writerow([row[c] for c in OFFLINE_EVAL_COLUMNS])
        self._eval.flush()

    def train_rows(
        self, epoch: float, updates: int, row: dict[str, np.ndarray], updates_per_s: float
    ) -> None:
        keys = sorted(row)
        if self._train is None:
            self._train = open(os.path.join(self.out_dir, "train.csv"), "w", newline="")
            self._train_csv = csv.writer(self._train)
            self._train_csv.writerow(["seed", "epoch", "updates", *keys, "updates_per_s", "wall_time_s"])
        wall = time.time() - self.start
        for i, seed in enumerate(self.seeds):
            values = [_fmt(np.asarray(row[k])[i]) for k in keys]
            self._train_csv.writerow(
                [seed, _fmt(epoch), updates, *values, f"{updates_per_s:.1f}", f"{wall:.1f}"]
            )
        self._train.flush()

    def score(self, score: dict[str, Any]) -> None:
        with open(os.path.join(self.out_dir, "score.json"), "w") as f:
            json.dump(score, f, indent=2)
            f.write("\n")

    def close(self) -> None:
        for f in (self._eval, self._train):
            if f:
                f.close()


def run_offline(
    cfg: OfflineConfig,
    dataset: Dataset,
    meta: dict[str, Any],
    out_dir: str | None = None,
    algo_cfg: Any = None,
    *,
    program: Program | None = None,
    overwrite: bool = False,
    quiet: bool = False,
    stream: TextIO | None = None,
) -> OfflineResult:
    """Train ``cfg.algo`` on ``dataset`` for ``cfg.epochs`` epochs, ``cfg.seeds`` seeds vmapped.

    ``meta`` is the dataset's metadata (``meta["env"]``, ``meta["env_config"]`` name the eval env);
    ``algo_cfg`` the learner's config (default: its dataclass defaults; ignored when a compiled
    ``program`` is given, which carries its own). Files go to ``out_dir``
    (default ``cfg.out``; none are written when both are empty). Progress lines go to ``stream``
    (default stdout) unless ``quiet``. Returns the final state, the eval rows and the score.
    """
    if algo_cfg is None:
        algo_cfg = get(cfg.algo).config_cls()
    meta = with_env(meta, cfg)
    prog = program or compile_program(cfg, algo_cfg, dataset, meta)
    algo_cfg, sched = prog.algo_cfg, prog.schedule
    out_dir = out_dir or cfg.out or None
    seeds = [cfg.seed + i for i in range(cfg.seeds)]
    writer = None
    if out_dir:
        out_dir = prepare_out_dir(out_dir, overwrite=overwrite)
        try:
            writer = OfflineWriter(out_dir, run_config_dict(cfg, algo_cfg, meta), seeds)
        except BaseException:
            undo_overwrite(out_dir)
            raise
    stream = stream if stream is not None else sys.stdout

    def say(text: str) -> None:
        if not quiet:
            stream.write(text + "\n")
            stream.flush()

    say(
        f"mjxrl offline: {cfg.algo} on {meta.get('env', '?')} ({dataset.size:,} transitions), "
        f"{cfg.seeds} seed(s), {cfg.epochs:g} epochs = {sched.total_updates:,} updates of {sched.batch_size}"
        + (f" -> {out_dir}" if out_dir else "")
    )
    start = time.time()
    try:
        state = prog.init(seed_keys(cfg), dataset)
        # Off the CPU, the evaluation program (MJX) compiles in a thread while the first chunk runs.
        evaluate = prog.evaluate
        if sched.num_evals and background_compile():
            keys_spec = jax.ShapeDtypeStruct((cfg.seeds, 2), jnp.uint32)
            evaluate = BackgroundCompile(prog.evaluate, state.learner, keys_spec)
        evals: list[dict[str, Any]] = []
        policy_start = prog.algo.policy_start(dataset.size, sched.batch_size)
        evaluated_since = None  # wall time when the first evaluated chunk started (for the ETA)
        for i in range(sched.num_evals):
            t0 = time.perf_counter()
            state, row = prog.chunk(state, dataset, jnp.asarray(i, jnp.int32))
            row = jax.device_get(row)
            ups = sched.updates_per_eval * cfg.seeds / max(time.perf_counter() - t0, 1e-9)
            updates = (i + 1) * sched.updates_per_eval
            epoch = sched.epoch(updates)
            if writer:
                writer.train_rows(epoch, updates, row, ups)
            head = f"epoch {epoch:7.2f}/{cfg.epochs:g} | {updates:>9,} updates | {ups:,.0f} updates/s"
            head += " (all seeds)"
            if updates < policy_start and i < sched.num_evals - 1:  # the policy is untrained
                losses = "".join(  # BAIL's envelope: training and validation loss, mean over seeds
                    f" | {k.replace('_', ' ')} {np.nanmean(row[k]):.4g}"
                    for k in ("envelope_loss", "val_loss")
                    if k in row and np.isfinite(row[k]).any()
                )
                say(
                    f"{head}{losses} | no eval: the policy trains from epoch "
                    f"{sched.epoch(policy_start):g} | elapsed {_hms(time.time() - start)}"
                )
                continue
            if evaluated_since is None:
                evaluated_since = time.time() - (time.perf_counter() - t0)
            keys = jnp.stack([eval_key(cfg, s, i + 1) for s in range(cfg.seeds)])
            result = jax.device_get(evaluate(state.learner, keys))
            overflow = pop_eval_overflow(
                result, prog.env, [f"seed {cfg.seed + s}" for s in range(cfg.seeds)], f"epoch {epoch:g}"
            )
            if overflow is not None:
                raise overflow
            evals.append({"epoch": epoch, "updates": updates, **result})
            if writer:
                writer.eval_rows(epoch, updates, result)
            means = np.asarray(result["returns"]).mean(axis=1)
            elapsed = time.time() - start
            eta = (time.time() - evaluated_since) / len(evals) * (sched.num_evals - i - 1)
            say(
                f"{head} | eval return {means.mean():.1f} ± {means.std():.1f} (over seeds) | "
                f"elapsed {_hms(elapsed)} ETA {_hms(eta)}"
            )
        eval_means = np.stack([np.asarray(e["returns"]).mean(axis=1) for e in evals], axis=1)  # [S, N]
        score = protocol_score(eval_means, cfg.score_evals)
        score.update(
            seeds=seeds,
            algo=cfg.algo,
            env=meta.get("env", "?"),
            dataset=cfg.dataset,
            epochs=cfg.epochs,
            score_epochs=[float(e["epoch"]) for e in evals[-score["score_evals"] :]],
        )
        if writer:
            writer.score(score)
    except BaseException:  # --overwrite: the replaced run stays until this one has finished
        if writer:
            writer.close()
            if undo_overwrite(out_dir):
                print(
                    f"mjxrl offline: the run failed; the previous run in {out_dir} is back", file=sys.stderr
                )
        raise
    finally:
        if writer:
            writer.close()
    if writer:
        finish_overwrite(out_dir)  # the new run is complete: the replaced one goes
    say(
        f"score (mean of the last {score['score_evals']} evals per seed, over seeds): "
        f"{score['score_mean']:.1f} ± {score['score_std']:.1f}"
    )
    return OfflineResult(state, evals, score, out_dir)
