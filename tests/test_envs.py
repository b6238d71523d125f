"""Env tests: every registered env jits, the gym tasks match gymnasium's C MuJoCo envs step by step,
and the training wrapper separates termination from truncation.

MJX compiles are the cost here (tens of seconds per model on CPU), so each env's ``reset`` and ``step``
are jitted once per module (``compiled`` fixture) and shared by every test; the wrapper test drives
``TrainingEnv`` eagerly around those same compiled functions instead of compiling it again.

Parity runs in float32 (MJX's default and what training uses) against gymnasium's float64 C env, one
env step at a time from the same state: before every step the C data is set to the MJX state (qpos,
qvel, warm start, ctrl, and the body positions ``xpos``/``xipos`` that gymnasium reads as the "before"
position), then both take the same action. ``python tests/test_envs.py --x64`` reruns it in float64
(the numbers in docs/envs.md); the ``slow`` test does that in a subprocess with tight tolerances.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mjxrl.envs.base import apply_physics

from mjxrl import envs

GYM_IDS = {
    "hopper": "Hopper-v5",
    "walker2d": "Walker2d-v5",
    "halfcheetah": "HalfCheetah-v5",
    "ant": "Ant-v5",
    "humanoid": "Humanoid-v5",
}

#: Physics used for parity where the model's own differs between MJX and C (see docs/envs.md). Empty:
#: every task runs its registered physics. (Until issue 31 ant ran elliptic cones here, because MJX's
#: plane-capsule collider turned its pyramidal friction cones; ``env.physics.faithful_contacts``, on
#: by default, now gives C MuJoCo's contact frame: envs/contacts.py.)
PARITY_PHYSICS: dict[str, dict] = {}

#: float32 parity tolerances: |mjx - c| <= atol + rtol * |c| per element (obs), |mjx - c| <= reward_atol
#: for the reward and every scalar of gymnasium's info. ~10x-30x above the measured maxima
#: (docs/envs.md); a wrong term, sign, index, clip or dt gives errors of order 1e-2 .. 1e2.
F32_TOL = {
    "hopper": dict(atol=1e-3, rtol=1e-3, reward_atol=1e-4),
    "walker2d": dict(atol=1e-3, rtol=1e-3, reward_atol=1e-4),
    "halfcheetah": dict(atol=2e-3, rtol=1e-3, reward_atol=1e-4),
    "ant": dict(atol=2e-2, rtol=1e-2, reward_atol=2e-3),
    "humanoid": dict(atol=5e-3, rtol=5e-3, reward_atol=3e-3),
}
#: float64 tolerances (slow test); obs is float32 by contract, hence atol/rtol above float32's epsilon.
F64_TOL = {
    "hopper": dict(atol=1e-6, rtol=1e-6, reward_atol=1e-6),
    "walker2d": dict(atol=1e-6, rtol=1e-6, reward_atol=1e-6),
    "halfcheetah": dict(atol=1e-5, rtol=1e-6, reward_atol=1e-6),
    "ant": dict(atol=3e-2, rtol=1e-2, reward_atol=2e-3),
    "humanoid": dict(atol=5e-3, rtol=5e-3, reward_atol=3e-3),
}
#: Env steps of the parity run allowed outside the obs/reward tolerance (``terminated`` must always
#: agree). ant: MJX 3.17's RK4 differs from C's where a contact crosses its margin inside a step (the
#: same state gives the same error in float64 and with either plane-capsule collider; docs/envs.md,
#: "What differs from gymnasium", 9.); with MJX's own collider 13 of ant's 40 steps fail.
OUTLIERS = {"ant": 2}
PARITY_STEPS = 40
#: The envs this module compiles: the gym-style tasks and point (the DeepMind Control tasks are
#: compiled and checked in tests/test_dmc.py).
LOCAL_ENVS = [*GYM_IDS, "point"]


class Compiled:
    """One env with its jitted ``reset``/``step`` (and ``action_size`` etc. passed through)."""

    def __init__(self, env):
        self.env = env
        self.reset = jax.jit(env.reset)
        self.step = jax.jit(env.step)

    def __getattr__(self, name):
        return getattr(self.env, name)


#: Every (env, physics) the default run compiles, slowest first (seconds of CPU compile, measured).
#: walker2d and halfcheetah (planar like hopper, sharing its code paths) and ant's own physics are
#: compiled only by ``-m slow``, which checks them the same way (and every env in float64).
COMPILE_COST = {"humanoid": 50, "hopper": 28, "ant": 25, "walker2d": 25, "halfcheetah": 13, "point": 3}
CI_ENVS = ("hopper", "ant", "humanoid", "point")
#: The physics each env is compiled with in the default run (ant: its parity physics only).
CI_PHYSICS = {name: PARITY_PHYSICS.get(name) for name in CI_ENVS}
NEEDED = sorted(CI_PHYSICS.items(), key=lambda item: -COMPILE_COST[item[0]])


def _ci(names):
    """``names`` as test parameters, those the default run does not compile marked ``slow``."""
    return [n if n in CI_ENVS else pytest.param(n, marks=pytest.mark.slow) for n in names]


#: (env, physics) of the reset/step check: the default run's set, and under ``-m slow`` every env
#: whose registered physics the default run does not compile.
RESET_STEP = [pytest.param(n, p, id=n) for n, p in CI_PHYSICS.items()] + [
    pytest.param(n, None, id=f"{n}-registered", marks=pytest.mark.slow)
    for n in LOCAL_ENVS
    if n not in CI_PHYSICS or CI_PHYSICS[n] is not None
]


def _physics_key(physics: dict | None) -> str:
    return json.dumps(physics, sort_keys=True)


def _build(item) -> Compiled:
    name, physics = item
    env = Compiled(envs.make(name, physics=physics))
    state = env.reset(jax.random.PRNGKey(0))
    jax.block_until_ready(env.step(state, jnp.zeros(env.action_size)))
    return env


@pytest.fixture(scope="module")
def compiled():
    """``compiled(name, physics=None)`` -> ``Compiled``, built once per module: the default run's set
    up front, anything else (``-m slow``) on first use.

    XLA's CPU compile is single-threaded and releases the GIL, so compiling the envs on a thread
    per core divides this module's dominant cost by the number of cores.
    """
    with ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1)) as pool:
        built = dict(zip([(n, _physics_key(p)) for n, p in NEEDED], pool.map(_build, NEEDED)))

    def get(name, physics=None):
        key = (name, _physics_key(physics))
        if key not in built:
            built[key] = _build((name, physics))
        return built[key]

    return get


def c_env(name: str, physics: envs.Physics, **kwargs):
    """gymnasium's own (unwrapped) C MuJoCo env, with the same physics knobs applied as ours."""
    env = gymnasium.make(GYM_IDS[name], **kwargs).unwrapped
    apply_physics(env.model, physics)  # humanoid: PGS -> Newton, as MJX must
    return env


