"""DeepMind Control tasks: registry, ``tolerance``, initial-state logic and step parity against dm_control.

Parity method: our MJX env (float32, batched under ``vmap``) steps freely with random actions; before
each step a dm_control ``Environment`` of the same task (float64 C MuJoCo) is put at the MJX state
(qpos, qvel, act, qacc_warmstart, time; fish-swim's target) and ``physics.forward()``-ed, then takes
the same action through dm_control's own ``Environment.step`` (its ``legacy_step`` physics, task
``get_reward`` and ``get_observation``); observation (flattened in dm_control's key order) and
reward must agree. Reset: dm_control's ``after_reset`` at our initial state gives our reset
observation; and dm_control's own ``initialize_episode``, fed our random draws through a replaying
``random``, reaches our initial state (cheetah: after its 200 settling steps).

MJX compiles dominate the cost (10-60 s per model and function on CPU). The tasks of one dm_control
domain share their physics (same MJCF and options; only reward and observation constants differ:
``test_siblings_share_physics``), so ONE task per domain is compiled (the first of ``DOMAINS``), and
dm_control's sibling tasks are evaluated on the very physics states it reaches, against our
siblings' observation and reward (small jitted functions without physics). The default run compiles
the hopper and fish domains (contacts, touch sensors read at the acceleration stage, the
small-control reward; the fluid model, a per-episode target) and one training chunk on fish-swim;
``-m slow`` compiles the other four domains and every sibling's own reset/step, and runs ``mjxrl
train --env cheetah-run``. ``python tests/test_dmc.py [domains]`` prints the measured parity maxima
(the numbers in docs/envs.md).
"""

from __future__ import annotations

import collections
import contextlib
import functools
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mjxrl.envs import _dmc
from mjxrl.envs.point import Point

from mjxrl import envs

dm_control = pytest.importorskip("dm_control")
from dm_control import suite  # noqa: E402
from dm_control.utils import rewards  # noqa: E402

#: our name -> (dm_control domain, task)
DMC_TASKS = {
    "cheetah-run": ("cheetah", "run"),
    "fish-swim": ("fish", "swim"),
    "fish-upright": ("fish", "upright"),
    "hopper-hop": ("hopper", "hop"),
    "hopper-stand": ("hopper", "stand"),
    "humanoid-run": ("humanoid", "run"),
    "humanoid-stand": ("humanoid", "stand"),
    "humanoid-walk": ("humanoid", "walk"),
    "quadruped-run": ("quadruped", "run"),
    "quadruped-walk": ("quadruped", "walk"),
    "walker-run": ("walker", "run"),
    "walker-stand": ("walker", "stand"),
    "walker-walk": ("walker", "walk"),
}
#: domain -> its tasks; the first is compiled, the others are checked on its physics states.
DOMAINS = {
    "hopper": ("hopper-hop", "hopper-stand"),
    "fish": ("fish-swim", "fish-upright"),
    "walker": ("walker-run", "walker-stand", "walker-walk"),
    "cheetah": ("cheetah-run",),
    "quadruped": ("quadruped-run", "quadruped-walk"),
    "humanoid": ("humanoid-run", "humanoid-stand", "humanoid-walk"),
}
#: Domains compiled in the default run (the others under ``-m slow``).
CI_DOMAINS = ("hopper", "fish")
SIBLINGS = [name for tasks in DOMAINS.values() for name in tasks[1:]]
BATCH = 2
PARITY_STEPS = 12

#: float32 MJX vs float64 C tolerances, 5x-100x above the maxima measured over 200 steps (docs/envs.md):
#: |obs_mjx - obs_c| <= atol + rtol * |obs_c| per element, |reward_mjx - reward_c| <= reward_atol;
#: ``outliers``: the fraction of env steps whose observation may exceed that (humanoid: MJX's contact
#: geometry at steep capsule-floor and capsule-capsule contacts, docs/envs.md). A wrong term, index,
#: sign or timestep errs by 1e-2 and more on nearly every step.
_CONTACT = dict(atol=1e-2, rtol=1e-2, reward_atol=1e-4)  # contact forces (touch) within solver convergence
_QUADRUPED = dict(atol=5e-2, rtol=5e-2, reward_atol=1e-3)  # toe force/torque sensors, the same
_HUMANOID = dict(atol=1e-3, rtol=1e-3, reward_atol=2e-3, outliers=0.15)
TOL = {
    "cheetah-run": dict(atol=1e-3, rtol=1e-3, reward_atol=1e-4),
    "fish-swim": dict(atol=1e-4, rtol=1e-4, reward_atol=1e-5),
    "fish-upright": dict(atol=1e-4, rtol=1e-4, reward_atol=1e-5),
    "hopper-hop": _CONTACT,
    "hopper-stand": _CONTACT,
    "humanoid-run": _HUMANOID,
    "humanoid-stand": _HUMANOID,
    "humanoid-walk": _HUMANOID,
    "quadruped-run": _QUADRUPED,
    "quadruped-walk": _QUADRUPED,
    "walker-run": dict(atol=1e-3, rtol=1e-3, reward_atol=1e-4),
    "walker-stand": dict(atol=1e-3, rtol=1e-3, reward_atol=1e-4),
    "walker-walk": dict(atol=1e-3, rtol=1e-3, reward_atol=1e-4),
}
#: Height (m) added to the rest pose of ``start_from_rest_pose``: at ``qpos0`` the walker's feet touch
#: the floor at exactly zero distance, a knife edge that float32 rounding decides either way
#: (docs/envs.md, DeepMind Control, 6.).
REST_CLEARANCE = 5e-3
#: Cheetah's initial state is reached through 200 settling steps with contacts; float32 vs float64
#: drift over them (measured max |qpos|, |qvel| error 2.2e-6 for the test's two initial states) is
#: larger than one step's.
CHEETAH_SETTLE_ATOL = 1e-3


