"""Offline datasets of thesis section 5.3.1, generated on the device: training and execution batches.

- A *training batch* is the whole replay stream of an online run (DDPG with exploration sigma 0.5 or
  0.1, or adaptive SAC), warm-up included: ``generate_training`` runs the online trainer
  (``mjxrl.trainer.run``) with a buffer that holds every transition (``buffer.capacity >= steps``), reads
  each seed's ring from the final state and turns it into a ``Dataset`` with ``dataset_from_replay``.
  Seed ``i`` of the trainer's seeds axis becomes dataset ``i``.
- An *execution batch* is the data of a trained policy held fixed (thesis: SAC trained to mediocre or
  near-optimal performance): ``generate_execution`` loads one seed's learner from a run directory's
  newest checkpoint, or from one named checkpoint folder, and rolls it out in ``num_envs`` batched
  ``TrainingEnv`` copies with one jitted ``lax.scan`` per chunk, acting deterministically (sigma = 0,
  ``act``) or with its own exploration (``explore``: SAC's sigma(s), DDPG's ``algo.explore_sigma``),
  and records the true flags and final observations. Each rollout seed gives one dataset.
- *Oracle continuation returns* (section 5.3.3, ``oracle_horizon``), execution batches: the envs
  run with the time limit raised to ``oracle_horizon`` (thesis: 2000); each episode's first T steps
  (T = the run's time limit) are the data, ending ``truncated`` at T as without the oracle, and the
  steps after the cut, taken by the same policy from the true state at the cut, give that episode's
  discounted continuation return (``Dataset.continuation``; see ``dataset_from_oracle_rollout``).
  Training batches: the trainer's envs keep the physics state of every time-limit cut
  (``CapturingEnv``); between two chunks, ``TrainingOracle`` continues that chunk's cuts on the
  device, batched, with the learner of the chunk boundary nearest to each cut (a lag of at most half
  a chunk, ``train.log_interval / 2`` env steps, recorded per episode) and the run's own action rule
  (warm-up, then ``algo.explore``); the stream's last, partial episode is continued from the final
  state with the final learner (``training_continuations`` assigns them to the episodes).

Every dataset comes with a JSON-safe metadata dict (``env``, ``env_config``, ``generator``,
``policy_returns``, ``versions``, ...; docs/datasets.md lists the keys). Actions are stored normalised
to [-1, 1] (the ``Dataset`` contract): ``a_env = center + half * a`` with the bounds in
``meta["action_low"]`` / ``meta["action_high"]``.
"""

from __future__ import annotations

import importlib.metadata
import json
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import buffer
from .. import trainer as train
from ..config import Config, ConfigError, resolve, to_dict, to_json
from ..distributed import to_host
from ..envs import TrainingEnv
from ..envs.wrappers import INFO_KEYS
from ..policy import split_checkpoint
from ..types import Transition
from .base import Dataset
from .io import derive_timestep, episode_bounds

#: Version of the metadata layout written with every dataset.
META_FORMAT = 1
#: Execution batches: at most this many envs rolled out side by side unless told otherwise.
DEFAULT_EXECUTION_ENVS = 1000
#: Execution batches: transitions (all envs) per compiled chunk, i.e. per progress line.
EXECUTION_CHUNK = 100_000
#: Oracle continuation returns: the thesis' horizon (section 5.3.3) and default discount (Table 5.3).
ORACLE_HORIZON = 2000
ORACLE_GAMMA = 0.99
#: XLA options of the execution-batch programs and of the training-batch oracle's continuations (None:
#: XLA's defaults; the tests use a faster-compiling ``{"xla_backend_optimization_level": 0}`` on CPU).
#: The training run itself always compiles as ``mjxrl train`` does.
COMPILER_OPTIONS: dict[str, Any] | None = None


class GenerationError(ValueError):
    """A dataset cannot be generated from this input; the message says why and what would work."""


# ------------------------------------------------------------------- replay stream -> dataset