def sync_c_to_mjx(c, data) -> None:
    """Put gymnasium's C data at the MJX state, including what gymnasium reads before ``mj_step``."""
    c.data.time = float(data.time)
    for field in ("qpos", "qvel", "qacc_warmstart", "ctrl", "xpos", "xipos"):
        getattr(c.data, field)[:] = np.asarray(getattr(data, field), np.float64)


def run_parity(env, name: str, num_steps: int, seed: int = 0) -> dict:
    """Step MJX freely with random actions; before each step re-sync C to it, step both, record errors.

    Returns per-step arrays ``obs_err`` (|mjx - c|) and ``obs_ref`` (|c|), the worst ``reward`` error,
    ``state`` (worst qpos/qvel error), ``info`` (worst error per gymnasium info key), how often C
    terminated and how often the two disagreed on it.
    """
    c = c_env(name, env.physics)
    state = env.reset(jax.random.PRNGKey(seed))
    c.reset(seed=seed)
    c.set_state(np.asarray(state.pipeline_state.qpos, np.float64), np.asarray(state.pipeline_state.qvel))
    obs_err = [np.abs(np.asarray(state.obs, np.float64) - c._get_obs())]
    obs_ref = [np.abs(c._get_obs())]
    rng = np.random.default_rng(seed)
    reward_err, state_err, info_err, num_terminated, num_mismatch = [0.0], 0.0, {}, 0, 0
    info_step_err = [0.0]  # per step, the worst info scalar
    for _ in range(num_steps):
        action = rng.uniform(c.action_space.low, c.action_space.high).astype(np.float32)
        sync_c_to_mjx(c, state.pipeline_state)
        obs_c, reward_c, terminated_c, _, info_c = c.step(action)
        state = env.step(state, jnp.asarray(action))
        obs_err.append(np.abs(np.asarray(state.obs, np.float64) - obs_c))
        obs_ref.append(np.abs(obs_c))
        reward_err.append(abs(float(state.reward) - float(reward_c)))
        for field in ("qpos", "qvel"):  # the physics alone (obs is float32 by contract, even in x64)
            err = np.abs(np.asarray(getattr(state.pipeline_state, field)) - getattr(c.data, field)).max()
            state_err = max(state_err, float(err))
        info_step_err.append(0.0)
        for key, value in info_c.items():
            if np.ndim(value) == 0:  # scalars; humanoid's tendon arrays are not ours to log
                err = abs(float(state.metrics[key]) - float(value))
                info_err[key] = max(info_err.get(key, 0.0), err)
                info_step_err[-1] = max(info_step_err[-1], err)
        num_terminated += bool(terminated_c)
        num_mismatch += bool(terminated_c) != bool(state.done)
    return dict(
        obs_err=np.stack(obs_err),
        obs_ref=np.stack(obs_ref),
        reward_err=np.asarray(reward_err),  # per step, 0 for the reset
        info_step_err=np.asarray(info_step_err),  # per step, 0 for the reset
        reward=max(reward_err),
        state=state_err,
        info=info_err,
        num_terminated=num_terminated,
        num_mismatch=num_mismatch,
    )