def test_tasks_registered_beside_gym_tasks():
    assert set(DMC_TASKS) <= set(envs.list_envs())
    assert {"hopper", "walker2d", "halfcheetah", "ant", "humanoid", "point"} <= set(envs.list_envs())
    # every registered DMC task is checked here (tests/test_envs.py covers the others)
    assert set(DMC_TASKS) == {n for n, target in envs.ENVS.items() if target.startswith("dmc_")}
    assert sorted(n for tasks in DOMAINS.values() for n in tasks) == sorted(DMC_TASKS)
    assert all(DMC_TASKS[n][0] == domain for domain, tasks in DOMAINS.items() for n in tasks)


TOLERANCE_CASES = [
    dict(bounds=(0.0, 0.0), margin=0.0),
    dict(bounds=(-1.0, 2.0), margin=0.0),
    dict(bounds=(1.2, float("inf")), margin=0.6),
    dict(bounds=(0.0, 0.0), margin=2.0),
    dict(bounds=(10.0, float("inf")), margin=10.0, sigmoid="linear", value_at_margin=0.0),
    dict(bounds=(1.0, float("inf")), margin=0.5, sigmoid="linear", value_at_margin=0.5),
    dict(bounds=(0.0, 0.0), margin=1.0, sigmoid="quadratic", value_at_margin=0.0),
    dict(bounds=(1.0, 1.0), margin=1.0),
    *[
        dict(bounds=(-0.5, 0.5), margin=1.5, sigmoid=s, value_at_margin=v)
        for s in ("gaussian", "hyperbolic", "long_tail", "reciprocal", "tanh_squared")
        for v in (0.1, 0.7)
    ],
    *[
        dict(bounds=(-0.5, 0.5), margin=1.5, sigmoid=s, value_at_margin=v)
        for s in ("cosine", "linear", "quadratic")
        for v in (0.0, 0.1, 0.7)
    ],
]


@pytest.mark.parametrize("case", TOLERANCE_CASES, ids=lambda c: "-".join(str(v) for v in c.values()))
def test_tolerance_matches_dm_control(case):
    x = np.concatenate([np.linspace(-6.0, 16.0, 221), [-0.5, 0.5, 1.0, 1.2, 10.0]])
    expected = rewards.tolerance(x, **case)
    got = np.asarray(_dmc.tolerance(jnp.asarray(x, jnp.float32), **case))
    np.testing.assert_allclose(got, expected, atol=2e-6)
    assert float(_dmc.tolerance(jnp.float32(0.3), **case)) == pytest.approx(
        rewards.tolerance(0.3, **case), abs=2e-6
    )


def test_tolerance_rejects_what_dm_control_rejects():
    for kwargs in (
        dict(bounds=(1.0, 0.0)),
        dict(margin=-1.0),
        dict(margin=1.0, value_at_margin=0.0),  # gaussian needs (0, 1)
        dict(margin=1.0, sigmoid="linear", value_at_margin=1.0),
        dict(margin=1.0, sigmoid="nope"),
    ):
        with pytest.raises(ValueError):
            rewards.tolerance(0.5, **kwargs)
        with pytest.raises(ValueError):
            _dmc.tolerance(jnp.float32(0.5), **kwargs)


@pytest.mark.parametrize("name", ["cheetah-run", "walker-walk", "hopper-hop", "humanoid-run"])
def test_joint_randomizer_distribution(name):
    """``randomize_joints`` follows ``randomize_limited_and_rotational_joints`` (cheetah: limited joints
    only): U(range) for limited joints, U(-pi, pi) for unlimited hinges, a positive-orthant unit
    quaternion for free joints, everything else at qpos0. Statistics of 400 draws (no compile)."""
    model = make(name).mj_model
    rotational = name != "cheetah-run"
    keys = jax.random.split(jax.random.PRNGKey(1), 400)
    qpos = np.asarray(
        jax.vmap(lambda k: _dmc.randomize_joints(model, jnp.asarray(model.qpos0), k, rotational))(keys)
    )
    touched = np.zeros(model.nq, bool)
    for j in range(model.njnt):
        adr, kind, limited = model.jnt_qposadr[j], model.jnt_type[j], model.jnt_limited[j]
        if kind in (2, 3) and (limited or (rotational and kind == 3)):
            low, high = model.jnt_range[j] if limited else (-np.pi, np.pi)
            values = qpos[:, adr]
            assert low <= values.min() and values.max() <= high
            assert values.mean() == pytest.approx((low + high) / 2, abs=4 * (high - low) / np.sqrt(12 * 400))
            assert values.std() == pytest.approx((high - low) / np.sqrt(12), rel=0.15)
            touched[adr] = True
        elif kind == 0 and rotational:
            quat = qpos[:, adr + 3 : adr + 7]
            np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, rtol=1e-5)
            assert np.all(quat >= 0) and quat.std(axis=0).min() > 0.1
            touched[adr + 3 : adr + 7] = True
    np.testing.assert_array_equal(
        qpos[:, ~touched], np.broadcast_to(model.qpos0[~touched], qpos[:, ~touched].shape)
    )
    assert touched.sum() >= 5  # hopper: rooty, waist, hip, knee, ankle