def _episode_flags(
    obs: np.ndarray, next_obs: np.ndarray, terminated: np.ndarray, episode_length: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flags and timesteps of ONE env's stream (rows in time order).

    obs, next_obs: [T, O]; terminated: [T] bool. Returns (terminated [T], truncated [T], timestep [T]).
    """
    n = terminated.shape[0]
    # An auto-reset happened after row t iff the next row does not start where row t ended.
    reset_after = np.zeros(n, bool)
    reset_after[:-1] = np.any(next_obs[:-1] != obs[1:], axis=-1)
    hard_end = terminated | reset_after
    since = derive_timestep(hard_end, np.zeros(n, bool))
    # Time-limit ends are exact by counting, even if a reset obs equals the final obs.
    timestep = since % episode_length if episode_length else since
    end = hard_end.copy()
    if episode_length:
        end |= timestep == episode_length - 1
    end[-1] = True  # the stream stops here: a data-collection cut unless the step terminated
    return terminated, end & ~terminated, timestep.astype(np.int32)


def dataset_from_replay(
    transitions: Transition, num_envs: int = 1, episode_length: int | None = None
) -> Dataset:
    """The replay stream ``transitions`` (leaves [T * num_envs, ...], rows in buffer order) as a Dataset.

    The buffer stores no episode flags; they are derived per env:

    - row ``t`` *terminated* iff ``discount[t] == 0``;
    - row ``t`` is *truncated* iff it did not terminate and the env was auto-reset after it, seen as
      ``next_obs[t] != obs[t + 1]`` (any component). This relies on exact equality: inside an episode
      ``next_obs[t]`` and ``obs[t + 1]`` are the same array (``TrainingEnv`` writes the same value
      to both), while a fresh reset observation equal, bit for bit, to the previous final observation
      has probability zero under continuous reset noise. With ``episode_length`` (the run's time limit)
      time-limit ends are also found by counting, so they hold even then; only a step dropped by the
      NaN guard (its row is never written) relies on the inequality alone;
    - the stream's last row is truncated unless terminated (a data-collection cut).

    ``buffer.add`` writes the ``num_envs`` rows of one step contiguously (env ``e`` of step ``t`` at row
    ``t * num_envs + e``; with NaN-guard drops this layout breaks, so ``num_envs > 1`` needs a stream
    without drops). The result is env-major: env 0's whole stream, then env 1's, ... so that
    ``obs[i + 1] == next_obs[i]`` inside every episode. ``timestep`` counts steps since the episode's
    start (the stream is assumed to start at a reset). Host numpy arrays; actions are kept as stored.
    """
    data = jax.tree.map(np.asarray, transitions)
    rows = data.reward.shape[0]
    if num_envs < 1 or rows % num_envs:
        raise GenerationError(f"{rows} replay rows do not split into num_envs={num_envs} interleaved streams")
    if rows == 0:
        raise GenerationError("the replay stream is empty")

    def per_env(x: np.ndarray) -> np.ndarray:  # [T * E, ...] -> [E, T, ...]
        return np.swapaxes(x.reshape(rows // num_envs, num_envs, *x.shape[1:]), 0, 1)

    obs, next_obs = per_env(data.obs), per_env(data.next_obs)
    terminated = per_env(data.discount) == 0
    flags = [_episode_flags(obs[e], next_obs[e], terminated[e], episode_length) for e in range(num_envs)]
    flat = lambda x: x.reshape(rows, *x.shape[2:])
    return Dataset(
        obs=flat(obs).astype(np.float32),
        action=flat(per_env(data.action)).astype(np.float32),
        reward=flat(per_env(data.reward)).astype(np.float32),
        next_obs=flat(next_obs).astype(np.float32),
        terminated=np.concatenate([f[0] for f in flags]),
        truncated=np.concatenate([f[1] for f in flags]),
        timestep=np.concatenate([f[2] for f in flags]),
    )


def normalize_actions(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Env actions [D, A] in [low, high] -> [-1, 1] (``(a - center) / half``, clipped against rounding)."""
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    center, half = (high + low) / 2, (high - low) / 2
    return np.clip((np.asarray(action, np.float32) - center) / half, -1.0, 1.0).astype(np.float32)


def episode_returns(dataset: Dataset, episode_length: int) -> np.ndarray:
    """Undiscounted returns [K'] of the episodes that completed (terminated, or reached the time limit).

    Episodes cut by data collection or by the NaN guard are left out.
    """
    starts, ends = episode_bounds(dataset.terminated, dataset.truncated)
    sums = np.add.reduceat(np.asarray(dataset.reward, np.float64), starts) if len(ends) else np.zeros(0)
    complete = np.asarray(dataset.terminated)[ends] | (
        np.asarray(dataset.timestep)[ends] + 1 >= episode_length
    )
    return sums[complete]


# --------------------------------------------------------------------------------- metadata


def versions() -> dict[str, str]:
    """Versions of the packages a dataset depends on (jax, mujoco, mjx, mjxrl)."""

    def version(name: str) -> str:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return "unknown"

    from .. import __version__

    return {
        "jax": jax.__version__,
        "mujoco": version("mujoco"),
        "mjx": version("mujoco-mjx"),
        "mjxrl": __version__,
    }


def env_meta(c: train.Components) -> dict[str, Any]:
    """What the offline trainer needs to rebuild the env: name, EnvConfig as dict, time limit, spaces."""
    return {
        "env": c.cfg.env.name,
        "env_config": to_dict(c.cfg)["env"],
        "episode_length": c.train_env.episode_length,
        "obs_dim": int(c.env.observation_size),
        "action_dim": int(c.space.low.shape[0]),
        "action_low": [float(x) for x in np.asarray(c.space.low)],
        "action_high": [float(x) for x in np.asarray(c.space.high)],
        "action_normalized": True,
    }


def _returns_meta(returns: np.ndarray) -> dict[str, Any]:
    returns = [float(r) for r in returns]
    return {
        "policy_returns": returns,
        "policy_return_mean": float(np.mean(returns)) if returns else None,
        "policy_episodes": len(returns),
    }


def _sigma_of(cfg: Config) -> float | None:
    """The exploration noise std of a deterministic actor (None for SAC's state-dependent sigma(s))."""
    return getattr(cfg.algo, "explore_sigma", None)  # (a field of the deterministic actors' config)


# --------------------------------------------------------------------------- training batches


def training_config(
    env: str,
    algo: str,
    steps: int = 1_000_000,
    seeds: int = 2,
    sigma: float | None = None,
    sets: Sequence[str] = (),
    files: Sequence[str] = (),
) -> Config:
    """Resolved config of a training-batch run: ``steps`` env steps per seed, ``seeds`` seeds.

    ``sigma`` sets ``algo.explore_sigma`` (deterministic actors only: DDPG's noise std in units of the
    action limit M). The buffer is sized to hold every transition (``buffer.capacity = steps`` unless
    ``sets`` names a capacity, which must then be >= steps).
    """
    base = [*sets, f"train.num_env_steps={steps}", f"train.num_seeds={seeds}"]
    if sigma is not None:
        # Checked before the field is set: a learner without it would refuse the key itself.
        if _sigma_of(resolve(env, algo, files=list(files), sets=base)) is None:
            raise ConfigError(
                f"--sigma applies to deterministic actors (ddpg, td3, ...); {algo} explores with its "
                "own state-dependent sigma(s): leave --sigma out"
            )
        base.append(f"algo.explore_sigma={sigma}")
    cfg = resolve(env, algo, files=list(files), sets=base)
    if any(s.split("=", 1)[0].strip() == "buffer.capacity" for s in sets):
        if cfg.buffer.capacity < steps:
            raise ConfigError(
                f"buffer.capacity={cfg.buffer.capacity} < {steps} steps: a training batch is the whole "
                "replay stream, so the buffer must hold every transition (leave buffer.capacity unset)"
            )
        return cfg
    return resolve(env, algo, files=list(files), sets=[*base, f"buffer.capacity={steps}"])


def replay_of_seed(state: Any, seed_index: int) -> Transition:
    """Filled rows of seed ``seed_index``'s ring, as host numpy (leaves [size, ...], stream order).

    Only valid when the ring never wrapped (capacity >= env steps): then row 0 is the first step.
    """
    size = int(np.asarray(state.buffer.size)[seed_index])
    pos = int(np.asarray(state.buffer.pos)[seed_index])
    if pos != size % state.buffer.data.reward.shape[1]:
        raise GenerationError("the replay ring wrapped around: raise buffer.capacity to the step count")
    one = jax.tree.map(lambda x: x[seed_index], state.buffer)
    return jax.tree.map(np.asarray, buffer.transitions(one, np.arange(size)))


def training_datasets(
    state: Any, cfg: Config, evals: Sequence[dict[str, Any]] = (), oracle: TrainingOracle | None = None
) -> list[tuple[Dataset, dict[str, Any]]]:
    """(Dataset, meta) of every seed of a finished training-batch run's final ``state``.

    ``oracle``: the ``TrainingOracle`` that ran with it (after its ``finish(state)``); adds each seed's
    continuation returns (``training_continuations``) and ``meta["oracle"]``.
    """
    c = train.build(cfg)
    data = jax.device_get(state.buffer)
    state = state._replace(buffer=data)
    out = []
    for s in range(cfg.train.num_seeds):
        replay = replay_of_seed(state, s)
        rows = replay.reward.shape[0]
        num_envs = cfg.env.num_envs
        if rows != cfg.train.num_env_steps and num_envs > 1:
            raise GenerationError(
                f"seed {s}: {cfg.train.num_env_steps - rows} steps were dropped by the NaN guard, so the "
                f"rows of env.num_envs={num_envs} envs can no longer be told apart; use env.num_envs=1 "
                "(the thesis protocol) or env.physics_preset=faithful"
            )
        ds = dataset_from_replay(replay, num_envs, c.train_env.episode_length)
        ds = ds._replace(action=normalize_actions(ds.action, c.space.low, c.space.high))
        oracle_meta = None
        if oracle is not None:
            continuation, stats = training_continuations(
                ds, num_envs, c.train_env.episode_length, oracle.tails[s], oracle.finals[s]
            )
            ds = ds._replace(continuation=continuation)
            oracle_meta = {**oracle.meta(), **stats, "env_steps": rows + stats["continuation_steps"]}
        meta = {
            "format": META_FORMAT,
            "kind": "training",
            **env_meta(c),
            "size": ds.size,
            "generator": {
                "algo": cfg.algo.name,
                "sigma": _sigma_of(cfg),
                "policy": "the learner while it trains (warm-up: uniform random actions)",
                "source_run": None,
                "checkpoint_step": None,
                "seed": cfg.train.seed + s,
                "seed_index": s,
                "num_env_steps": cfg.train.num_env_steps,
                "dropped_steps": cfg.train.num_env_steps - rows,
                "eval_returns": [
                    [int(e["env_steps"]), float(np.mean(np.asarray(e["returns"])[s]))] for e in evals
                ],
                "config": to_dict(cfg),
            },
            **_returns_meta(episode_returns(ds, c.train_env.episode_length)),
            **({"oracle": oracle_meta} if oracle_meta is not None else {}),
            "versions": versions(),
        }
        out.append((ds, meta))
    return out


def generate_training(
    cfg: Config,
    on_chunk: Callable[[int, float], None] | None = None,
    oracle_horizon: int | None = None,
    oracle_gamma: float = ORACLE_GAMMA,
) -> list[tuple[Dataset, dict[str, Any]]]:
    """Train ``cfg`` with the online trainer and return one (Dataset, meta) per seed.

    ``cfg`` should come from ``training_config`` (buffer holds every step). ``on_chunk(env_steps,
    steps_per_second)`` reports progress after each chunk. ``oracle_horizon`` (None = off; thesis:
    2000) adds oracle continuation returns discounted with ``oracle_gamma`` (``TrainingOracle``):
    every episode cut by the time limit, and each env's last partial episode, is continued to that
    many steps per episode by the learner of the nearest chunk boundary.
    """
    if cfg.buffer.capacity < cfg.train.num_env_steps:
        raise GenerationError(
            f"buffer.capacity={cfg.buffer.capacity} < train.num_env_steps={cfg.train.num_env_steps}: "
            "the ring would overwrite the start of the stream"
        )
    report = (lambda steps, row, sps: on_chunk(steps, sps)) if on_chunk else None
    if oracle_horizon is None:
        state, evals = train.run(cfg, on_chunk=report)
        return training_datasets(state, cfg, evals)
    oracle = TrainingOracle(cfg, oracle_horizon, oracle_gamma)
    state, evals = train.run(cfg, on_chunk=report, program=oracle.program)
    oracle.finish(state)
    return training_datasets(state, cfg, evals, oracle)


# ------------------------------------------------------- oracle continuations of training batches

#: ``State.info`` key of the time-limit cuts a ``CapturingEnv`` keeps per env.
CUTS = "oracle_cuts"


class _Tap:
    """A raw task that remembers the state its latest ``step`` returned (read back in the same trace)."""

    def __init__(self, env: Any):
        self.env, self.last = env, None

    def __getattr__(self, name: str) -> Any:
        if name in ("env", "last"):  # not yet set (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def step(self, state: Any, action: jax.Array) -> Any:
        self.last = self.env.step(state, action)
        return self.last


def _raw_info(info: dict[str, Any]) -> dict[str, Any]:
    """The raw task's own ``State.info`` entries (the training wrapper's and the oracle's removed)."""
    return {k: v for k, v in info.items() if k not in INFO_KEYS and k != CUTS}


def _snapshot(state: Any) -> tuple[Any, jax.Array, dict[str, Any]]:
    """What continues an episode from ``state``: physics state, observation, the task's own info."""
    return state.pipeline_state, state.obs, _raw_info(state.info)


class CapturingEnv(TrainingEnv):
    """A ``TrainingEnv`` that also keeps, per env, the states at which its time limit cut an episode.

    ``info[CUTS]`` holds ``tick`` (steps taken since the first reset), ``count`` (cuts so far) and a
    ring of ``slots`` cuts: ``when`` (the tick of each cut's step) and ``state`` (``_snapshot`` of the
    raw task's state right after the cutting step, before the auto-reset: the full physics state,
    observation and task info). Stepping, resets, flags and the NaN guard are ``TrainingEnv``'s own
    (the wrapper's ``step`` runs unchanged; the pre-reset state is read off the raw task's ``step``
    through ``_Tap``). A reader that takes the ring at least every ``slots * episode_length`` steps
    sees every cut.
    """

    def __init__(self, env: Any, episode_length: int, slots: int):
        super().__init__(_Tap(env), episode_length)
        self.slots = int(slots)

    def reset(self, key: jax.Array) -> Any:
        state = super().reset(key)
        ring = jax.tree.map(lambda x: jnp.zeros((self.slots, *x.shape), x.dtype), _snapshot(state))
        zero = jnp.zeros((), jnp.int32)
        cuts = {"tick": zero, "count": zero, "when": jnp.zeros(self.slots, jnp.int32), "state": ring}
        return state.replace(info={**state.info, CUTS: cuts})

    def step(self, state: Any, action: jax.Array) -> Any:
        cuts = state.info[CUTS]
        out = super().step(state.replace(info={k: v for k, v in state.info.items() if k != CUTS}), action)
        raw, self.env.last = self.env.last, None
        cut = out.info["truncated"] > 0
        slot = cuts["count"] % self.slots
        tick = cuts["tick"] + 1

        def keep(ring: jax.Array, x: jax.Array) -> jax.Array:
            return ring.at[slot].set(jnp.where(cut, x, ring[slot]))

        cuts = {
            "tick": tick,
            "count": cuts["count"] + cut.astype(jnp.int32),
            "when": keep(cuts["when"], tick),
            "state": jax.tree.map(keep, cuts["state"], _snapshot(raw)),
        }
        return out.replace(info={**out.info, CUTS: cuts})


def make_continuation(
    c: train.Components, horizon: int, gamma: float, compiler_options: dict | None = None
) -> Callable:
    """Jitted, seed-vmapped continuation of cut episodes to ``horizon`` steps each.

    ``(learner_a, learner_b, states, episode_steps, ticks, use_a, active, keys) -> (returns,
    nonfinite, lengths)``: leaves [S, ...] (seeds); per seed, ``states`` (``_snapshot`` leaves [E, K,
    ...]) are the episodes' states and ``episode_steps`` [E, K] their steps so far; each active one is
    stepped on (``TrainingEnv`` at the time limit ``horizon``: NaN guard included) until it terminates,
    reaches ``horizon`` or turns non-finite. The action rule is the training run's: uniform at run
    steps ``(ticks + k) * num_envs < algo.warmup_steps`` (``ticks`` [E, K]: the cut's step count, so
    step k of the continuation stands where the run's step ``ticks + k`` would be), otherwise
    ``algo.explore`` of ``learner_a`` where ``use_a`` else of ``learner_b``. Returns per episode (each
    [S, E, K]): the discounted return ``sum_k gamma^k r_k`` (float32), whether a non-finite step ended
    it, and its steps. One ``lax.while_loop`` that stops when every episode has ended.
    """
    env = TrainingEnv(c.env, horizon)
    num_envs, warmup = c.cfg.env.num_envs, c.cfg.algo.warmup_steps

    def one_seed(learner_a, learner_b, states, episode_steps, ticks, use_a, active, key):
        shape = active.shape
        n = int(np.prod(shape))
        flat = lambda x: x.reshape(n, *x.shape[len(shape) :])  # (leaves may have 0-sized axes)
        states, episode_steps, ticks, use_a, active = jax.tree.map(
            flat, (states, episode_steps, ticks, use_a, active)
        )
        key_reset, key_run = jax.random.split(key)
        template = jax.vmap(env.reset)(jax.random.split(key_reset, n))
        pipeline, obs, info = states
        start = template.replace(
            pipeline_state=pipeline, obs=obs, info={**template.info, **info, "steps": episode_steps}
        )

        def body(carry):
            k, state, alive, total, scale, blown, length = carry
            key_noise, key_warm = jax.random.split(jax.random.fold_in(key_run, k))
            action_a, _ = c.algo.explore(learner_a, state.obs, key_noise)
            action_b, _ = c.algo.explore(learner_b, state.obs, key_noise)
            action = jnp.where(use_a[:, None], action_a, action_b)
            warm = (ticks + k) * num_envs < warmup
            action = jnp.where(warm[:, None], c.space.uniform(key_warm, (n,)), action)
            nxt = jax.vmap(env.step)(state, action)
            total = total + jnp.where(alive, scale * nxt.reward, 0.0)
            blown = blown | (alive & (nxt.info["nonfinite"] > 0))
            length = length + alive.astype(jnp.int32)
            alive = alive & (nxt.done == 0)
            return k + 1, nxt, alive, total, scale * gamma, blown, length

        init = (
            jnp.zeros((), jnp.int32),
            start,
            active,
            jnp.zeros(n, jnp.float32),
            jnp.ones((), jnp.float32),
            jnp.zeros(n, bool),
            jnp.zeros(n, jnp.int32),
        )
        out = jax.lax.while_loop(lambda carry: (carry[0] < horizon) & jnp.any(carry[2]), body, init)
        return tuple(x.reshape(shape) for x in (out[3], out[5], out[6]))

    return jax.jit(jax.vmap(one_seed), compiler_options=compiler_options)


class Tail(NamedTuple):
    """One oracle continuation of a training batch (host values)."""

    value: float  # discounted return of the continuation
    nonfinite: bool  # a non-finite physics step ended it
    steps: int  # env steps it took
    obs: np.ndarray  # observation it started from: the cut episode's true final observation
    episode_step: int  # the cut episode's steps at the cut (the time limit, or fewer at the stream's end)
    policy_tick: int  # steps per env of the run when the acting learner was taken (a chunk boundary)
    cut_tick: int  # steps per env of the run at the cut


class TrainingOracle:
    """Oracle continuation returns of a training batch, rolled out between the trainer's chunks.

    ``program`` is the run's ``train.Program`` with a ``CapturingEnv`` (``slots`` = the most cuts
    one env can see in a chunk of ``L = train.log_interval / env.num_envs`` steps: ``ceil(L / T)``) and
    a chunk that, after the trainer's own, reads the chunk's new cuts off the env state and continues
    them on the device (``make_continuation``), all seeds and envs batched in one call. The policy of a
    cut at step ``tau`` of chunk ``[iL, (i+1)L]`` is the learner at the nearer boundary (ties: the
    earlier one): the chunk's input learner (one copy kept per chunk) or its output. The learner that
    would have acted after the cut is the one at ``tau``, so the policy used lags or leads it by at
    most ``floor(L / 2)`` steps per env (``floor(L / 2) * num_envs`` env steps, times
    ``algo.utd_ratio`` updates once updates run), recorded per episode. ``finish(state)`` continues
    each env's last, partial episode from the final state with the final learner (no lag).
    ``tails[s][e]``: seed ``s``, env ``e``'s time-limit continuations in stream order; ``finals[s][e]``
    its last episode's (None where the final step ended an episode).
    """

    def __init__(self, cfg: Config, horizon: int, gamma: float = ORACLE_GAMMA):
        check_training_oracle(cfg, horizon, gamma)
        c = train.build(cfg)
        if c.env.impl == "warp":  # its snapshot rings copy whole env states, shared warp buffers too
            raise ConfigError(
                "dataset generate --kind training keeps rings of env-state snapshots, which MuJoCo Warp's "
                "Data (contact buffers shared by all worlds) does not support yet; "
                "add --set env.physics.impl=jax"
            )
        self.cfg, self.horizon, self.gamma = cfg, int(horizon), float(gamma)
        self.time_limit = c.train_env.episode_length
        self.chunk_steps = train.steps_per_chunk(cfg)
        self.slots = -(-self.chunk_steps // self.time_limit)
        c = c._replace(train_env=CapturingEnv(c.env, self.time_limit, self.slots))
        self.program = train.compile_program(c.cfg, components=c)
        self._chunk, self.program.chunk = self.program.chunk, self.chunk
        self._continue = make_continuation(c, self.horizon, self.gamma, COMPILER_OPTIONS)
        seeds, envs = cfg.train.num_seeds, cfg.env.num_envs
        self.taken = np.zeros((seeds, envs), np.int64)  # cuts read so far per seed and env
        self.tails: list[list[list[Tail]]] = [[[] for _ in range(envs)] for _ in range(seeds)]
        self.finals: list[list[Tail | None]] = [[None] * envs for _ in range(seeds)]
        self.key = jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed), 0x0AC1E)

    def meta(self) -> dict[str, Any]:
        """The run-level part of ``meta["oracle"]``."""
        num_envs = self.cfg.env.num_envs
        lag = self.chunk_steps // 2 * num_envs
        return {
            "horizon": self.horizon,
            "gamma": self.gamma,
            "time_limit": self.time_limit,
            "policy": "the learner at the chunk boundary nearest to the cut (training batch), with the "
            "run's action rule (uniform during warm-up, then algo.explore)",
            "chunk_env_steps": self.cfg.train.log_interval,
            "policy_lag_bound_env_steps": lag,
            "policy_lag_bound_updates": lag * self.cfg.algo.utd_ratio,
        }

    def chunk(self, state: Any, chunk_index: Any) -> tuple[Any, dict]:
        start = jax.tree.map(jnp.copy, state.learner)  # the trainer's chunk donates its input
        state, row = self._chunk(state, chunk_index)
        self._take(state, start, int(chunk_index))
        return state, row

    def _run(self, learner_a, learner_b, states, steps, ticks, use_a, active, index: int):
        keys = jax.random.split(jax.random.fold_in(self.key, index), self.cfg.train.num_seeds)
        return to_host(self._continue(learner_a, learner_b, states, steps, ticks, use_a, active, keys))

    def _take(self, state: Any, start: Any, index: int) -> None:
        """Continue the cuts chunk ``index`` made (its ring entries not read before)."""
        cuts = state.env_state.info[CUTS]
        count = np.asarray(to_host(cuts["count"]), np.int64)
        new = count - self.taken
        if (new > self.slots).any():
            raise GenerationError(f"internal: more than {self.slots} time-limit cuts per env in one chunk")
        if not new.any():
            return
        when = np.asarray(to_host(cuts["when"]))  # [S, E, K]
        lo, hi = index * self.chunk_steps, (index + 1) * self.chunk_steps
        use_start = (when - lo) <= (hi - when)
        order = (np.arange(self.slots) - self.taken[..., None]) % self.slots  # slot k holds cut taken + order
        active = order < new[..., None]
        steps = np.full(active.shape, self.time_limit, np.int32)
        value, blown, length = self._run(
            start, state.learner, cuts["state"], steps, cuts["when"], use_start, active, index
        )
        obs = np.asarray(to_host(cuts["state"][1]))
        for s, e in zip(*np.nonzero(new)):
            for j in range(self.taken[s, e], count[s, e]):
                k = j % self.slots
                policy = lo if use_start[s, e, k] else hi
                self.tails[s][e].append(
                    Tail(
                        float(value[s, e, k]),
                        bool(blown[s, e, k]),
                        int(length[s, e, k]),
                        obs[s, e, k],
                        self.time_limit,
                        policy,
                        int(when[s, e, k]),
                    )
                )
        self.taken = count

    def finish(self, state: Any) -> None:
        """Continue each env's last, partial episode from the final state, with the final learner."""
        env_state = state.env_state
        steps = env_state.info["steps"]  # [S, E]
        ticks = env_state.info[CUTS]["tick"]
        k = self.slots
        expand = lambda x: jnp.broadcast_to(x[:, :, None], (*x.shape[:2], k, *x.shape[2:]))
        active = (jnp.arange(k) == 0) & (steps[..., None] > 0)
        value, blown, length = self._run(
            state.learner,
            state.learner,
            jax.tree.map(expand, _snapshot(env_state)),
            expand(steps),
            expand(ticks),
            jnp.zeros(active.shape, bool),
            active,
            2**32 - 1,  # a key no chunk uses
        )
        steps, ticks = np.asarray(to_host(steps)), np.asarray(to_host(ticks))
        obs = np.asarray(to_host(env_state.obs))
        for s, e in zip(*np.nonzero(steps > 0)):
            tick = int(ticks[s, e])
            self.finals[s][e] = Tail(
                float(value[s, e, 0]),
                bool(blown[s, e, 0]),
                int(length[s, e, 0]),
                obs[s, e],
                int(steps[s, e]),
                tick,
                tick,
            )


def check_training_oracle(cfg: Config, horizon: int, gamma: float) -> None:
    """GenerationError unless ``horizon`` exceeds the run's time limit and ``gamma`` is in [0, 1]."""
    if not 0.0 <= gamma <= 1.0:
        raise GenerationError(f"--oracle-gamma {gamma:g} must be in [0, 1]")
    time_limit = cfg.env.episode_length or train.build(cfg).train_env.episode_length
    if horizon <= time_limit:
        raise GenerationError(
            f"--oracle-horizon {horizon} must exceed the run's time limit of {time_limit} steps "
            f"(the episodes are continued past it; thesis: {ORACLE_HORIZON} for a limit of 1000)"
        )


def training_continuations(
    ds: Dataset,
    num_envs: int,
    time_limit: int,
    tails: Sequence[Sequence[Tail]],
    finals: Sequence[Tail | None],
) -> tuple[np.ndarray, dict[str, Any]]:
    """Per-row continuation returns [D] of a training batch's env-major ``ds`` and their statistics.

    Per env ``e`` (rows ``e * D / E`` on), in stream order, each truncated episode gets: if it ended at
    the time limit (``timestep == T - 1``), the next of ``tails[e]`` (checked: its start observation
    is the episode's last ``next_obs``, bit for bit); if it is the env's last, partial episode,
    ``finals[e]``; otherwise (a cut before a step the NaN guard dropped, or a last episode whose final
    step was dropped) 0, counted as non-finite, as in execution batches. Terminated episodes get 0.
    Every tail must be used. Statistics: ``truncated_episodes``, ``continuation_mean``,
    ``continuation_steps``, ``nonfinite_continuations``, ``time_limit_cuts``, ``collection_cuts``
    (continued last episodes) and, per truncated episode in stream order, ``cut_env_steps`` and
    ``policy_env_steps`` (the seed's env steps at the cut and at the acting learner; None where not
    continued), with ``policy_lag_max_env_steps`` / ``policy_lag_mean_env_steps``.
    """
    rows = ds.size // num_envs
    terminated, truncated = np.asarray(ds.terminated), np.asarray(ds.truncated)
    timestep, next_obs = np.asarray(ds.timestep), np.asarray(ds.next_obs)
    continuation = np.zeros(ds.size, np.float32)
    values: list[float] = []
    cut_steps: list[int | None] = []
    policy_steps: list[int | None] = []
    nonfinite = steps = limit_cuts = final_cuts = 0
    for e in range(num_envs):
        lo = e * rows
        ends = np.flatnonzero(terminated[lo : lo + rows] | truncated[lo : lo + rows]) + lo
        used = 0
        first = lo
        for r in ends:
            value = 0.0
            if truncated[r]:
                tail = None
                if timestep[r] == time_limit - 1:
                    if used == len(tails[e]):
                        raise GenerationError(f"env {e}: a time-limit cut at row {r} has no continuation")
                    tail, used, limit_cuts = tails[e][used], used + 1, limit_cuts + 1
                elif r == lo + rows - 1 and finals[e] is not None:
                    tail, final_cuts = finals[e], final_cuts + 1
                    if tail.episode_step != timestep[r] + 1:
                        raise GenerationError(
                            f"env {e}: the final state is {tail.episode_step} steps into its episode, the "
                            f"data's last episode {timestep[r] + 1}"
                        )
                if tail is not None and not np.array_equal(np.asarray(tail.obs, np.float32), next_obs[r]):
                    raise GenerationError(f"env {e}: the continuation of row {r} starts from another state")
                if tail is None:
                    nonfinite += 1
                    cut_steps.append(None)
                    policy_steps.append(None)
                else:
                    value = tail.value
                    nonfinite += int(tail.nonfinite)
                    steps += tail.steps
                    cut_steps.append(tail.cut_tick * num_envs)
                    policy_steps.append(tail.policy_tick * num_envs)
                values.append(value)
            continuation[first : r + 1] = value
            first = r + 1
        if used != len(tails[e]):
            raise GenerationError(f"env {e}: {len(tails[e]) - used} continuation(s) have no time-limit cut")
    lags = [abs(p - c) for p, c in zip(policy_steps, cut_steps) if p is not None]
    stats = {
        "truncated_episodes": len(values),
        "continuation_mean": float(np.mean(values)) if values else None,
        "continuation_steps": int(steps),
        "nonfinite_continuations": int(nonfinite),
        "time_limit_cuts": limit_cuts,
        "collection_cuts": final_cuts,
        "policy_lag_max_env_steps": max(lags) if lags else None,
        "policy_lag_mean_env_steps": float(np.mean(lags)) if lags else None,
        "cut_env_steps": cut_steps,
        "policy_env_steps": policy_steps,
    }
    return continuation, stats


# -------------------------------------------------------------------------- execution batches


def load_policy(run: str, seed_index: int = 0) -> tuple[Config, Any, int, str]:
    """(config, learner of seed ``seed_index``, checkpoint env step, checkpoint folder) of a trained run.

    ``run`` is an ``mjxrl train`` run directory (its newest checkpoint is used) or one checkpoint folder
    ``RUN_DIR/checkpoints/step_<N>`` of it (an earlier, e.g. mediocre, policy). Only the learner's
    leaves are read (``checkpoint.restore_part``), not the run's replay buffer. ``mjxrl.policy.load``
    does the work; its errors come back as GenerationErrors naming --run or --policy-seed.
    """
    from .. import policy

    try:
        p = policy.load(run, seed_index)
    except policy.PolicyError as e:
        if e.kind == "seed":
            n = e.num_seeds
            raise GenerationError(
                f"--policy-seed {seed_index} is outside the run's {n} seed(s) (0 to {n - 1})"
            ) from None
        raise GenerationError(f"--run {run}: {e}") from None
    return p.cfg, p.learner, p.env_steps, p.checkpoint


def make_rollout(c: train.Components, length: int, compiler_options: dict | None = None) -> Callable:
    """Jitted ``(learner, env_state, key, explore) -> (env_state, records)``: ``length`` steps of the envs.

    ``env_state`` has leaves [E, ...] (auto-resetting ``TrainingEnv``); ``explore`` is a traced bool
    scalar: the policy's own exploration (``algo.explore``) or its deterministic ``act``, so both
    kinds of execution batch share one compiled program (the actor costs little next to the physics).
    ``records`` leaves are [L, E]: obs/next_obs [L, E, O] (next_obs is the TRUE next obs,
    ``final_obs``), action [L, E, A] (env units), reward, terminated, truncated (bool; the wrapper's
    own flags), timestep (int32, steps since the episode's reset), valid (False where the NaN guard
    discarded the step). ``compiler_options`` go to ``jax.jit`` (XLA options).
    """

    def chunk(learner, env_state, key, explore):
        def step(env_state, key):
            obs = env_state.obs
            noisy, _ = c.algo.explore(learner, obs, key)
            action = jnp.where(explore, noisy, c.algo.act(learner, obs))
            nxt = jax.vmap(c.train_env.step)(env_state, action)
            info = nxt.info
            record = {
                "obs": obs,
                "action": action,
                "reward": nxt.reward,
                "next_obs": info["final_obs"],
                "terminated": info["terminated"] > 0,
                "truncated": info["truncated"] > 0,
                "timestep": env_state.info["steps"],
                "valid": info["nonfinite"] == 0,
            }
            return nxt, record

        return jax.lax.scan(step, env_state, jax.random.split(key, length))

    return jax.jit(chunk, donate_argnums=1, compiler_options=compiler_options)


def _rollout_program(
    cfg: Config, length: int, time_limit: int | None = None
) -> tuple[train.Components, Callable, Callable]:
    """(components, rollout of ``length`` steps, vmapped reset) of ``cfg``, built once per process.

    Several execution batches of one run (its seeds, its checkpoints, repeated CLI calls in one
    process) then share one traced and compiled program. ``time_limit`` replaces the run's episode
    length in the rolled-out ``TrainingEnv`` (the oracle's horizon); the returned components keep it.
    """
    options = dict(COMPILER_OPTIONS or {})
    key = (to_json(cfg), length, time_limit, json.dumps(options, sort_keys=True))
    if key not in _ROLLOUTS:
        c = train.build(cfg)
        if time_limit is not None:
            c = c._replace(train_env=TrainingEnv(c.env, time_limit))
        reset = jax.jit(jax.vmap(c.train_env.reset), compiler_options=options or None)
        _ROLLOUTS.clear()  # one run at a time: keep the newest program only
        _ROLLOUTS[key] = (c, make_rollout(c, length, options or None), reset)
    return _ROLLOUTS[key]


_ROLLOUTS: dict[tuple, tuple[train.Components, Callable, Callable]] = {}


def dataset_from_rollout(records: dict[str, np.ndarray]) -> Dataset:
    """Env-major Dataset of rollout records (leaves [T, E, ...], host numpy).

    NaN-guarded steps are dropped; the step before one, and each env's last step, become truncated
    (a cut) unless they terminated.
    """
    valid = records["valid"]
    steps, num_envs = valid.shape
    cut = np.zeros_like(valid)
    cut[:-1] = ~valid[1:]
    cut[-1] = True
    truncated = (records["truncated"] | cut) & ~records["terminated"]
    fields = {**records, "truncated": truncated}
    keep = valid.T.reshape(-1)

    def env_major(x: np.ndarray) -> np.ndarray:
        return np.swapaxes(x, 0, 1).reshape(steps * num_envs, *x.shape[2:])[keep]

    return Dataset(
        obs=env_major(fields["obs"]).astype(np.float32),
        action=env_major(fields["action"]).astype(np.float32),
        reward=env_major(fields["reward"]).astype(np.float32),
        next_obs=env_major(fields["next_obs"]).astype(np.float32),
        terminated=env_major(fields["terminated"]).astype(bool),
        truncated=env_major(fields["truncated"]).astype(bool),
        timestep=env_major(fields["timestep"]).astype(np.int32),
    )


def _episode_ends(records: dict[str, np.ndarray]) -> np.ndarray:
    """[S, E] bool: the env was reset after this record (terminated, its time limit, or non-finite)."""
    return records["terminated"] | records["truncated"] | ~records["valid"]


class OracleStatus:
    """Per env, whether an oracle rollout has run long enough (host side, updated chunk by chunk).

    An env is complete once it has ``rows`` data records (valid, ``timestep < time_limit``) and the
    episode of the last of them has ended (terminated, reached the oracle horizon, or blew up), so
    its continuation is whole.
    """

    def __init__(self, num_envs: int, time_limit: int, rows: int):
        self.time_limit, self.rows = time_limit, rows
        self.count = np.zeros(num_envs, np.int64)
        self.reached = np.zeros(num_envs, bool)
        self.complete = np.zeros(num_envs, bool)

    def update(self, records: dict[str, np.ndarray]) -> None:
        data = records["valid"] & (records["timestep"] < self.time_limit)
        cum = self.count + np.cumsum(data, axis=0)
        hit = data & (cum == self.rows) & ~self.reached
        here = hit.any(axis=0)
        first = np.where(self.reached, 0, np.where(here, np.argmax(hit, axis=0), data.shape[0]))
        later = np.arange(data.shape[0])[:, None] >= first
        self.complete |= (self.reached | here) & np.any(_episode_ends(records) & later, axis=0)
        self.reached |= here
        self.count = cum[-1]

    def data_rows(self) -> int:
        """Data rows gathered so far over all envs (each capped at ``rows``)."""
        return int(np.minimum(self.count, self.rows).sum())


def dataset_from_oracle_rollout(
    records: dict[str, np.ndarray], time_limit: int, rows: int, gamma: float
) -> tuple[Dataset, dict[str, Any]]:
    """Env-major Dataset with oracle continuation returns from a rollout at a raised time limit.

    ``records`` (leaves [S, E], host numpy) come from ``make_rollout`` with the envs' time limit set
    to the oracle horizon H > ``time_limit`` = T; every env must be complete (``OracleStatus``). Per
    env, the data are its first ``rows`` valid records with ``timestep < T``: each episode's first T
    steps, so time-limit ends fall at T exactly as in a plain execution batch. A kept episode's last
    row is ``truncated`` unless it terminated: at the time limit, at the collection cut (the env's
    ``rows``-th data row) or before a step the NaN guard dropped. Its continuation return is
    ``C = sum_{k>=0} gamma^k r_{k+1+last}`` over the records that follow that row in the same
    episode: the same policy continued from the true state at the cut, to the oracle horizon H (or
    a termination; a non-finite step ends it early and is counted). ``Dataset.continuation`` repeats
    C on the episode's rows (0 on terminated episodes). Returns (dataset, statistics for the
    metadata).
    """
    valid, timestep, term = records["valid"], records["timestep"], records["terminated"]
    steps, num_envs = valid.shape
    data = valid & (timestep < time_limit)
    kept = data & (np.cumsum(data, axis=0) <= rows)
    end = _episode_ends(records)
    # Discounted return of the rest of each record's episode from it on, and whether that rest ends
    # with a non-finite step: reverse scans over time, all envs at once.
    suffix = np.zeros((steps + 1, num_envs))
    blown = np.zeros((steps + 1, num_envs), bool)
    reward = np.where(valid, records["reward"], 0.0).astype(np.float64)
    for t in range(steps - 1, -1, -1):
        suffix[t] = reward[t] + gamma * np.where(end[t], 0.0, suffix[t + 1])
        blown[t] = np.where(end[t], ~valid[t], blown[t + 1])
    kept_next = np.concatenate([kept[1:], np.zeros((1, num_envs), bool)])
    last = kept & ~kept_next  # the last kept row of its episode
    truncated = last & ~term
    cont_at_last = np.where(truncated, suffix[1:], 0.0)
    # Records used up to each env's completion: through the first episode end at or after its last
    # kept row (everything after belongs to episodes that are not in the dataset).
    if not kept.any(axis=0).all() or (kept.sum(axis=0) < rows).any():
        raise GenerationError("the oracle rollout ended before every env had its data rows")
    final = steps - 1 - np.argmax(kept[::-1], axis=0)  # [E] each env's last kept record
    later_end = end & (np.arange(steps)[:, None] >= final)
    if not later_end.any(axis=0).all():
        raise GenerationError("the oracle rollout ended before every env's last continuation did")
    used = np.argmax(later_end, axis=0) + 1  # [E] records per env up to its completion

    def env_major(x: np.ndarray) -> np.ndarray:
        return np.swapaxes(x, 0, 1)[kept.T]

    ds = Dataset(
        obs=env_major(records["obs"]).astype(np.float32),
        action=env_major(records["action"]).astype(np.float32),
        reward=env_major(records["reward"]).astype(np.float32),
        next_obs=env_major(records["next_obs"]).astype(np.float32),
        terminated=env_major(term).astype(bool),
        truncated=env_major(truncated).astype(bool),
        timestep=env_major(timestep).astype(np.int32),
    )
    starts, ends = episode_bounds(ds.terminated, ds.truncated)
    per_episode = env_major(cont_at_last)[ends].astype(np.float32)
    ds = ds._replace(continuation=np.repeat(per_episode, ends - starts + 1))
    within = np.arange(steps)[:, None] < used
    cut = ds.truncated[ends]
    stats = {
        "truncated_episodes": int(cut.sum()),
        "continuation_mean": float(per_episode[cut].mean()) if cut.any() else None,
        "continuation_steps": int((within & ~kept & valid).sum()),
        "nonfinite_continuations": int((truncated & blown[1:]).sum()),
        "env_steps": int(used.sum()),
        "dropped_steps": int((within & ~valid).sum()),
    }
    return ds, stats


def default_num_envs(steps: int, episode_length: int) -> int:
    """Envs of an execution batch: the largest divisor of ``steps`` that is at most
    ``DEFAULT_EXECUTION_ENVS`` and leaves each env at least one full episode (1M steps at a 1000-step
    time limit: 1000 envs of 1000 steps)."""
    cap = max(1, min(DEFAULT_EXECUTION_ENVS, steps // max(episode_length, 1)))
    return next(n for n in range(cap, 0, -1) if steps % n == 0)


def iter_execution(
    run: str,
    steps: int = 1_000_000,
    sigma: str = "0",
    num_envs: int | None = None,
    seeds: Sequence[int] = (0, 1),
    seed_index: int = 0,
    on_chunk: Callable[[int, float], None] | None = None,
    oracle_horizon: int | None = None,
    oracle_gamma: float = ORACLE_GAMMA,
) -> Iterator[tuple[Dataset, dict[str, Any]]]:
    """Execution batches of ``steps`` transitions each from the trained policy of ``run``, one per seed.

    ``run``: a run directory (newest checkpoint) or one of its ``checkpoints/step_<N>`` folders.
    ``sigma``: ``"0"`` acts deterministically, ``"own"`` with the policy's own exploration (SAC's
    sigma(s), a deterministic actor's ``algo.explore_sigma``). The ``num_envs`` envs (default
    ``default_num_envs``; must divide ``steps``) each run ``steps / num_envs`` steps with auto-reset; each
    of ``seeds`` seeds the resets and exploration of one dataset (the same compiled rollout serves
    them all); ``seed_index`` picks which of the run's seeds acts. ``on_chunk(transitions done in
    this dataset, steps per second)`` reports progress. Yields each (Dataset, meta) as soon as its
    rollout ends, so a caller can save it before the next one starts.

    ``oracle_horizon`` (thesis: 2000; None = off) adds oracle continuation returns discounted with
    ``oracle_gamma`` (section 5.3.3): the envs run to that many steps per episode, the first T (the
    run's time limit) of each are the data and the rest give ``Dataset.continuation``
    (``dataset_from_oracle_rollout``); up to ``oracle_horizon / T`` times the env steps.
    ``meta["oracle"]`` records horizon, gamma and statistics.
    """
    if sigma not in ("0", "own"):
        raise GenerationError(f"--sigma {sigma!r}; valid for execution batches: 0 (deterministic), own")
    if steps < 1:
        raise GenerationError(f"--steps {steps} must be >= 1")
    if not seeds:
        raise GenerationError("no seeds given: pass --seeds N >= 1")
    if num_envs is not None and (num_envs < 1 or steps % num_envs):
        raise GenerationError(f"--steps {steps} must be a positive multiple of --num-envs {num_envs}")
    if oracle_horizon is not None and not 0.0 <= oracle_gamma <= 1.0:
        raise GenerationError(f"--oracle-gamma {oracle_gamma:g} must be in [0, 1]")
    cfg, learner, ckpt_step, ckpt_path = load_policy(run, seed_index)
    time_limit = train.build(cfg).train_env.episode_length
    if oracle_horizon is not None and oracle_horizon <= time_limit:
        raise GenerationError(
            f"--oracle-horizon {oracle_horizon} must exceed the run's time limit of {time_limit} steps "
            f"(the episodes are continued past it; thesis: {ORACLE_HORIZON} for a limit of 1000)"
        )
    num_envs = num_envs or default_num_envs(steps, time_limit)
    length = steps // num_envs
    chunk_len = max(1, min(length, EXECUTION_CHUNK // num_envs))
    c, rollout, reset = _rollout_program(cfg, chunk_len, oracle_horizon)
    if oracle_horizon is not None:  # the metadata describe the data's env: the run's own time limit
        c = c._replace(train_env=TrainingEnv(c.env, time_limit))
    explore = jnp.asarray(sigma == "own")
    for seed in seeds:
        key_reset, key_act = jax.random.split(jax.random.PRNGKey(seed))
        env_state = reset(jax.random.split(key_reset, num_envs))
        parts = []
        status = OracleStatus(num_envs, time_limit, length) if oracle_horizon is not None else None
        # Plain: `length` steps (the last chunk may run past it: trimmed below). Oracle: until every
        # env's data and last continuation are complete, at most ceil(length * H / T) + H steps
        # unless the NaN guard keeps dropping steps.
        limit = -(-length * (oracle_horizon or 0) // time_limit) + (oracle_horizon or 0)
        i = 0
        while (i * chunk_len < length) if status is None else not status.complete.all():
            if status is not None and i * chunk_len > limit:
                raise GenerationError(
                    f"the oracle rollout of seed {seed} ran {i * chunk_len} steps per env without "
                    f"completing {length} data rows and their continuations (non-finite physics?)"
                )
            start = time.perf_counter()
            env_state, records = rollout(learner, env_state, jax.random.fold_in(key_act, i), explore)
            parts.append(jax.device_get(records))
            i += 1
            if status is None:
                done = min(i * chunk_len, length) * num_envs
            else:
                status.update(parts[-1])
                done = status.data_rows() if status.complete.all() else min(status.data_rows(), steps - 1)
            if on_chunk:
                on_chunk(done, chunk_len * num_envs / max(time.perf_counter() - start, 1e-9))
        if status is None:
            records = {k: np.concatenate([p[k] for p in parts])[:length] for k in parts[0]}
            ds, oracle, dropped = dataset_from_rollout(records), None, int(np.sum(~records["valid"]))
        else:
            records = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            ds, stats = dataset_from_oracle_rollout(records, time_limit, length, oracle_gamma)
            dropped = stats.pop("dropped_steps")
            oracle = {
                "horizon": oracle_horizon,
                "gamma": float(oracle_gamma),
                "time_limit": time_limit,
                **stats,
            }
        del parts, records
        ds = ds._replace(action=normalize_actions(ds.action, c.space.low, c.space.high))
        meta = {
            "format": META_FORMAT,
            "kind": "execution",
            **env_meta(c),
            "size": ds.size,
            "generator": {
                "algo": cfg.algo.name,
                "sigma": 0.0 if sigma == "0" else "own",
                "explore_sigma": _sigma_of(cfg) if sigma == "own" else None,
                "policy": "deterministic (act)" if sigma == "0" else "the policy's own exploration (explore)",
                "source_run": split_checkpoint(run)[0],
                "checkpoint": ckpt_path,
                "checkpoint_step": ckpt_step,
                "seed": int(seed),
                "seed_index": seed_index,
                "train_seed": cfg.train.seed + seed_index,
                "num_envs": num_envs,
                "dropped_steps": dropped,
                "config": to_dict(cfg),
            },
            **_returns_meta(episode_returns(ds, c.train_env.episode_length)),
            **({"oracle": oracle} if oracle is not None else {}),
            "versions": versions(),
        }
        yield ds, meta


def generate_execution(*args: Any, **kwargs: Any) -> list[tuple[Dataset, dict[str, Any]]]:
    """Every seed's (Dataset, meta) of an execution batch: ``list(iter_execution(...))``, same arguments."""
    return list(iter_execution(*args, **kwargs))


__all__ = [
    "CapturingEnv",
    "GenerationError",
    "OracleStatus",
    "Tail",
    "TrainingOracle",
    "check_training_oracle",
    "dataset_from_oracle_rollout",
    "dataset_from_replay",
    "dataset_from_rollout",
    "episode_returns",
    "generate_execution",
    "generate_training",
    "iter_execution",
    "load_policy",
    "make_continuation",
    "make_rollout",
    "normalize_actions",
    "training_config",
    "training_continuations",
    "training_datasets",
    "versions",
]