def check_parity(result: dict, atol: float, rtol: float, reward_atol: float, outliers: int = 0) -> None:
    """Every step within the tolerances (obs, reward, info), but at most ``outliers`` env steps;
    ``terminated`` agrees on every step."""
    excess = result["obs_err"] / (atol + rtol * result["obs_ref"])
    bad = (excess.max(axis=1) > 1.0) | (np.asarray(result.get("reward_err", [0.0])) > reward_atol)
    bad |= np.asarray(result.get("info_step_err", [0.0])) > max(reward_atol, atol)
    if outliers:
        assert bad.sum() <= outliers, f"steps {bad.nonzero()[0]} outside the tolerance ({outliers} allowed)"
        assert result["num_mismatch"] == 0, result
        return
    step, elem = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess.max() <= 1.0, f"obs[{elem}] at step {step}: err {result['obs_err'][step, elem]:.3g}"
    assert result["reward"] <= reward_atol, result["reward"]
    for key, err in result["info"].items():
        assert err <= max(reward_atol, atol), (key, err)
    assert result["num_mismatch"] == 0, result


def test_every_registered_env_is_covered():
    """Every registered env is compiled and checked by one module: the gym-style tasks and point here,
    the DeepMind Control tasks (``dmc_*`` modules) in tests/test_dmc.py (one compile per dm_control
    domain, shared with its parity checks against dm_control)."""
    dmc = {name for name, target in envs.ENVS.items() if target.startswith("dmc_")}
    assert set(envs.list_envs()) == set(LOCAL_ENVS) | dmc
    assert not set(LOCAL_ENVS) & dmc


@pytest.mark.parametrize("name, physics", RESET_STEP)
def test_every_env_resets_and_steps_under_jit(compiled, name, physics):
    assert name in envs.list_envs()
    env = compiled(name, physics)
    state = env.reset(jax.random.PRNGKey(1))
    action = jnp.full((env.action_size,), 0.3, jnp.float32)
    for _ in range(2):
        state = env.step(state, action)
    assert state.obs.dtype == jnp.float32 and state.obs.shape == (env.observation_size,), name
    assert np.all(np.isfinite(state.obs)) and np.isfinite(state.reward), name
    assert all(np.isfinite(v) for v in state.metrics.values()), name
    assert state.done in (0.0, 1.0)
    if name in GYM_IDS:
        reference = gymnasium.make(GYM_IDS[name])
        assert state.obs.shape == reference.observation_space.shape, name
        assert (env.action_size,) == reference.action_space.shape, name
        np.testing.assert_array_equal(env.action_low, reference.action_space.low)
        np.testing.assert_array_equal(env.action_high, reference.action_space.high)
        assert env.dt == pytest.approx(reference.unwrapped.dt), name
        assert env.episode_length == reference.spec.max_episode_steps, name