def dm_env(name: str):
    domain, task = DMC_TASKS[name]
    return suite.load(domain, task, task_kwargs={"random": 0})


@functools.cache
def make(name: str):
    """``envs.make(name)``, built once per test run (loading and ``put_model`` cost ~0.5 s)."""
    return envs.make(name)


@pytest.mark.parametrize("name", list(DMC_TASKS))
def test_task_matches_dm_control_spec(name):
    """Action bounds, control timestep, episode length and model sizes equal dm_control's; no trace."""
    env, ref = make(name), dm_env(name)
    spec = ref.action_spec()
    np.testing.assert_allclose(env.action_low, spec.minimum)
    np.testing.assert_allclose(env.action_high, spec.maximum)
    assert env.dt == pytest.approx(ref.control_timestep())
    assert env.episode_length == ref._step_limit == 1000
    model, ref_model = env.mj_model, ref.physics.model
    assert (model.nq, model.nv, model.nu, model.na) == (
        ref_model.nq,
        ref_model.nv,
        ref_model.nu,
        ref_model.na,
    )
    for field in ("body_mass", "dof_damping", "actuator_gear", "jnt_range", "geom_size", "geom_friction"):
        np.testing.assert_allclose(
            getattr(model, field), getattr(ref_model, field)[: getattr(model, field).shape[0]]
        )
    assert model.opt.timestep == ref_model.opt.timestep and model.opt.solver == ref_model.opt.solver
    assert model.opt.iterations == ref_model.opt.iterations and model.opt.cone == ref_model.opt.cone
    assert (
        model.opt.integrator == ref_model.opt.integrator
        and model.opt.disableflags == ref_model.opt.disableflags
    )
    assert model.opt.density == ref_model.opt.density and model.opt.viscosity == ref_model.opt.viscosity


@pytest.mark.parametrize("name", SIBLINGS)
def test_siblings_share_physics(name):
    """A sibling task's MJX model equals its domain's compiled task's, leaf by leaf (quadruped: but the
    floor plane's size, which only renders, and ``stat.extent``, which MJX does not use)."""
    domain = DMC_TASKS[name][0]
    first = DOMAINS[domain][0]
    leaves, treedef = jax.tree_util.tree_flatten_with_path(make(first).mjx_model)
    other_leaves, other_treedef = jax.tree_util.tree_flatten_with_path(make(name).mjx_model)
    assert treedef == other_treedef
    differ = {
        jax.tree_util.keystr(path)
        for (path, a), (_, b) in zip(leaves, other_leaves)
        if not np.array_equal(np.asarray(a), np.asarray(b))
    }
    if domain == "quadruped":
        assert differ == {".geom_size", ".stat.extent"}, differ
        rows = np.any(make(first).mj_model.geom_size != make(name).mj_model.geom_size, axis=1)
        assert np.flatnonzero(rows).tolist() == [make(name).obj_id("geom", "floor")]
    else:
        assert not differ, differ
    assert make(name).config.frame_skip == make(first).config.frame_skip


def test_task_constants_match_dm_control():
    """Config defaults that carry dm_control's module constants."""
    from dm_control.suite import cheetah, hopper, humanoid, quadruped, walker

    cfg = {name: envs.env_class(name).config_cls() for name in DMC_TASKS}
    assert cfg["cheetah-run"].run_speed == cheetah._RUN_SPEED
    assert (cfg["walker-stand"].move_speed, cfg["walker-walk"].move_speed) == (0, walker._WALK_SPEED)
    assert (
        cfg["walker-run"].move_speed == walker._RUN_SPEED
        and cfg["walker-run"].stand_height == walker._STAND_HEIGHT
    )
    assert (
        cfg["hopper-hop"].hop_speed == hopper._HOP_SPEED
        and cfg["hopper-hop"].stand_height == hopper._STAND_HEIGHT
    )
    assert cfg["humanoid-walk"].move_speed == humanoid._WALK_SPEED
    assert cfg["humanoid-run"].move_speed == humanoid._RUN_SPEED
    assert cfg["humanoid-stand"].stand_height == humanoid._STAND_HEIGHT
    assert cfg["quadruped-walk"].desired_speed == quadruped._WALK_SPEED
    assert cfg["quadruped-run"].desired_speed == quadruped._RUN_SPEED


