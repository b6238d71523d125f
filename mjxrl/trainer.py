"""The one off-policy loop: ``jit(vmap over seeds(scan over env steps))`` chunks driven by a host loop.

Per env step, on the device: act (uniform warm-up or the exploring policy) -> env step with
auto-reset -> buffer add (non-finite steps skipped) -> ``utd_ratio * num_envs`` x (sample -> update).
The host only runs chunks, evaluates, logs and reports progress between them. This module supplies
the online side's per-entry functions (init, chunk, evaluation) and checks; ``mjxrl.program`` compiles
them and ``mjxrl.loop`` is the host loop (docs/design.md, "One program, one host loop").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import algos, buffer, loop
from .config import Config
from .envs import TrainingEnv
from .envs import make as make_env
from .evaluation import PhysicsOverflowError, QBias, make_episode_evaluation, pop_eval_overflow
from .loop import UnsafeStateError
from .program import Program as ProgramBase
from .program import background_compile, build_program, set_matmul_precision
from .program import eval_key as entry_eval_key
from .program import seed_keys as entry_seed_keys
from .types import TrainState, Transition

#: Fraction of the action range beyond which an action counts as saturated (section 3.2 diagnostic).
SATURATION = 0.99


class Components(NamedTuple):
    """The pieces a run is made of (all pure functions except ``env`` objects)."""

    env: Any  # raw task (evaluation)
    train_env: TrainingEnv  # time limit + auto-reset + NaN guard (collection)
    algo: algos.Algorithm
    buffer: buffer.Buffer
    space: algos.ActionSpace
    cfg: Config


def build(cfg: Config) -> Components:
    """Instantiate env, learner and buffer from a resolved config.

    Also applies ``train.matmul_precision`` (unless "default"), before anything is traced: every
    command (train, sweep, bench, offline) builds its components here first.
    """
    set_matmul_precision(cfg.train.matmul_precision)
    apply_xla_command_buffers(cfg.train.xla_command_buffers)
    env = make_env(cfg.env.name, physics=cfg.env.physics, **cfg.env.task)
    episode_length = cfg.env.episode_length or env.episode_length
    train_env = TrainingEnv(env, episode_length)
    space = algos.ActionSpace.from_env(env)
    return Components(env, train_env, make_algo(cfg, space), make_buffer(cfg), space, cfg)


def make_algo(cfg: Config, space: algos.ActionSpace) -> algos.Algorithm:
    """The learner of ``cfg.algo``, on normalised observations if ``env.normalize_obs``."""
    algo = algos.make(cfg.algo, space)
    if cfg.env.normalize_obs:
        from . import normalizer

        algo = normalizer.wrap(algo, cfg.env.normalize_obs_clip)
    return algo


#: The XLA:GPU command-buffer kinds of ``train.xla_command_buffers=on`` (XLA's defaults plus the loops).
XLA_COMMAND_BUFFER_FLAG = (
    "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
)


def apply_xla_command_buffers(setting: str) -> bool:
    """Add ``XLA_COMMAND_BUFFER_FLAG`` to ``XLA_FLAGS`` for ``setting="on"``; True if it is in effect.

    XLA reads its flags when the first backend starts, so this works only before any device use; a
    process whose backends already run (or whose XLA_FLAGS already set the option) is left as it is,
    with a warning where the setting cannot take effect.
    """
    import os
    import warnings

    from jax._src import xla_bridge

    if setting != "on":
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_enable_command_buffer" in flags:
        return XLA_COMMAND_BUFFER_FLAG in flags.split()
    if xla_bridge.backends_are_initialized():
        warnings.warn(
            "train.xla_command_buffers=on has no effect in this process: its XLA backend already started; "
            f"set XLA_FLAGS='{XLA_COMMAND_BUFFER_FLAG}' before starting it",
            stacklevel=2,
        )
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {XLA_COMMAND_BUFFER_FLAG}".strip()
    return True


def make_buffer(cfg: Config) -> buffer.Buffer:
    """The replay buffer ``cfg.buffer`` describes, for ``cfg.env.num_envs`` envs per seed."""
    b = cfg.buffer
    return buffer.make(b.capacity, b.sampler, b.batch_size, b, cfg.env.num_envs)


def with_hparams(c: Components, hparams: dict[str, jax.Array] | None) -> Components:
    """``c`` with its learner and buffer rebuilt from a config whose swept fields are ``hparams``.

    ``hparams`` maps vmappable keys (``config.vmappable_keys()``) to traced scalars, so the rebuilt
    pure functions compute with that entry's values; None or {} returns ``c`` itself.
    """
    if not hparams:
        return c
    cfg = c.cfg
    sections = {}
    for key, value in hparams.items():
        section, name = key.split(".", 1)
        sections.setdefault(section, {})[name] = value
    cfg = dataclasses.replace(
        cfg, **{sec: dataclasses.replace(getattr(cfg, sec), **vals) for sec, vals in sections.items()}
    )
    return c._replace(algo=make_algo(cfg, c.space), buffer=make_buffer(cfg), cfg=cfg)


def seed_keys(cfg: Config) -> jax.Array:
    """One root PRNG key per seed: ``PRNGKey(train.seed + i)`` (``mjxrl.program.seed_keys``)."""
    return entry_seed_keys(cfg.train.seed + np.arange(cfg.train.num_seeds))


def init_state(c: Components, key: jax.Array, hparams: dict[str, jax.Array] | None = None) -> TrainState:
    """Fresh TrainState of ONE seed (vmap it over ``seed_keys``), with swept values ``hparams``."""
    c = with_hparams(c, hparams)
    key, key_env, key_learner = jax.random.split(key, 3)
    env_state = jax.vmap(c.train_env.reset)(jax.random.split(key_env, c.cfg.env.num_envs))
    obs = env_state.obs[0]
    action = jnp.zeros(c.space.low.shape, jnp.float32)
    learner = c.algo.init(key_learner, obs, action)
    example = Transition(obs, action, jnp.zeros(()), obs, jnp.zeros(()))
    return TrainState(env_state, c.buffer.init(example), learner, key, jnp.zeros((), jnp.int32), hparams)


def steps_per_chunk(cfg: Config) -> int:
    """Scan iterations per chunk (each steps every one of the seed's ``num_envs`` envs once)."""
    return cfg.train.log_interval // cfg.env.num_envs


def make_chunk(c: Components) -> Callable[[TrainState, jax.Array], tuple[TrainState, dict]]:
    """The per-seed chunk ``(state, chunk_index) -> (state, summary)``; vmap it with in_axes=(0, None).

    ``chunk_index`` stays unbatched under vmap, so every step/update counter derived from it
    (warm-up, update_after, delayed actor updates) is an unbatched value and branches stay branches.
    """
    cfg = c.cfg
    num_envs, length = cfg.env.num_envs, steps_per_chunk(cfg)
    updates_per_step = cfg.algo.utd_ratio * num_envs
    delay = c.algo.policy_delay
    half = c.space.half

    # First scan step (counted from 0 over the whole run) that performs updates.
    first_update_step = max(-(-cfg.algo.update_after // num_envs) - 1, 0)

    def updates(learner, bstate, key, t):
        def one(carry, j):
            learner, bstate = carry
            key_sample, key_update = jax.random.split(jax.random.fold_in(key, j))
            sample = c.buffer.sample(bstate, key_sample, j)
            # 1-based count of this update over the run (unbatched); TD3 updates the actor on
            # every policy_delay-th one (its 2nd, 4th, ... update).
            n = (t - first_update_step) * updates_per_step + j + 1
            do_actor = True if delay == 1 else (n % delay == 0)
            learner, metrics, td_abs = c.algo.update(learner, sample, key_update, do_actor)
            bstate = c.buffer.update_priorities(bstate, sample.indices, td_abs)
            return (learner, bstate), metrics

        (learner, bstate), metrics = jax.lax.scan(one, (learner, bstate), jnp.arange(updates_per_step))
        # Sums, so that the chunk summary can average actor metrics over actor steps only.
        sums = jax.tree.map(jnp.sum, metrics)
        return learner, bstate, {**sums, "critic_steps": jnp.asarray(updates_per_step, jnp.float32)}

    # One trace of ``updates`` serves both the shapes of the no-update branch's zero metrics and
    # that branch itself (a nested jit caches the jaxpr; XLA inlines the call).
    updates = jax.jit(updates)

    def metric_shapes(learner, bstate):
        return jax.eval_shape(updates, learner, bstate, jax.random.PRNGKey(0), jnp.zeros((), jnp.int32))[2]

    def step(state: TrainState, t: jax.Array):
        key, key_act, key_warm, key_upd = jax.random.split(state.key, 4)
        env_steps = t * num_envs  # collected before this step (unbatched)
        obs = state.env_state.obs
        learner = state.learner if c.algo.observe is None else c.algo.observe(state.learner, obs)
        policy_action, mu = c.algo.explore(learner, obs, key_act)
        action = jnp.where(
            env_steps < cfg.algo.warmup_steps, c.space.uniform(key_warm, (num_envs,)), policy_action
        )
        nxt = jax.vmap(c.train_env.step)(state.env_state, action)
        info = nxt.info
        transition = Transition(obs, action, nxt.reward, info["final_obs"], 1.0 - info["terminated"])
        bstate = c.buffer.add(state.buffer, transition, info["nonfinite"] == 0)
        # Samplers that follow episodes (ERE's update phases) watch the seed's first env.
        bstate = c.buffer.observe(
            bstate,
            nxt.done[0] > 0,
            info["completed_length"][0],
            info["completed_return"][0],
            env_steps + num_envs,
            updates_per_step,
        )

        shapes = metric_shapes(learner, bstate)
        learner, bstate, upd_metrics = jax.lax.cond(
            t >= first_update_step,
            lambda lb: updates(*lb, key_upd, t),
            lambda lb: (*lb, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)),
            (learner, bstate),
        )
        done = nxt.done > 0
        centred = jnp.abs(action - c.space.center) / half
        out = {
            **upd_metrics,
            "mu_abs_mean": jnp.mean(jnp.abs(mu)),
            "saturated_frac": jnp.mean((centred >= SATURATION).astype(jnp.float32)),
            "episodes": jnp.sum(done, dtype=jnp.float32),
            "episode_return_sum": jnp.sum(jnp.where(done, info["completed_return"], 0.0)),
            "episode_length_sum": jnp.sum(jnp.where(done, info["completed_length"], 0)).astype(jnp.float32),
            "nonfinite_resets": jnp.sum(info["nonfinite"]),
            "reward_mean": jnp.mean(nxt.reward),
            **{f"env/{k}": jnp.mean(v) for k, v in nxt.metrics.items()},
        }
        new = TrainState(nxt, bstate, learner, key, state.env_steps + num_envs, state.hparams)
        return new, out

    def chunk(state: TrainState, chunk_index: jax.Array):
        ts = chunk_index * length + jnp.arange(length)
        state, out = jax.lax.scan(step, state, ts)
        return state, summarize(out, state, c.algo.actor_metrics)

    return chunk


def summarize(out: dict[str, jax.Array], state: TrainState, actor_keys: frozenset) -> dict[str, jax.Array]:
    """Reduce a chunk's per-step records [T] to one row.

    Update metrics arrive as per-step sums: critic metrics are averaged over the chunk's critic
    updates and actor metrics over its actor updates (fewer with TD3's policy_delay).
    """
    critic_steps = jnp.sum(out["critic_steps"])
    actor_steps = jnp.sum(out["actor_steps"])
    row = {}
    for k in out:
        if k in _COLLECTION_KEYS or k.startswith("env/") or k in ("critic_steps", "actor_steps"):
            continue
        count = actor_steps if k in actor_keys else critic_steps
        row[k] = jnp.where(count > 0, jnp.sum(out[k]) / jnp.maximum(count, 1.0), jnp.nan)
    episodes = jnp.sum(out["episodes"])
    row.update(
        updates=critic_steps,
        actor_updates=actor_steps,
        episodes=episodes,
        train_return_mean=jnp.where(episodes > 0, jnp.sum(out["episode_return_sum"]) / episodes, jnp.nan),
        train_length_mean=jnp.where(episodes > 0, jnp.sum(out["episode_length_sum"]) / episodes, jnp.nan),
        nonfinite_resets=jnp.sum(out["nonfinite_resets"]),
        mu_abs_mean=jnp.mean(out["mu_abs_mean"]),
        saturated_frac=jnp.mean(out["saturated_frac"]),
        reward_mean=jnp.mean(out["reward_mean"]),
        buffer_size=state.buffer.size.astype(jnp.float32),
        learner_finite=all_finite(state.learner).astype(jnp.float32),
        **(
            {"obs_ring_overflow": buffer.overflowed(state.buffer).astype(jnp.float32)}
            if state.buffer.obs_ring is not None
            else {}
        ),
        **{k: jnp.mean(v) for k, v in out.items() if k.startswith("env/")},
    )
    return row


def all_finite(tree: Any) -> jax.Array:
    """True where every floating leaf of ``tree`` is finite (params, targets, optimiser moments)."""
    flags = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(flags)) if flags else jnp.asarray(True)


class NonFiniteError(UnsafeStateError):
    """The learner of some seed became NaN/Inf; the run stopped before saving that state."""


class ObsRingOverflowError(UnsafeStateError):
    """A shared observation ring overwrote observations that replay rows still read."""


_COLLECTION_KEYS = {
    "mu_abs_mean",
    "saturated_frac",
    "episodes",
    "episode_return_sum",
    "episode_length_sum",
    "nonfinite_resets",
    "reward_mean",
}


def make_evaluate(c: Components) -> Callable[[Any, jax.Array], dict[str, jax.Array]]:
    """Per-seed evaluation ``(learner, key) -> dict`` of a run: ``evaluation.make_episode_evaluation``
    of the learner's deterministic ``act`` in the raw task, for ``train.eval_episodes`` episodes up to
    the collection env's time limit, with the Q-bias diagnostic of ``train.qbias_episodes`` episodes
    of ``algo.policy_sample`` (a sample of the stochastic policy for SAC-type learners) over their first
    ``train.qbias_cutoff`` steps, discounted with ``algo.gamma``: returns/lengths [E], q_bias_mean/std.
    """
    t = c.cfg.train
    horizon = c.train_env.episode_length
    qbias = QBias(
        t.qbias_episodes, min(t.qbias_cutoff, horizon), c.cfg.algo.gamma, c.algo.policy_sample, c.algo.q_value
    )
    return make_episode_evaluation(c.env, horizon, t.eval_episodes, c.algo.act, qbias)


def eval_key(cfg: Config, seed_index: int, eval_index: int) -> jax.Array:
    """Key of seed ``train.seed + seed_index``'s ``eval_index``-th evaluation (``mjxrl.program.eval_key``)."""
    return entry_eval_key(cfg.train.seed + seed_index, eval_index)


@dataclasses.dataclass
class Program(ProgramBase):
    """A run's compiled pieces (``mjxrl.program.Program``; built once, reused by train, sweep, bench, tests).

    The vmapped axis has one entry per (sweep point, seed): ``entry_seeds[e]`` is entry e's seed
    offset (its seed is ``train.seed + entry_seeds[e]``), ``hparams`` its swept values ([E] arrays;
    empty for a plain run, whose entries are its ``train.num_seeds`` seeds); they are the evaluation's
    and init's ``entry_args`` (``hparams_device``, placed).
    """

    components: Components | None = None
    entry_seeds: np.ndarray | None = None
    hparams: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def hparams_device(self) -> dict[str, jax.Array] | None:
        """``hparams`` placed for the programs (None for a plain run)."""
        return self.entry_args


def entry_mesh(num_entries: int, wanted: int = 0) -> jax.sharding.Mesh | None:
    """A 1-D ``Mesh`` (axis ``seeds``) of the devices the vmapped entries are sharded over, or None
    for one device. ``wanted`` = 0: the most devices (of ``jax.devices()``) that divide
    ``num_entries``; otherwise exactly ``wanted``, which must divide it."""
    from .config import ConfigError

    devices = jax.devices()
    if wanted > len(devices):
        raise ConfigError(
            f"train.devices={wanted}, but only {len(devices)} device(s) are visible "
            f"({devices[0].platform}); valid: 0 (auto) or 1..{len(devices)}"
        )
    if wanted and num_entries % wanted:
        ok = [d for d in range(1, len(devices) + 1) if num_entries % d == 0]
        raise ConfigError(
            f"train.devices={wanted} does not divide the {num_entries} vmapped entries (seeds x sweep "
            f"points); valid here: 0 (auto) or one of {ok}, or make the seeds a multiple of {wanted}"
        )
    count = wanted or max(d for d in range(1, len(devices) + 1) if num_entries % d == 0)
    if count == 1:
        return None
    return jax.sharding.Mesh(np.asarray(devices[:count]), ("seeds",))


def size_physics(c: Components, entries: int, mesh: jax.sharding.Mesh | None = None) -> None:
    """Tell the env the most worlds one physics call of the programs steps: ``entries`` x the larger of
    ``env.num_envs`` (collection) and the evaluation batch (``eval_episodes + qbias_episodes``).

    Warp sizes its contact buffer, shared by the worlds of a call, from it; warp's shared buffers are
    not per entry, so a warp program runs on one device (``train.devices=1``).
    """
    from .config import ConfigError

    if getattr(c.env, "impl", "jax") == "warp" and mesh is not None:
        raise ConfigError(
            f"env.physics.impl=warp runs on one device, but the entries would be sharded over "
            f"{mesh.devices.size}; set train.devices=1, or env.physics.impl=jax to shard"
        )
    tc = c.cfg.train
    if hasattr(c.env, "set_worlds"):
        c.env.set_worlds(entries * max(c.cfg.env.num_envs, tc.eval_episodes + tc.qbias_episodes))


def compile_program(
    cfg: Config, points: list[dict[str, float]] | None = None, components: Components | None = None
) -> Program:
    """jit(vmap) the init, chunk and evaluation functions of ``cfg`` (compiled lazily on first call).

    ``points``: swept values, one dict per sweep point (keys from ``config.vmappable_keys()``); the
    vmapped axis is then points x seeds (point-major). None: the plain run of ``cfg``.
    ``components``: ``build(cfg)`` with parts replaced (e.g. a wrapped training env); default
    ``build(cfg)``.
    With several devices (``train.devices``), every state leaf's leading (entry) axis is sharded
    over a ``seeds`` mesh axis; entries never communicate, so each device runs its slice.
    """
    c = components if components is not None else build(cfg)
    seeds = np.arange(cfg.train.num_seeds)
    if points:
        entry_seeds = np.tile(seeds, len(points))
        hp = {k: np.repeat(np.asarray([p[k] for p in points], np.float32), len(seeds)) for k in points[0]}
    else:
        entry_seeds, hp = seeds, {}
    mesh = entry_mesh(len(entry_seeds), cfg.train.devices)
    size_physics(c, len(entry_seeds), mesh)

    def init_one(key, h):
        return init_state(c, key, h)

    def chunk_one(state, i):
        return make_chunk(with_hparams(c, state.hparams))(state, i)

    def evaluate_one(learner, key, h):
        return make_evaluate(with_hparams(c, h))(learner, key)

    return build_program(
        init_one,
        chunk_one,
        evaluate_one,
        cfg.train.seed + entry_seeds,
        mesh,
        entry_args=hp or None,
        cls=Program,
        components=c,
        entry_seeds=entry_seeds,
        hparams=hp,
    )


def schedule(cfg: Config) -> loop.Schedule:
    """The host loop's schedule of ``cfg``: chunks of ``train.log_interval`` env steps per seed, an
    evaluation every ``train.eval_interval`` and a checkpoint every ``train.checkpoint_interval``."""
    t = cfg.train
    return loop.Schedule(
        t.num_env_steps // t.log_interval,
        t.log_interval,
        eval_every=t.eval_interval // t.log_interval,
        checkpoint_interval=t.checkpoint_interval,
    )


def run(
    cfg: Config,
    on_chunk: Callable[[int, dict[str, np.ndarray], float], None] | None = None,
    on_eval: Callable[[int, dict[str, np.ndarray]], None] | None = None,
    program: Program | None = None,
    on_checkpoint: Callable[[TrainState, int, int], None] | None = None,
    start: tuple[TrainState, int] | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_state: Callable[[int, TrainState], None] | None = None,
) -> tuple[TrainState, list[dict[str, Any]]]:
    """Train ``cfg`` for ``train.num_env_steps`` env steps per seed; returns (final state, eval rows).

    The host loop is ``mjxrl.loop.run`` on ``schedule(cfg)``, with the run's checks.
    ``on_chunk(env_steps, row, steps_per_second)`` gets each chunk's per-seed metrics (host numpy,
    leading axis = seed); ``on_eval(env_steps, result)`` gets per-seed returns [S, E] and lengths,
    every ``train.eval_interval`` env steps and after the run's last chunk (a run that ends off the
    interval is evaluated at its end too; one stopped by ``should_stop`` is not);
    ``on_checkpoint(state, chunks_done, env_steps)`` is called every ``train.checkpoint_interval``
    env steps and at the end. ``start = (state, chunks_done)`` resumes from a restored checkpoint:
    every chunk is a pure function of (state, chunk index), so a resumed run repeats the
    uninterrupted one exactly (same backend, versions and device).

    ``should_stop()`` is asked after every chunk; when it says True the run checkpoints (if it has
    ``on_checkpoint``) and returns early. A chunk after which some seed's learner holds NaN/Inf raises
    ``NonFiniteError`` (a shared observation ring that overflowed, ``ObsRingOverflowError``) after
    ``on_chunk`` has logged that chunk, and that state is never checkpointed.
    ``on_state(env_steps, state)`` sees every chunk's state (``loop.run``; not to be kept).
    """
    set_matmul_precision(cfg.train.matmul_precision)  # (a given ``program`` was built elsewhere)
    prog = program or compile_program(cfg)
    state, first = (prog.place(start[0]), start[1]) if start is not None else (prog.init(prog.keys()), 0)
    steps = cfg.train.log_interval  # env steps per seed of one chunk

    def check_eval(done: int, result: dict) -> Exception | None:
        at = f"{done * steps:,} env steps"
        return pop_eval_overflow(result, prog.components.env, entry_names(cfg, prog), at)

    state, evals = loop.run(
        prog,
        schedule(cfg),
        state,
        first=first,
        on_chunk=on_chunk and (lambda done, row, rate: on_chunk(done * steps, row, rate)),
        on_eval=on_eval and (lambda done, result: on_eval(done * steps, result)),
        on_checkpoint=on_checkpoint and (lambda state, done: on_checkpoint(state, done, done * steps)),
        check_chunk=lambda done, row: _unsafe_state(cfg, row, done * steps, prog),
        check_eval=check_eval,
        should_stop=should_stop,
        background=background_compile(cfg.train.background_compile),
        on_state=on_state and (lambda done, state: on_state(done * steps, state)),
    )
    return state, [{"env_steps": done * steps, **result} for done, result in evals]


def entry_names(cfg: Config, prog: Program) -> list[str]:
    """Human names of the vmapped entries: ``seed 3``, or ``algo.tau=0.01 seed 3`` in a sweep."""
    names = []
    for e, s in enumerate(prog.entry_seeds):
        swept = " ".join(f"{k}={float(v[e]):.4g}" for k, v in prog.hparams.items())
        names.append(f"{swept} seed {cfg.train.seed + int(s)}".strip())
    return names


def _unsafe_state(cfg: Config, row: dict[str, np.ndarray], env_steps: int, prog: Program) -> Exception | None:
    """The error that a chunk's summary ``row`` calls for (non-finite learner, overflowed ring), or None."""
    bad = np.flatnonzero(np.asarray(row["learner_finite"]) == 0)
    if bad.size:
        return NonFiniteError(_nonfinite_message(cfg, row, bad, env_steps, prog))
    over = np.flatnonzero(np.asarray(row.get("obs_ring_overflow", 0.0)).reshape(-1) > 0)
    if over.size:
        names = ", ".join(entry_names(cfg, prog)[int(e)] for e in over)
        return ObsRingOverflowError(
            f"the shared observation ring of {names} overflowed in the chunk ending at {env_steps:,} env "
            "steps: the buffer's rows span more episode starts (and dropped non-finite rows) than "
            f"buffer.obs_ring_extra = {cfg.buffer.obs_ring_extra:g} of its capacity leaves room for; the "
            "run stopped and that state was not saved. Raise buffer.obs_ring_extra or use "
            "buffer.next_obs=stored."
        )
    over = np.flatnonzero(np.asarray(row.get("env/physics_overflow", 0.0)).reshape(-1) > 0)
    if over.size:
        names = ", ".join(entry_names(cfg, prog)[int(e)] for e in over)
        naconmax, njmax = prog.components.env.warp_sizes
        return PhysicsOverflowError(
            f"MuJoCo Warp's contact or constraint buffers overflowed for {names} in the chunk ending at "
            f"{env_steps:,} env steps (contacts or constraint rows were dropped); the run stopped and that "
            f"state was not saved. Raise env.physics.naconmax (now {naconmax:,}, all worlds of one call) "
            f"or env.physics.njmax (now {njmax:,} per world), or use env.physics.impl=jax."
        )
    return None


def _nonfinite_message(
    cfg: Config, row: dict[str, np.ndarray], bad: np.ndarray, env_steps: int, prog: Program
) -> str:
    names = entry_names(cfg, prog)
    losses = [k for k in sorted(row) if k.endswith("_loss")]
    first = int(bad[0])
    values = ", ".join(f"{k}={float(np.asarray(row[k])[first]):.4g}" for k in losses)
    return (
        f"the learner of {', '.join(names[int(i)] for i in bad)} became non-finite (NaN/Inf) in the "
        f"chunk ending at {env_steps:,} env steps ({values} for {names[first]}); the run stopped and "
        "that state was not saved. Lower the learning rates (algo.*_lr) or enable algo.grad_clip_norm."
    )