@pytest.mark.parametrize(
    "name", [n if n == "ant" else pytest.param(n, marks=pytest.mark.slow) for n in GYM_IDS]
)
def test_vmap_traces(name):
    """reset/step batch under vmap (traced with eval_shape: batching errors surface at trace time).

    Tracing alone takes 3-11 s per env on CPU, so the default run traces ant (contacts, RK4,
    rne_postconstraint); ``-m slow`` traces the rest.
    """
    env = envs.make(name)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    states = jax.eval_shape(jax.vmap(env.reset), keys)
    actions = jax.ShapeDtypeStruct((3, env.action_size), jnp.float32)
    nxt = jax.eval_shape(jax.vmap(env.step), states, actions)
    assert nxt.obs.shape == (3, env.observation_size) and nxt.obs.dtype == jnp.float32
    assert nxt.reward.shape == nxt.done.shape == (3,)
    assert all(v.shape == (3,) for v in nxt.metrics.values())


@pytest.mark.parametrize("name", list(GYM_IDS))
def test_config_matches_gymnasium_constructor(name):
    """Every v5 constructor argument (but rendering ones) is a config field with gymnasium's default."""
    reference = type(gymnasium.make(GYM_IDS[name]).unwrapped)
    params = inspect.signature(reference.__init__).parameters
    expected = {
        k: p.default for k, p in params.items() if k not in ("self", "kwargs", "default_camera_config")
    }
    config_cls = envs.env_class(name).config_cls
    fields = {f.name: f.default for f in dataclasses.fields(config_cls)}
    assert set(fields) == set(expected), set(fields) ^ set(expected)
    for key, default in expected.items():
        assert fields[key] == default, (name, key, fields[key], default)


@pytest.mark.parametrize(
    "name, overrides",
    [
        ("hopper", {"exclude_current_positions_from_observation": False}),
        (
            "ant",
            {"include_cfrc_ext_in_observation": False, "exclude_current_positions_from_observation": False},
        ),
        ("humanoid", {"include_cinert_in_observation": False, "include_cvel_in_observation": False}),
    ],
)
def test_observation_options_match_gymnasium(name, overrides):
    env = envs.make(name, **overrides)  # observation_size traces reset (no compile)
    assert (env.observation_size,) == gymnasium.make(GYM_IDS[name], **overrides).observation_space.shape


@pytest.mark.parametrize("name", list(GYM_IDS))
def test_reset_noise_distribution_matches_gymnasium(name):
    """Initial qpos noise is U(-s, s); qvel noise is U(-s, s) or s * N(0, 1) exactly where gymnasium's is."""
    env = envs.env_class(name)()
    scale = env.config.reset_noise_scale
    c = gymnasium.make(GYM_IDS[name]).unwrapped
    c_qvel = []
    for seed in range(200):
        c.reset(seed=seed)
        c_qvel.append(c.data.qvel.copy())
    c_qvel = np.stack(c_qvel)
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    qpos, qvel = jax.vmap(lambda k: env.reset_noise(k, scale, scale, qvel_normal=env.qvel_noise_normal))(keys)
    qvel = np.asarray(qvel)
    assert np.all(np.abs(np.asarray(qpos) - c.init_qpos) <= scale)
    c_is_normal = np.abs(c_qvel).max() > scale
    assert (np.abs(qvel).max() > scale) == c_is_normal
    expected_std = scale if c_is_normal else scale / np.sqrt(3.0)
    assert np.std(qvel) == pytest.approx(expected_std, rel=0.1)
    assert np.std(c_qvel) == pytest.approx(expected_std, rel=0.1)


@pytest.mark.parametrize("name", _ci(GYM_IDS))
def test_parity_with_gymnasium_float32(compiled, name):
    env = compiled(name, PARITY_PHYSICS.get(name))
    result = run_parity(env, name, PARITY_STEPS)
    check_parity(result, **F32_TOL[name], outliers=OUTLIERS.get(name, 0))
    if name in ("hopper", "humanoid"):  # random actions topple these within 40 steps: both flags seen
        assert 0 < result["num_terminated"] < PARITY_STEPS