def test_physics_presets_apply():
    """Faithful by default (the model's own solver settings); the "fast" preset as for the gym tasks."""
    ref = dm_env("walker-walk").physics.model.opt
    faithful = make("walker-walk").mj_model.opt
    fast = envs.make("walker-walk", physics=envs.PHYSICS_PRESETS["fast"])
    assert (faithful.iterations, faithful.ls_iterations) == (ref.iterations, ref.ls_iterations) == (100, 50)
    eulerdamp = int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    assert not faithful.disableflags & eulerdamp
    assert (fast.mj_model.opt.iterations, fast.mj_model.opt.ls_iterations) == (25, 6)
    assert not fast.mj_model.opt.disableflags & eulerdamp  # kept: it is nearly free (docs/envs.md)
    brax = envs.make("walker-walk", physics=envs.PHYSICS_PRESETS["brax"])
    assert brax.mj_model.opt.disableflags & eulerdamp
    custom = envs.make("hopper-hop", physics={"solver": "cg", "iterations": 7})
    assert custom.mj_model.opt.solver == mujoco.mjtSolver.mjSOL_CG and custom.mj_model.opt.iterations == 7


def test_task_config_is_validated():
    env = envs.make("walker-run", stand_height=1.0)
    assert env.config.stand_height == 1.0 and env.config.move_speed == 8.0
    with pytest.raises(ValueError, match="valid"):
        envs.make("walker-run", nope=1)
    with pytest.raises(ValueError, match="reset_noise_scale"):
        envs.make("walker-run", reset_noise_scale=0.1)
    with pytest.raises(ValueError, match="init_tries"):
        envs.make("humanoid-run", init_tries=0)


class Batched:
    """One domain: its first task with jitted, vmapped ``reset`` (which also returns ``sample_init``'s
    draws, so that the test sees them without a compile of their own) and ``step``, a count of their
    traces, and for each sibling task a jitted ``(data, info) -> (obs, reward)`` (no physics)."""

    def __init__(self, name: str, siblings: tuple[str, ...] = ()):
        self.name, self.env = name, make(name)
        self.traces = collections.Counter()

        def reset_with_draws(key):
            self.traces["reset"] += 1
            return self.env.reset(key), self.env.sample_init(key)

        def step(state, action):
            self.traces["step"] += 1
            return self.env.step(state, action)

        self.reset_with_draws = jax.jit(jax.vmap(reset_with_draws))
        self.step = jax.jit(jax.vmap(step))
        self.siblings = {sibling: jax.jit(jax.vmap(_obs_reward(make(sibling)))) for sibling in siblings}
        self.keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
        state, _ = self.reset_with_draws(self.keys)
        state = self.step(state, jnp.zeros((BATCH, self.env.action_size)))
        for fn in self.siblings.values():
            fn(state.pipeline_state, state.info)
        jax.block_until_ready(state)

    def reset(self, keys):
        return self.reset_with_draws(keys)[0]


def _obs_reward(env):
    """``(data, info) -> (obs, reward)`` of ``env`` at a physics state (its step without the physics)."""

    def obs_reward(data, info):
        return env._obs(data, info).astype(jnp.float32), env._reward(data, info)[0].astype(jnp.float32)

    return obs_reward


_BUILT: dict[str, Batched] = {}
_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    """A thread per core: XLA's CPU compile is single-threaded and releases the GIL."""
    return ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1))


def build(
    items: list[tuple[str, tuple[str, ...]]], pool: ThreadPoolExecutor | None = None
) -> dict[str, Batched]:
    """``Batched(name, siblings)`` of each item; the missing ones are built in ``pool`` (default: new)."""
    missing = [item for item in items if item[0] not in _BUILT]
    with contextlib.nullcontext(pool) if pool is not None else _pool() as workers:
        for (name, _), built in zip(missing, workers.map(lambda item: Batched(*item), missing)):
            with _LOCK:
                _BUILT[name] = built
    return {name: _BUILT[name] for name, _ in items}


def build_domains(domains, pool: ThreadPoolExecutor | None = None) -> dict[str, Batched]:
    """The compiled first task (with its siblings) of each of ``domains``, keyed by domain."""
    built = build([(DOMAINS[d][0], DOMAINS[d][1:]) for d in domains], pool)
    return {d: built[DOMAINS[d][0]] for d in domains}


def train_chunk() -> tuple:
    """One chunk of SAC training on fish-swim (the cheapest compile; its per-episode target lives in
    ``State.info``): 8 env steps, 4-step episodes, tiny networks. Returns ``(state, metrics)``."""
    from mjxrl import config
    from mjxrl import trainer as train

    sets = [
        "algo.hidden_sizes=[16,16]",
        "train.num_env_steps=8",
        "train.log_interval=8",
        "train.eval_interval=8",
        "env.episode_length=4",
        "buffer.capacity=16",
        "buffer.batch_size=4",
        "algo.warmup_steps=4",
        "algo.update_after=4",
    ]
    cfg = config.resolve("fish-swim", "sac", sets=sets)
    prog = train.compile_program(cfg)
    return prog.chunk(prog.init(train.seed_keys(cfg)), jnp.asarray(0, jnp.int32))


