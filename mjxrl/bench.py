"""``mjxrl bench``: raw env-steps/s, training env-steps/s and gradient-updates/s (compile time apart).

Both figures come from the same compiled functions the trainer uses; the first call of each is
timed separately as compile (+ first run) time.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import buffer
from .config import Config
from .envs.base import resolve_impl
from .trainer import build, compile_program, seed_keys
from .types import Transition


def _block(tree: Any) -> Any:
    return jax.block_until_ready(tree)


def raw_env_rate(cfg: Config, num_steps: int) -> dict[str, float]:
    """env-steps/s of the collection env (time limit + auto-reset + NaN guard), random actions.

    ``num_seeds * num_envs`` envs are stepped together by ``jit(scan(vmap(step)))``.
    """
    prog = compile_program(cfg)
    c = prog.components
    n = cfg.train.num_seeds * cfg.env.num_envs

    def rollout(state, key):
        def body(s, k):
            return jax.vmap(c.train_env.step)(s, c.space.uniform(k, (n,))), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, num_steps))
        return state

    reset = jax.jit(jax.vmap(c.train_env.reset))
    run = jax.jit(rollout, donate_argnums=0)
    state = _block(reset(jax.random.split(jax.random.PRNGKey(0), n)))
    t0 = time.perf_counter()
    state = _block(run(state, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _block(run(state, jax.random.PRNGKey(2)))
    elapsed = time.perf_counter() - t0
    return {"raw_env_steps_per_s": n * num_steps / elapsed, "raw_compile_s": compile_s, "raw_batch": n}


def train_rate(cfg: Config, num_chunks: int) -> dict[str, float]:
    """Training env-steps/s and updates/s over ``num_chunks`` chunks after a compile chunk.

    Chunks are timed with updates active (the caller sets warm-up/update_after below one chunk).
    """
    prog = compile_program(cfg)
    state = _block(prog.init(seed_keys(cfg)))
    # The first chunk in its stages (jax's AOT API): Python tracing (host CPU), lowering to
    # StableHLO, the backend (XLA) compile, then its run. ``train_compile_s`` is their sum, the
    # first chunk's wall-clock as before.
    stages, t0 = {}, time.perf_counter()
    traced = prog.chunk.trace(state, jnp.asarray(0, jnp.int32))
    stages["train_trace_s"], t0 = time.perf_counter() - t0, time.perf_counter()
    lowered = traced.lower()
    stages["train_lower_s"], t0 = time.perf_counter() - t0, time.perf_counter()
    chunk = lowered.compile()
    stages["train_backend_compile_s"], t0 = time.perf_counter() - t0, time.perf_counter()
    state, row = _block(chunk(state, jnp.asarray(0, jnp.int32)))
    stages["train_first_chunk_run_s"] = time.perf_counter() - t0
    compile_s = sum(stages.values())
    t0 = time.perf_counter()
    for i in range(1, num_chunks + 1):
        state, row = chunk(state, jnp.asarray(i, jnp.int32))
    _block(row)
    elapsed = time.perf_counter() - t0
    env_steps = num_chunks * cfg.train.log_interval * cfg.train.num_seeds
    updates = env_steps * cfg.algo.utd_ratio
    return {
        "train_env_steps_per_s": env_steps / elapsed,
        "train_updates_per_s": updates / elapsed,
        "train_compile_s": compile_s,
        **stages,
        "train_seconds": elapsed,
    }


def sampler_rates(cfg: Config, iters: int = 200, only: str | None = None) -> dict[str, float]:
    """Microseconds per mini-batch (sample + priority update) of each sampler on a FULL buffer.

    Capacity and batch size from ``cfg.buffer``; transitions shaped like ``cfg.env``'s; one buffer
    per seed, vmapped over ``train.num_seeds``. ``only``: time just that sampler.
    """
    c = build(cfg)
    obs = jnp.zeros((c.env.observation_size,), jnp.float32)
    example = Transition(obs, jnp.zeros(c.space.low.shape), jnp.zeros(()), obs, jnp.zeros(()))
    capacity, seeds = cfg.buffer.capacity, cfg.train.num_seeds
    out: dict[str, float] = {"sampler_capacity": capacity, "sampler_batch": cfg.buffer.batch_size}
    variants = [(n, n, {}) for n in buffer.SAMPLERS] + [("per-flat", "per", {"per_structure": "flat"})]
    if only is not None:
        variants = [v for v in variants if v[0] == only]
    for label, name, extra in variants:
        params = {**dataclasses.asdict(cfg.buffer), **extra}
        buf = buffer.make(capacity, name, cfg.buffer.batch_size, params)

        def fill(key, buf=buf, name=name):
            state = buf.init(example)
            state = state._replace(size=jnp.asarray(capacity, jnp.int32))
            if name == "per":  # random priorities through the buffer's own update path
                prio = jax.random.uniform(key, (capacity,), minval=0.1, maxval=2.0)
                state = buf.update_priorities(state, jnp.arange(capacity), prio)
            return state

        def loop(state, key, buf=buf):
            def body(s, k):
                sample = buf.sample(s, k, 0)
                td = jnp.abs(jnp.sum(sample.batch.obs, axis=-1)) + sample.weights
                return buf.update_priorities(s, sample.indices, td), jnp.sum(sample.batch.reward)

            return jax.lax.scan(body, state, jax.random.split(key, iters))

        keys = jax.random.split(jax.random.PRNGKey(0), seeds)
        state = _block(jax.jit(jax.vmap(fill))(keys))
        run = jax.jit(jax.vmap(loop), donate_argnums=0)
        state, _ = _block(run(state, keys))
        t0 = time.perf_counter()
        _block(run(state, keys))
        out[f"sampler_{label}_us"] = 1e6 * (time.perf_counter() - t0) / iters
    return out


def learner_rate(cfg: Config, iters: int = 50) -> dict[str, float]:
    """Critic updates/s of ``cfg``'s learner alone on synthetic batches (no env, no buffer).

    One "iteration" is what the loop does per env step with num_envs = 1: ``utd_ratio`` critic
    updates, the actor (and temperature) on every ``policy_delay``-th; vmapped over seeds.
    """
    c = build(cfg)
    obs_size, act_size, bsz = c.env.observation_size, int(c.space.low.shape[0]), cfg.buffer.batch_size
    utd, delay = cfg.algo.utd_ratio, c.algo.policy_delay

    def init(key):
        return c.algo.init(key, jnp.zeros(obs_size), jnp.zeros(act_size))

    def loop(learner, key):
        def iteration(ls, k):
            def one(ls, j):
                kb, ku = jax.random.split(jax.random.fold_in(k, j))
                ko, ka, kn = jax.random.split(kb, 3)
                batch = Transition(
                    jax.random.normal(ko, (bsz, obs_size)),
                    jnp.tanh(jax.random.normal(ka, (bsz, act_size))),
                    jnp.ones(bsz),
                    jax.random.normal(kn, (bsz, obs_size)),
                    jnp.ones(bsz),
                )
                sample = buffer.Sample(batch, jnp.zeros(bsz, jnp.int32), jnp.ones(bsz))
                do_actor = True if delay == 1 else ((j + 1) % delay == 0)
                ls, metrics, _ = c.algo.update(ls, sample, ku, do_actor)
                return ls, metrics["critic_loss"]

            return jax.lax.scan(one, ls, jnp.arange(utd))

        return jax.lax.scan(iteration, learner, jax.random.split(key, iters))

    keys = jax.random.split(jax.random.PRNGKey(0), cfg.train.num_seeds)
    learner = _block(jax.jit(jax.vmap(init))(keys))
    run = jax.jit(jax.vmap(loop), donate_argnums=0)
    t0 = time.perf_counter()
    learner, _ = _block(run(learner, keys))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _block(run(learner, keys))
    elapsed = time.perf_counter() - t0
    updates = iters * utd * cfg.train.num_seeds
    return {
        "learner_updates_per_s": updates / elapsed,
        "learner_iterations_per_s_per_seed": iters / elapsed,
        "learner_compile_s": compile_s,
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
    }


def _max_diff(a: Any, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - b)))


def physics_presets(
    cfg: Config,
    num_steps: int,
    variants: dict[str, dict[str, Any]] | None = None,
    policy: Callable[[jax.Array], jax.Array] | None = None,
) -> list[dict[str, Any]]:
    """Speed and fidelity of every physics preset (``envs.PHYSICS_PRESETS``) on ``cfg``'s task.

    ``variants`` (name -> ``Physics`` fields) replaces the presets by other settings to compare; the
    faithful model (``{}``) is always the reference and comes first as ``"faithful"``.

    ``seeds x num_envs`` envs of the raw task, the same initial states for every preset. Actions are
    uniform random (the same sequence for every preset) or, with ``policy`` (obs [n, O] -> actions
    [n, A], deterministic, e.g. a trained actor), the policy's action at each state; the one-step
    check then steps each picked faithful state with the policy's action there. Per preset:
    ``ms_per_step`` (``jit(scan(vmap(step)))``, compile excluded); ``one_step_qvel_rel_error``: from
    the states of the faithful rollout (every 10th step), one step under the preset against the
    faithful step with the same action, mean |qvel error| / mean |qvel| (contact-rich trajectories
    diverge chaotically, so this local measure is the meaningful one); ``rollout_qpos_max_abs_diff``:
    max |qpos - faithful qpos| over the whole rollout; ``nonfinite_fraction``: envs whose physics
    went NaN/Inf.
    """
    from .envs import PHYSICS_PRESETS
    from .envs import make as make_env

    c = build(cfg)
    n = cfg.train.num_seeds * cfg.env.num_envs
    actions = c.space.uniform(jax.random.PRNGKey(0), (num_steps, n))
    keys = jax.random.split(jax.random.PRNGKey(1), n)

    def rollout(env):
        def body(s, a):
            s = jax.vmap(env.step)(s, a if policy is None else policy(s.obs))
            return s, (s, jnp.all(jnp.isfinite(s.pipeline_state.qvel), axis=-1))

        return jax.jit(lambda k: jax.lax.scan(body, jax.vmap(env.reset)(k), actions)[1])

    picks = len(range(0, num_steps, 10)) * n
    ref_states = ref_qvel = ref_qpos = acts = None
    out = []
    # "faithful" first: its rollout is the reference of the others.
    variants = {"faithful": {}, **{k: v for k, v in (variants or PHYSICS_PRESETS).items() if k != "faithful"}}
    for name, physics in variants.items():
        env = make_env(cfg.env.name, physics=physics, **cfg.env.task)
        run = rollout(env)
        t0 = time.perf_counter()
        _block(run(keys))
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        states, finite = _block(run(keys))
        elapsed = time.perf_counter() - t0
        if ref_states is None:  # faithful
            ref_states = jax.tree.map(lambda x: x[::10].reshape((picks, *x.shape[2:])), states)
            if policy is None:
                acts = actions[::10].reshape((picks, -1))
            else:
                acts = jax.jit(policy)(ref_states.obs)
            ref_qpos = np.asarray(states.pipeline_state.qpos)
        # The faithful states stepped under this preset's model (the data does not depend on it).
        qvel = np.asarray(jax.jit(jax.vmap(env.step))(ref_states, acts).pipeline_state.qvel)
        if ref_qvel is None:
            ref_qvel = qvel
        ok = np.all(np.isfinite(qvel), axis=-1)
        err = float(np.mean(np.abs(qvel - ref_qvel)[ok]) / np.mean(np.abs(ref_qvel)[ok]))
        out.append(
            {
                "env": cfg.env.name,
                "preset": name,
                "physics": physics,
                "batch": n,
                "steps": num_steps,
                "ms_per_step": 1e3 * elapsed / num_steps,
                "compile_s": compile_s,
                "one_step_qvel_rel_error": err,
                "rollout_qpos_max_abs_diff": _max_diff(states.pipeline_state.qpos, ref_qpos),
                "nonfinite_fraction": float(1.0 - np.mean(np.all(np.asarray(finite), axis=0))),
                "device": getattr(jax.devices()[0], "device_kind", "?"),
            }
        )
    return out


def breakdown(cfg: Config, raw_steps: int, train_chunks: int) -> dict[str, Any]:
    """Where one loop iteration's time goes, and what fraction of each ceiling the full loop reaches.

    One iteration of the training chunk = one batched env step of all ``seeds x num_envs`` envs plus
    ``utd_ratio x num_envs`` (sample + update) steps per seed, all seeds vmapped. Each part is timed
    alone, in its own program, at the loop's shapes: the collection env (``raw_env_rate``), the
    configured sampler on a full buffer (``sampler_rates``), the learner on synthetic batches
    (``learner_rate``); then the loop itself (``train_rate``). ``other`` = loop - sum of parts: what
    the loop adds (buffer writes, action selection, metrics, the host between chunks) less what XLA
    overlaps or fuses across parts (it can be negative).
    """
    out = bench(cfg, raw_steps, train_chunks)
    n = cfg.train.num_seeds * cfg.env.num_envs
    per_iter = cfg.algo.utd_ratio * cfg.env.num_envs  # updates per seed per loop iteration
    sampler = cfg.buffer.sampler
    samp = sampler_rates(cfg, only=sampler)
    learn = learner_rate(cfg)
    ms = {
        "physics_and_env": 1e3 * n / out["raw_env_steps_per_s"],
        "sampling": 1e-3 * samp[f"sampler_{sampler}_us"] * per_iter,
        "updates": 1e3 * cfg.env.num_envs / learn["learner_iterations_per_s_per_seed"],
    }
    loop_ms = 1e3 * n / out["train_env_steps_per_s"]
    ms["other"] = loop_ms - sum(ms.values())
    out.update(learn)
    out.update(samp)
    out["loop_ms_per_iteration"] = loop_ms
    out["ms_per_iteration"] = ms
    out["fraction_of_loop"] = {k: v / loop_ms for k, v in ms.items()}
    out["fraction_of_env_ceiling"] = out["train_env_steps_per_s"] / out["raw_env_steps_per_s"]
    out["fraction_of_learner_ceiling"] = out["train_updates_per_s"] / learn["learner_updates_per_s"]
    return out


def bench(cfg: Config, raw_steps: int, train_chunks: int, skip_train: bool = False) -> dict[str, Any]:
    """All figures for ``cfg`` as one JSON-able dict."""
    dev = jax.devices()[0]
    out: dict[str, Any] = {
        "env": cfg.env.name,
        "algo": cfg.algo.name,
        "seeds": cfg.train.num_seeds,
        "num_envs": cfg.env.num_envs,
        "utd_ratio": cfg.algo.utd_ratio,
        "physics_preset": cfg.env.physics_preset,
        "device": getattr(dev, "device_kind", str(dev)),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "physics_impl": resolve_impl(cfg.env.physics.impl),
    }
    out.update(raw_env_rate(cfg, raw_steps))
    if not skip_train:
        out.update(train_rate(cfg, train_chunks))
    # Read after the programs ran: building one applies ``train.matmul_precision``.
    out["matmul_precision"] = str(jax.config.jax_default_matmul_precision)
    out.update(_memory(dev))
    return out


def _memory(dev: Any) -> dict[str, float]:
    """Peak and current device memory (MiB) where the backend reports it (GPU; not XLA:CPU)."""
    stats = getattr(dev, "memory_stats", lambda: None)() or {}
    names = {"peak_bytes_in_use": "device_peak_mib", "bytes_in_use": "device_in_use_mib"}
    return {name: stats[k] / 2**20 for k, name in names.items() if k in stats}


def _shim_device_put_replicated() -> None:
    """brax 0.14.2's trainers call ``jax.device_put_replicated``, which jax 0.11 removed."""
    if hasattr(jax, "device_put_replicated"):
        return

    def device_put_replicated(x, devices):
        stacked = jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)
        sharding = (
            jax.sharding.PositionalSharding(devices) if hasattr(jax.sharding, "PositionalSharding") else None
        )
        return jax.device_put(stacked, sharding) if sharding is not None else stacked

    jax.device_put_replicated = device_put_replicated