def test_ant_cfrc_ext_is_computed_and_clipped(compiled):
    """Ant dropped onto the floor: its observation carries the clipped contact forces, as gymnasium's."""
    env = compiled("ant", PARITY_PHYSICS.get("ant"))
    state = env.reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(state.obs[27:], 0.0)  # gymnasium's mj_forward leaves cfrc_ext at 0
    max_force, contact_cost = [], []
    for _ in range(12):  # lands by the 4th step, then bounces on and off the floor
        state = env.step(state, jnp.zeros(env.action_size))
        max_force.append(float(np.abs(state.obs[27:]).max()))
        contact_cost.append(-float(state.metrics["reward_contact"]))
    assert max(max_force) == pytest.approx(1.0), max_force  # forces of ~10 N clipped to [-1, 1]
    assert all(f <= 1.0 for f in max_force)
    assert all((f > 0) == (c > 0) for f, c in zip(max_force, contact_cost)), (max_force, contact_cost)


def steep_ant_pose(m):
    """C data of an ant pose with two feet on the floor, one capsule steeper than 60 degrees (its axis'
    projection on the floor < 0.5, where MJX's own collider swaps the tangent) and one shallower."""
    import mujoco

    d = mujoco.MjData(m)
    d.qpos[7:] = np.random.default_rng(0).uniform(m.jnt_range[1:, 0], m.jnt_range[1:, 1])
    d.qpos[2] = 0.58
    mujoco.mj_forward(m, d)
    steep = []
    for con in d.contact[: d.ncon]:
        cap = max(con.geom, key=lambda g: m.geom_type[g])
        steep.append(np.linalg.norm(d.geom_xmat[cap].reshape(3, 3)[:2, 2]) < 0.5)
    assert d.ncon == 2 and sorted(steep) == [False, True], steep
    return d, steep


def test_faithful_contacts_switch():
    """``env.physics.faithful_contacts`` (default on) gives C MuJoCo's plane-capsule contact frame; an env
    with it off, in the same process, still gets MJX's own (a world axis for a capsule steeper than 60
    degrees). One ant pose with a steep and a shallow foot on the floor, MJX's collision run eagerly on
    C's kinematics (no compile). envs/contacts.py says why it matters (pyramidal cones)."""
    from mjxrl.envs import contacts
    from mujoco import mjx

    on, off = envs.make("ant"), envs.make("ant", physics={"faithful_contacts": False})
    assert contacts.is_marked(on.mjx_model) and not contacts.is_marked(off.mjx_model)
    m = on.mj_model
    d, steep = steep_ant_pose(m)
    frames = {}
    for name, env in (("on", on), ("off", off)):
        c = mjx.collision(env.mjx_model, mjx.put_data(m, d, impl="jax"))._impl.contact
        frames[name] = []
        for con in d.contact[: d.ncon]:
            (k,) = [k for k in range(len(c.dist)) if sorted(np.asarray(c.geom[k])) == sorted(con.geom)
                    and np.allclose(c.pos[k], con.pos, atol=1e-5)]
            frames[name].append(np.asarray(c.frame[k]))
    for con, is_steep, f_on, f_off in zip(d.contact[: d.ncon], steep, frames["on"], frames["off"]):
        np.testing.assert_allclose(f_on, con.frame.reshape(3, 3), atol=1e-5)  # C's frame
        if is_steep:  # MJX's rule: (0, 1, 0) for a floor normal (0, 0, 1)
            np.testing.assert_allclose(f_off[1], [0.0, 1.0, 0.0], atol=1e-6)
            assert np.abs(f_off - con.frame.reshape(3, 3)).max() > 0.1
        else:
            np.testing.assert_allclose(f_off, f_on, atol=1e-6)
    with pytest.raises(ValueError, match="faithful_contacts"):
        envs.Physics(faithful_contacts="yes").validate()