@pytest.fixture(scope="module")
def compiled() -> dict:
    """The default run's compiled work, built concurrently, longest first: the training chunk (~40 s
    of compile on one core) beside the CI domains (~20 s and ~12 s). ``{"train": ..., domain: Batched}``."""
    with _pool() as pool:
        train_job = pool.submit(train_chunk)
        domains = build_domains(CI_DOMAINS, pool)
        return {"train": train_job.result(), **domains}


def _index(tree, b: int):
    return jax.tree.map(lambda x: np.asarray(x[b]), tree)


def flat_obs(observation) -> np.ndarray:
    """dm_control's ``flatten_observation`` (keys in the OrderedDict's order)."""
    return np.concatenate([np.ravel(v) for v in observation.values()])


def sync_dm_control(ref, data, info) -> None:
    """Put dm_control's physics at the MJX state (and fish-swim's target) and run ``mj_forward``."""
    physics = ref.physics
    for field in ("qpos", "qvel", "act", "qacc_warmstart"):
        getattr(physics.data, field)[:] = np.asarray(getattr(data, field), np.float64)
    physics.data.time = float(data.time)
    if "target" in info:
        physics.named.model.geom_pos["target"] = np.asarray(info["target"], np.float64)
    physics.forward()


class Errors:
    """Observation and reward errors of one task; ``obs_err``/``obs_ref`` are [steps + 1, B, obs]."""

    def __init__(self):
        self.obs_err, self.obs_ref, self.reward = [], [], 0.0

    def add(self, obs, obs_c, reward=None, reward_c=None) -> None:
        self.obs_err.append(np.abs(np.asarray(obs, np.float64) - obs_c))
        self.obs_ref.append(np.abs(obs_c))
        if reward is not None:
            err = np.abs(np.asarray(reward, np.float64) - np.asarray(reward_c)).max()
            self.reward = max(self.reward, float(err))

    def result(self) -> dict:
        return dict(obs_err=np.asarray(self.obs_err), obs_ref=np.asarray(self.obs_ref), reward=self.reward)


def run_parity(batched: Batched, num_steps: int, seed: int = 0) -> dict:
    """Reset (both checks) then ``num_steps`` random-action steps compared with dm_control, per env of the
    batch, for the compiled task and each sibling (dm_control's sibling task on the same ``Physics``).

    Returns ``{task: {obs_err, obs_ref, reward}}`` plus ``state`` (worst qpos/qvel error after a step),
    ``init`` (worst initial-state error) and ``final_state``.
    """
    env, ref = batched.env, dm_env(batched.name)
    tasks = {batched.name: ref.task, **{s: dm_env(s).task for s in batched.siblings}}
    errors = {name: Errors() for name in tasks}

    def ours(state):
        out = {batched.name: (state.obs, state.reward)}
        return out | {s: fn(state.pipeline_state, state.info) for s, fn in batched.siblings.items()}

    ref.reset()
    state, init = batched.reset_with_draws(batched.keys)
    init_err, dm_obs = [], collections.defaultdict(list)
    for b in range(BATCH):
        data, info = _index(state.pipeline_state, b), _index(state.info, b)
        init_err.append(check_initialize_episode(batched.name, ref, _index(init, b), data))
        sync_dm_control(ref, data, info)
        with ref.physics.model.disable("actuation"):
            ref.physics.forward()  # dm_control's after_reset
        for name, task in tasks.items():
            dm_obs[name].append(flat_obs(task.get_observation(ref.physics)))
    for name, (obs, _) in ours(state).items():
        errors[name].add(obs, np.stack(dm_obs[name]))

    state = start_from_rest_pose(env, state)
    rng = np.random.default_rng(seed)
    state_err = 0.0
    for _ in range(num_steps):
        action = rng.uniform(env.action_low, env.action_high, (BATCH, env.action_size)).astype(np.float32)
        nxt = batched.step(state, jnp.asarray(action))
        assert np.all(np.asarray(nxt.done) == 0.0), "DMC tasks never terminate"
        dm_obs, dm_rewards = collections.defaultdict(list), collections.defaultdict(list)
        for b in range(BATCH):
            sync_dm_control(ref, _index(state.pipeline_state, b), _index(state.info, b))
            step = ref.step(action[b])
            dm_obs[batched.name].append(flat_obs(step.observation))
            dm_rewards[batched.name].append(step.reward)
            for name in batched.siblings:
                dm_obs[name].append(flat_obs(tasks[name].get_observation(ref.physics)))
                dm_rewards[name].append(tasks[name].get_reward(ref.physics))
            for field in ("qpos", "qvel"):
                err = np.abs(
                    np.asarray(getattr(nxt.pipeline_state, field)[b]) - getattr(ref.physics.data, field)
                )
                state_err = max(state_err, float(err.max()))
        for name, (obs, reward) in ours(nxt).items():
            errors[name].add(obs, np.stack(dm_obs[name]), reward, dm_rewards[name])
        state = nxt
    out = {name: e.result() for name, e in errors.items()}
    return dict(out, state=state_err, init=float(np.max(init_err)), final_state=state)


