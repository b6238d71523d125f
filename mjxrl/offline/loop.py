"""The offline trainer: ``jit(vmap over seeds(scan over updates))`` chunks, evaluated between chunks.

Per update, on the device: ``indices = algo.sample_indices(state, key)`` then ``algo.update(state,
dataset, indices, key, step)`` with ``step`` the UNBATCHED run-wide update index (phase switches such
as BAIL's envelope -> imitation are driven by it). One chunk is the ``updates_per_eval`` updates
between two evaluations (0.5 epoch by default; 1 epoch = ``dataset.size`` samples). The program is
``mjxrl.program.build_program``'s (the dataset is the chunk's unbatched ``data``) and the host loop
``mjxrl.loop.run``, as online: it runs the chunks, evaluates the deterministic policy in the dataset's
env (``eval_episodes`` episodes, ``mjxrl.evaluation.make_episode_evaluation``), writes the run files
(``mjxrl.logging.RunWriter`` with ``OFFLINE_LAYOUT``) and prints progress. Chunks that end before
``algo.policy_start`` (BAIL's envelope phase: the policy is still its initialisation) are not
evaluated; the first evaluation is the one at or after it (the thesis' BAIL curves start at epoch
50), and the last chunk is always evaluated.

The protocol score (thesis 5.3.2): per seed, the mean of its last ``score_evals`` (10) evaluations
(epochs 95.5-100 of 100); reported as mean and (population) std over seeds.

Run directory: ``config.json`` (offline fields, the learner's config, env, dataset metadata),
``eval.csv`` (one row per seed per evaluation), ``train.csv`` (chunk means of the learner's metrics),
``score.json``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple, TextIO

import jax
import jax.numpy as jnp
import numpy as np

from .. import loop
from ..config import ConfigError, merge
from ..envs import PHYSICS_PRESETS
from ..envs import make as make_env
from ..evaluation import make_episode_evaluation, pop_eval_overflow
from ..logging import OFFLINE_LAYOUT, RunWriter, finish_overwrite, hms, prepare_out_dir, undo_overwrite
from ..program import Program, background_compile, build_program
from .base import Dataset, OfflineAlgorithm
from .config import OfflineConfig, Schedule, run_config_dict, schedule
from .registry import get
from .returns import check_returns, with_dataset_horizon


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
    """Per-seed chunk ``(state, chunk_index, dataset) -> (state, row)``; vmap with in_axes (0, None, None).

    ``row`` holds each learner metric's mean over the chunk's updates (NaN-skipping: a phase's
    metrics are NaN outside it).
    """
    length, batch = sched.updates_per_eval, sched.batch_size

    def one(state: RunState, step: jax.Array, dataset: Dataset):
        key_sample, key_update = jax.random.split(jax.random.fold_in(state.key, step))
        indices = algo.sample_indices(state.learner, key_sample, batch)
        learner, metrics = algo.update(state.learner, dataset, indices, key_update, step)
        return state._replace(learner=learner), metrics

    def chunk(state: RunState, chunk_index: jax.Array, dataset: Dataset):
        steps = chunk_index * length + jnp.arange(length, dtype=jnp.int32)
        state, metrics = jax.lax.scan(lambda s, t: one(s, t, dataset), state, steps)
        return state, jax.tree.map(jnp.nanmean, metrics)

    return chunk


def make_evaluate_offline(algo: OfflineAlgorithm, env: Any, horizon: int, episodes: int) -> Callable:
    """Per-seed ``(learner, key) -> {"returns": [E], "lengths": [E]}``: ``episodes`` episodes of the
    deterministic policy (``evaluation.make_episode_evaluation``; no Q-bias: there is no critic to
    diagnose), plus ``physics_overflow`` on warp (checked, then popped, by the host loop).

    Policies act in [-1, 1] (the Dataset contract); actions are mapped affinely to the env's bounds.
    """
    low, high = np.asarray(env.action_low), np.asarray(env.action_high)
    center, half = jnp.asarray((high + low) / 2), jnp.asarray((high - low) / 2)
    return make_episode_evaluation(
        env, horizon, episodes, lambda learner, obs: center + half * algo.act(learner, obs)
    )


@dataclasses.dataclass
class OfflineProgram(Program):
    """The compiled pieces of an offline run (``mjxrl.program.Program``: ``init(keys, dataset)``,
    ``chunk(state, chunk_index, dataset)``, ``evaluate(learner, keys)``), and what it was built for."""

    algo: OfflineAlgorithm | None = None
    algo_cfg: Any = None  # the learner config as run (``horizon = 0`` resolved to the eval env's time limit)
    schedule: Schedule | None = None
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
) -> OfflineProgram:
    """jit(vmap) of init, chunk and evaluation for ``cfg`` on ``dataset`` (evaluated in meta's env):
    ``mjxrl.program.build_program`` of one seed's functions, seeds ``cfg.seed + i``.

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
    evaluate = make_evaluate_offline(algo, env, horizon, cfg.eval_episodes)

    def init_one(key: jax.Array, entry_args: None, data: Dataset) -> RunState:
        key_init, key_train = jax.random.split(key)
        return RunState(algo.init(key_init, data), key_train)

    def evaluate_one(learner: Any, key: jax.Array, entry_args: None) -> dict[str, jax.Array]:
        return evaluate(learner, key)

    if hasattr(env, "set_worlds"):  # warp: its shared contact buffer covers every evaluated episode
        env.set_worlds(cfg.seeds * cfg.eval_episodes)
    return build_program(
        init_one,
        make_chunk(algo, sched),
        evaluate_one,
        cfg.seed + np.arange(cfg.seeds),
        num_data=1,
        compiler_options=COMPILER_OPTIONS if compiler_options is None else compiler_options,
        cls=OfflineProgram,
        algo=algo,
        algo_cfg=algo_cfg,
        schedule=sched,
        env=env,
    )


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


def run_offline(
    cfg: OfflineConfig,
    dataset: Dataset,
    meta: dict[str, Any],
    out_dir: str | None = None,
    algo_cfg: Any = None,
    *,
    program: OfflineProgram | None = None,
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
            config = run_config_dict(cfg, algo_cfg, meta)
            writer = RunWriter(
                out_dir, labels=[{"seed": s} for s in seeds], config=config, layout=OFFLINE_LAYOUT
            )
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
    policy_start = prog.algo.policy_start(dataset.size, sched.batch_size)
    progress = {"evals": 0, "chunk_start": start, "evaluated_since": None, "eval": None}

    def at(done: int) -> tuple[float, int]:
        updates = done * sched.updates_per_eval
        return sched.epoch(updates), updates

    def on_eval(done: int, result: dict[str, np.ndarray]) -> None:
        if progress["evaluated_since"] is None:  # wall time when the first evaluated chunk started
            progress["evaluated_since"] = progress["chunk_start"]
        progress["evals"] += 1
        progress["eval"] = result
        if writer:
            writer.eval_row(at(done), result)

    def on_chunk(done: int, row: dict[str, np.ndarray], ups: float) -> None:
        epoch, updates = at(done)
        if writer:
            writer.train_row((epoch, updates), row, ups)
        head = f"epoch {epoch:7.2f}/{cfg.epochs:g} | {updates:>9,} updates | {ups:,.0f} updates/s"
        head += " (all seeds)"
        result, progress["eval"] = progress["eval"], None
        if result is None:  # the policy is untrained
            losses = "".join(  # BAIL's envelope: training and validation loss, mean over seeds
                f" | {k.replace('_', ' ')} {np.nanmean(row[k]):.4g}"
                for k in ("envelope_loss", "val_loss")
                if k in row and np.isfinite(row[k]).any()
            )
            say(
                f"{head}{losses} | no eval: the policy trains from epoch "
                f"{sched.epoch(policy_start):g} | elapsed {hms(time.time() - start)}"
            )
        else:
            means = np.asarray(result["returns"]).mean(axis=1)
            elapsed = time.time() - start
            eta = (time.time() - progress["evaluated_since"]) / progress["evals"] * (sched.num_evals - done)
            say(
                f"{head} | eval return {means.mean():.1f} ± {means.std():.1f} (over seeds) | "
                f"elapsed {hms(elapsed)} ETA {hms(eta)}"
            )
        progress["chunk_start"] = time.time()

    def check_eval(done: int, result: dict[str, np.ndarray]) -> Exception | None:
        names = [f"seed {s}" for s in seeds]
        return pop_eval_overflow(result, prog.env, names, f"epoch {at(done)[0]:g}")

    try:
        state = prog.init(prog.keys(), dataset)
        progress["chunk_start"] = time.time()
        state, evaluated = loop.run(
            prog,
            loop.Schedule(sched.num_evals, sched.updates_per_eval, eval_from=policy_start),
            state,
            data=(dataset,),
            on_chunk=on_chunk,
            on_eval=on_eval,
            check_eval=check_eval,
            # Off the CPU, the evaluation program (MJX) compiles in a thread while the first chunk runs.
            background=background_compile(),
        )
        evals = [dict(zip(("epoch", "updates"), at(done)), **result) for done, result in evaluated]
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
            writer.write_json("score.json", score)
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