def test_termination_vs_truncation(compiled):
    hopper = compiled("hopper")
    action = jnp.zeros(hopper.action_size)

    wrapped = envs.TrainingEnv(hopper, episode_length=1000)
    state = wrapped.reset(jax.random.PRNGKey(0))
    tipped = state.pipeline_state.replace(qpos=state.pipeline_state.qpos.at[2].set(0.5))  # angle > 0.2
    state = state.replace(pipeline_state=tipped)
    raw = hopper.step(state.replace(info={}), action)
    nxt = wrapped.step(state, action)
    assert float(raw.done) == 1.0
    assert float(nxt.info["terminated"]) == 1.0 and float(nxt.info["truncated"]) == 0.0
    assert float(nxt.done) == 1.0
    np.testing.assert_array_equal(nxt.info["final_obs"], raw.obs)
    _assert_fresh_reset(hopper, nxt)

    wrapped = envs.TrainingEnv(hopper, episode_length=3)
    state = wrapped.reset(jax.random.PRNGKey(1))
    for _ in range(2):
        state = wrapped.step(state, action)
        assert float(state.done) == 0.0 and float(state.info["truncated"]) == 0.0
    raw = hopper.step(state.replace(info={}), action)
    assert float(raw.done) == 0.0  # still healthy: the episode ends by the time limit only
    nxt = wrapped.step(state, action)
    assert float(nxt.info["truncated"]) == 1.0 and float(nxt.info["terminated"]) == 0.0
    assert float(nxt.done) == 1.0 and int(nxt.info["completed_length"]) == 3
    np.testing.assert_array_equal(nxt.info["final_obs"], raw.obs)
    _assert_fresh_reset(hopper, nxt)


def _assert_fresh_reset(hopper: Compiled, state) -> None:
    """The returned state is a new episode: step 0, obs of its own (fresh) physics state near the start."""
    assert int(state.info["steps"]) == 0
    assert not np.array_equal(state.obs, state.info["final_obs"])
    data = state.pipeline_state
    np.testing.assert_allclose(state.obs, np.concatenate([data.qpos[1:], data.qvel]), atol=1e-6)
    scale = hopper.config.reset_noise_scale
    assert np.all(np.abs(np.asarray(data.qpos) - hopper.mj_model.qpos0) <= scale + 1e-6)
    assert np.all(np.abs(np.asarray(data.qvel)) <= scale + 1e-6)


@pytest.mark.slow
def test_parity_with_gymnasium_float64():
    """float64 MJX (subprocess, JAX_ENABLE_X64=1) against C, with the tighter float64 tolerances."""
    results = _x64_subprocess(list(GYM_IDS))
    for name, result in results.items():
        for key in ("obs_err", "obs_ref"):
            result[key] = np.asarray(result[key])
        check_parity(result, **F64_TOL[name], outliers=OUTLIERS.get(name, 0))


def _x64_subprocess(names: list[str]) -> dict:
    env_vars = dict(os.environ, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--json", *names],
        env=env_vars,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _report(names: list[str], as_json: bool, physics_override: dict | None = None) -> None:
    """Print parity results (``python tests/test_envs.py [--x64] [--json] [--pyramidal] [--mjx-contacts]
    names``)."""
    results = {}
    for name in names:
        physics = physics_override if physics_override is not None else PARITY_PHYSICS.get(name)
        env = Compiled(envs.make(name, physics=physics))
        result = run_parity(env, name, PARITY_STEPS)
        if as_json:
            result = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in result.items()}
        else:
            err, ref = result.pop("obs_err"), result.pop("obs_ref")
            tol = (F64_TOL if jax.config.jax_enable_x64 else F32_TOL)[name]
            bad = (err / (tol["atol"] + tol["rtol"] * ref)).max(axis=1) > 1
            bad |= result.pop("reward_err") > tol["reward_atol"]
            result["steps_outside_tol"] = int(bad.sum())
            result.pop("info_step_err")
            result.update(obs_max_abs=float(err.max()), obs_max_rel=float((err / (1.0 + ref)).max()))
        results[name] = result
        if not as_json:
            print(name, physics, "x64" if jax.config.jax_enable_x64 else "f32", result, flush=True)
    if as_json:
        print(json.dumps(results))


if __name__ == "__main__":
    args = sys.argv[1:]
    if "--x64" in args:
        jax.config.update("jax_enable_x64", True)
    override = {"cone": "pyramidal"} if "--pyramidal" in args else None
    if "--mjx-contacts" in args:  # MJX's own plane-capsule collider (env.physics.faithful_contacts=false)
        override = {**(override or {}), "faithful_contacts": False}
    _report([a for a in args if not a.startswith("--")] or list(GYM_IDS), "--json" in args, override)