def start_from_rest_pose(env, state):
    """Put the batch's last env near the model's rest pose: ``qpos0`` at rest, raised by ``REST_CLEARANCE``
    (standing walkers and hoppers, an upright humanoid/quadruped/fish), so that the reward terms are
    exercised away from 0 too (random initial poses mostly lie on the floor) and the first steps
    include a landing."""
    data = state.pipeline_state
    model = env.mj_model
    qpos0 = np.array(model.qpos0)
    for joint in range(model.njnt):
        adr = model.jnt_qposadr[joint]
        if model.jnt_type[joint] == mujoco.mjtJoint.mjJNT_FREE:
            qpos0[adr + 2] += REST_CLEARANCE
        elif mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, joint) == "rootz":
            qpos0[adr] += REST_CLEARANCE
    rest = {
        "qpos": data.qpos.at[-1].set(jnp.asarray(qpos0, data.qpos.dtype)),
        "qvel": data.qvel.at[-1].set(0.0),
        "act": data.act.at[-1].set(0.0),
    }
    return state.replace(pipeline_state=data.replace(**rest))


class Replay:
    """A stand-in for dm_control's ``task.random`` that returns given numbers in order."""

    def __init__(self, values):
        self.values = [float(v) for v in np.ravel(np.concatenate([np.ravel(v) for v in values]))]
        self.used = 0

    def _take(self, shape) -> np.ndarray | float:
        count = int(np.prod(shape)) if shape else 1
        if self.used + count > len(self.values):
            raise RuntimeError("dm_control drew more random numbers than our reset did")
        out = np.asarray(self.values[self.used : self.used + count])
        self.used += count
        return out.reshape(shape) if shape else float(out[0])

    def uniform(self, low=0.0, high=1.0, size=None):
        value = self._take(size if size is not None else np.broadcast(low, high).shape)
        assert np.all(np.asarray(low) - 1e-6 <= value) and np.all(value <= np.asarray(high) + 1e-6)
        return value

    def randn(self, *shape):
        return self._take(shape)

    def rand(self, *shape):
        return self._take(shape)


def randomize_draws(model, qpos: np.ndarray, rotational: bool = True) -> list:
    """The numbers ``randomize_limited_and_rotational_joints`` must draw to produce ``qpos``."""
    draws = []
    for j in range(model.njnt):
        adr, kind, limited = model.jnt_qposadr[j], model.jnt_type[j], model.jnt_limited[j]
        if kind in (2, 3) and (limited or (rotational and kind == 3)):  # slide / hinge
            draws.append(qpos[adr : adr + 1])
        elif kind == 0 and rotational and not limited:  # free: rand(4), normalised by dm_control
            draws.append(qpos[adr + 3 : adr + 7])
        elif kind == 1:
            raise NotImplementedError("no DMC task here has ball joints")
    return draws


def check_initialize_episode(name: str, ref, init: dict, data) -> float:
    """Run dm_control's own ``initialize_episode`` on our draws; return its worst qpos/qvel error."""
    physics, task = ref.physics, ref.task
    model = physics.model
    domain = DMC_TASKS[name][0]
    qpos = np.asarray(init["qpos"], np.float64)
    if domain == "cheetah":
        draws = [qpos[model.jnt_limited.astype(bool)]]
    elif domain in ("walker", "hopper"):
        draws = randomize_draws(model, qpos)
    elif domain == "humanoid":
        draws = [d for c in np.asarray(init["candidates"], np.float64) for d in randomize_draws(model, c)]
        for candidate, ours in zip(
            np.asarray(init["candidates"], np.float64), np.asarray(init["in_contact"])
        ):
            with physics.reset_context():
                physics.data.qpos[:] = candidate
            assert (physics.data.ncon > 0) == bool(ours), (name, physics.data.ncon)
    elif domain == "fish":
        names = (
            "tail1",
            "tail_twist",
            "tail2",
            "finright_roll",
            "finright_pitch",
            "finleft_roll",
            "finleft_pitch",
        )
        draws = [qpos[3:7], *[qpos[model.jnt_qposadr[model.name2id(n, "joint")]] for n in names]]
        if DMC_TASKS[name][1] == "swim":
            draws.append(np.asarray(init["target"], np.float64))
    elif domain == "quadruped":
        draws = [qpos[3:7]]
    else:
        raise AssertionError(name)
    task._random = Replay(draws)
    with physics.reset_context():
        task.initialize_episode(physics)
    assert task._random.used == len(task._random.values) or domain == "humanoid", (name, task._random.used)
    if domain == "humanoid":
        per_try = len(task._random.values) // len(init["candidates"])
        assert task._random.used == per_try * (int(init["chosen"]) + 1)
    err = max(
        np.abs(physics.data.qpos - np.asarray(data.qpos)).max(), np.abs(physics.data.qvel - data.qvel).max()
    )
    limit = CHEETAH_SETTLE_ATOL if domain == "cheetah" else 1e-5
    assert err <= limit, (name, err)
    return float(err)


def outside(result: dict, atol: float, rtol: float, **_) -> np.ndarray:
    """[steps + 1, B] whether any observation element of that env step is outside ``atol + rtol * |c|``."""
    return (result["obs_err"] > atol + rtol * result["obs_ref"]).any(axis=-1)