def brax_side_by_side(cfg: Config) -> dict[str, Any]:
    """Brax's SAC trainer and ours on the SAME env object and settings, in one process.

    Settings shared from ``cfg``: env (and physics), ``env.num_envs`` envs, ``algo.utd_ratio``
    updates per collected transition (brax: ``grad_updates_per_step = utd_ratio * num_envs``), batch
    size, replay capacity, learning rate (``algo.critic_lr``), gamma, tau, network sizes, start-up
    (brax's ``min_replay_size`` = our ``algo.update_after``), ``train.num_env_steps`` and the eval
    schedule. Each trainer's rate is measured from its first evaluation after training started (so
    after compiling) to its last, evaluations included on both sides; ``first_eval_s`` is the wall
    time to that first point (compile + one eval interval of training). Brax's evaluation has no
    Q-bias diagnostics, so ours runs without them too (``train.qbias_episodes = 0``).
    """
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac

    from .trainer import run

    _shim_device_put_replicated()
    t, a = cfg.train, cfg.algo
    c = build(cfg)
    if c.env.impl == "warp":
        from .config import ConfigError

        raise ConfigError(
            "bench --brax: brax's training wrappers merge env states with jax.tree.map, which MuJoCo "
            "Warp's Data does not allow (its contact buffers are shared by all worlds); run the side by "
            "side with --set env.physics.impl=jax (and our warp rate with a plain bench)"
        )
    num_evals = t.num_env_steps // t.eval_interval + 1
    brax_points: list[tuple[float, int, float]] = []
    t0 = time.perf_counter()
    brax_sac.train(
        environment=c.env,
        num_timesteps=t.num_env_steps,
        episode_length=c.train_env.episode_length,
        num_envs=cfg.env.num_envs,
        num_eval_envs=t.eval_episodes,
        learning_rate=a.critic_lr,
        discounting=a.gamma,
        seed=t.seed,
        batch_size=cfg.buffer.batch_size,
        num_evals=num_evals,
        tau=a.tau,
        min_replay_size=a.update_after,
        max_replay_size=cfg.buffer.capacity,
        grad_updates_per_step=a.utd_ratio * cfg.env.num_envs,
        deterministic_eval=True,
        network_factory=lambda *args, **kw: sac_networks.make_sac_networks(
            *args, hidden_layer_sizes=tuple(a.hidden_sizes), **kw
        ),
        progress_fn=lambda steps, m: brax_points.append(
            (time.perf_counter() - t0, int(steps), float(m["eval/episode_reward"]))
        ),
    )
    ours_points: list[tuple[float, int, float]] = []
    t1 = time.perf_counter()
    run(
        dataclasses.replace(cfg, train=dataclasses.replace(t, qbias_episodes=0)),
        on_eval=lambda steps, r: ours_points.append(
            (time.perf_counter() - t1, steps, float(jnp.mean(jnp.asarray(r["returns"]))))
        ),
    )

    def summary(points):
        trained = [p for p in points if p[1] > 0]  # brax also evaluates before training (step 0)
        (ta, sa, _), (tb, sb, _) = trained[0], trained[-1]
        return {
            "first_eval_s": ta,
            "env_steps_per_s": (sb - sa) / max(tb - ta, 1e-9),
            "evals": [{"env_steps": s, "return": r, "wall_s": round(w, 2)} for w, s, r in points],
        }

    brax, ours = summary(brax_points), summary(ours_points)
    return {"brax_sac": brax, "mjxrl": ours, "speedup": ours["env_steps_per_s"] / brax["env_steps_per_s"]}