def check_parity(result: dict, atol: float, rtol: float, reward_atol: float, outliers: float = 0.0) -> None:
    """Every observation element within ``atol + rtol * |c|`` (on all but a fraction ``outliers`` of the
    env steps), every reward within ``reward_atol``."""
    excess = result["obs_err"] / (atol + rtol * result["obs_ref"])  # [steps + 1, B, obs]
    bad = outside(result, atol, rtol)
    if outliers:
        assert bad.mean() <= outliers, f"{bad.sum()} of {bad.size} env steps outside the tolerance"
    else:
        step, b, elem = np.unravel_index(np.argmax(excess), excess.shape)
        err = result["obs_err"][step, b, elem]
        assert not bad.any(), f"obs[{elem}] env {b} at step {step}: err {err:.3g}"
    assert result["reward"] <= reward_atol, result["reward"]


def check_contract(batched: Batched, state) -> None:
    """dtype/shape stability, finite values, one trace of each function under vmap."""
    env = batched.env
    assert state.obs.dtype == jnp.float32 and state.obs.shape == (BATCH, env.observation_size)
    assert state.reward.dtype == jnp.float32 and state.reward.shape == (BATCH,)
    assert state.done.dtype == jnp.float32 and np.all(np.asarray(state.done) == 0.0)
    assert np.all(np.isfinite(state.obs)) and np.all(np.isfinite(state.reward))
    assert all(np.all(np.isfinite(v)) and v.shape == (BATCH,) for v in state.metrics.values())
    assert np.all((0.0 <= np.asarray(state.reward)) & (np.asarray(state.reward) <= 1.0))
    assert dict(batched.traces) == {"reset": 1, "step": 1}, batched.traces


def check_domain(batched: Batched) -> None:
    result = run_parity(batched, PARITY_STEPS)
    for name in (batched.name, *batched.siblings):
        check_parity(result[name], **TOL[name])
    check_contract(batched, result["final_state"])


@pytest.mark.parametrize("domain", CI_DOMAINS)
def test_parity_with_dm_control(compiled, domain):
    check_domain(compiled[domain])


@pytest.mark.slow
@pytest.mark.parametrize("domain", [d for d in DOMAINS if d not in CI_DOMAINS])
def test_parity_with_dm_control_all(domain):
    check_domain(build_domains([d for d in DOMAINS if d not in CI_DOMAINS])[domain])


@pytest.mark.slow
@pytest.mark.parametrize("name", SIBLINGS)
def test_sibling_task_compiles_and_steps_as_its_domain(name):
    """Every sibling's own jitted reset/step: finite, dtype/shape stable, traced once, and the same
    physics as its domain's compiled task (the same states from the same keys and actions)."""
    domain = DMC_TASKS[name][0]
    own = build([(n, ()) for n in SIBLINGS])[name]
    first = build_domains([domain])[domain]
    state, first_state = own.reset(own.keys), first.reset(first.keys)
    np.testing.assert_allclose(state.pipeline_state.qpos, first_state.pipeline_state.qpos, atol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(3):
        low, high = own.env.action_low, own.env.action_high
        action = jnp.asarray(rng.uniform(low, high, (BATCH, own.env.action_size)).astype(np.float32))
        state, first_state = own.step(state, action), first.step(first_state, action)
        for field in ("qpos", "qvel"):
            ours, theirs = getattr(state.pipeline_state, field), getattr(first_state.pipeline_state, field)
            np.testing.assert_allclose(ours, theirs, atol=1e-4, rtol=1e-4)
    check_contract(own, state)


def test_train_chunk_on_a_dmc_task(compiled):
    """``train_chunk``: every episode ends by the time limit, so every stored transition bootstraps
    (discount 1) and keeps the true final observation; the learner stays finite."""
    from mjxrl import trainer as train

    state, out = compiled["train"]
    size = int(state.buffer.size[0])
    assert size == 8 and int(state.env_steps[0]) == 8
    data = jax.tree.map(lambda x: np.asarray(x[0, :size]), state.buffer.data)
    assert data.obs.shape == (8, 24)
    np.testing.assert_array_equal(data.discount, 1.0)
    assert float(out["episodes"][0]) == 2 and float(out["train_length_mean"][0]) == 4
    inner = np.array([0, 1, 2, 4, 5, 6])
    np.testing.assert_allclose(data.next_obs[inner], data.obs[inner + 1], atol=1e-6)
    assert np.abs(data.next_obs[3] - data.obs[4]).max() > 1e-3  # a fresh episode starts at row 4
    assert bool(train.all_finite(state.learner))
    assert np.all(np.isfinite(np.asarray(out["env/reward_in_target"])))


@pytest.mark.slow
def test_cli_trains_sac_on_cheetah_run(tmp_path):
    """``mjxrl train --env cheetah-run --algo sac`` end to end (faithful physics, settling reset)."""
    import csv

    from mjxrl.cli import main

    out = tmp_path / "run"
    tiny = [
        "algo.hidden_sizes=[16,16]",
        "train.eval_episodes=1",
        "train.log_interval=10",
        "train.eval_interval=20",
        "env.episode_length=8",
        "buffer.capacity=64",
        "buffer.batch_size=8",
        "algo.warmup_steps=5",
        "algo.update_after=5",
    ]
    argv = ["train", "--env", "cheetah-run", "--algo", "sac", "--steps", "20", "--out", str(out), "--quiet"]
    assert main([*argv, *[arg for s in tiny for arg in ("--set", s)]]) == 0
    with open(out / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["env_steps"], r["length_mean"]) for r in rows] == [("20", "8")]
    assert 0.0 <= float(rows[0]["return_mean"]) <= 8.0


def _report(domains: list[str], num_steps: int = PARITY_STEPS, seed: int = 0) -> None:
    built = build_domains(domains)
    for domain in domains:
        result = run_parity(built[domain], num_steps, seed)
        print(domain, dict(state=result["state"], init=result["init"]), flush=True)
        for name in DOMAINS[domain]:
            err, ref = result[name]["obs_err"], result[name]["obs_ref"]
            worst = np.unravel_index(np.argmax(err), err.shape)
            summary = dict(
                obs_max_abs=float(err.max()),
                obs_max_rel=float((err / (1.0 + ref)).max()),
                worst_elem=int(worst[2]),
                worst_ref=float(ref[worst]),
                reward=result[name]["reward"],
                steps_outside_tol=int(np.sum(outside(result[name], **TOL[name]))),
                env_steps=int(err.shape[0] * err.shape[1]),
            )
            print(" ", name, summary, flush=True)


if __name__ == "__main__":
    # python tests/test_dmc.py [domains] [--steps=N] [--seed=S]
    flags = dict(a[2:].split("=") for a in sys.argv[1:] if a.startswith("--"))
    names = [a for a in sys.argv[1:] if not a.startswith("--")] or list(DOMAINS)
    _report(names, int(flags.get("steps", PARITY_STEPS)), int(flags.get("seed", 0)))


class StagedPoint(Point):
    """``point`` with a 5-stage reset in the staged-reset protocol of envs/_dmc.py (random position
    and velocity, then zero-control physics steps that move it): the wrapper's staging logic, which
    is task-independent, at the compile cost of ``point`` instead of cheetah's."""

    reset_stages = 5

    def begin_reset(self, rng):
        q, v = jax.random.normal(rng, (2, 2))
        return {"data": self.pipeline_init(q, v)}

    def advance_reset(self, pending):
        return {"data": self.pipeline_step(pending["data"], jnp.zeros(2))}

    def finish_reset(self, pending):
        data, zero = pending["data"], jnp.zeros(())
        return self.make_state(data, self._obs(data), zero, zero, {"reward_dist": zero, "reward_ctrl": zero})

    reset = _dmc.DmcTask.reset  # the staged protocol's own composition of the three parts


def _staged_cheetah():
    env = envs.make("cheetah-run", settle_steps=6)
    assert env.reset_stages == 5  # the first of the 6 settling steps is taken by initial_data
    return env


@pytest.mark.parametrize("make", [StagedPoint, pytest.param(_staged_cheetah, marks=pytest.mark.slow)])
def test_staged_reset_starts_are_the_tasks_own_resets(make):
    """A staged reset (cheetah's settling, envs/wrappers.py) is spread over the previous episode:
    every auto-reset start equals the task's own ``reset`` of the key split off when the previous
    episode started, both when the episode ends before the stages are done (the first, cut after 2
    steps of 5 stages) and when they finish in time (the second, 9 steps). The default run checks the
    wrapper on a cheap 5-stage task; ``-m slow`` on cheetah-run itself."""
    env = make()
    wrapped = envs.TrainingEnv(env, episode_length=9)
    assert wrapped.reset_stages == 5
    assert envs.TrainingEnv(env, episode_length=9, staged_reset=False).reset_stages == 0
    step, reset = jax.jit(wrapped.step), jax.jit(env.reset)
    key = jax.random.PRNGKey(3)
    state = jax.jit(wrapped.reset)(key)
    key, first = jax.random.split(key)
    np.testing.assert_allclose(state.obs, reset(first).obs, atol=1e-6)
    key, upcoming = jax.random.split(key)  # the second episode's start key, drawn at the first reset
    action = 0.5 * jnp.ones(env.action_size)

    def check_start(state):
        nonlocal key, upcoming
        expected = reset(upcoming)
        np.testing.assert_allclose(state.obs, expected.obs, atol=1e-5)
        np.testing.assert_allclose(state.pipeline_state.qvel, expected.pipeline_state.qvel, atol=1e-5)
        assert int(state.info["pending_left"]) == 5
        key, upcoming = jax.random.split(key)

    state = step(state, action)
    assert int(state.info["pending_left"]) == 4
    info = dict(state.info, steps=jnp.asarray(8, jnp.int32))  # the time limit hits at the next step
    state = step(state.replace(info=info), action)
    assert float(state.done) == 1.0
    check_start(state)  # 3 stages were left: the while_loop finished them
    for t in range(9):
        state = step(state, action)
        assert float(state.done) == (t == 8)
        if t < 8:
            assert int(state.info["pending_left"]) == max(4 - t, 0)
    check_start(state)
    # A settled start is not the unsettled sample: the stages did run.
    unsettled = jax.jit(lambda k: env.finish_reset(env.begin_reset(k)))(upcoming)
    assert not np.allclose(reset(upcoming).obs, unsettled.obs, atol=1e-3)
