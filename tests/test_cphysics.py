"""The C MuJoCo physics path (``env.physics.impl=c``, envs/cphysics.py): trajectories equal gymnasium's
and dm_control's C envs step for step, batching over seeds x envs, the training wrapper's auto-reset,
edits of the public state, the bad-state guard, and a short training run.

Unlike the jax path's parity tests (tests/test_envs.py, which re-sync C to MJX before every step and
allow float32 tolerances), these run BOTH sides freely from the same initial state: the physics state
must stay bit-identical (it is the same engine in float64), observations equal the float32 cast of
the C env's, and rewards (computed in float32 from float32 fields) agree to float32 rounding.
Compiles are cheap here (~1 s per env: the physics is one callback), so every gym task is covered.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mjxrl.envs import cphysics
from mjxrl.envs.base import resolve_impl
from test_envs import GYM_IDS, c_env

from mjxrl import config, envs
from mjxrl import trainer as train

STEPS = 30
#: float32 rounding of rewards/metrics computed from float32 fields (measured <= 5e-7).
REWARD_ATOL = 1e-5


class Jitted:
    def __init__(self, env):
        self.env, self.reset, self.step = env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def make():
    built = {}

    def get(name, **physics):
        key = (name, tuple(sorted(physics.items())))
        if key not in built:
            built[key] = Jitted(envs.make(name, physics={"impl": "c", **physics}))
        return built[key]

    return get


def exact(state_or_data, env):
    data = getattr(state_or_data, "pipeline_state", state_or_data)
    return cphysics.exact_state(data, env.mj_model)


def test_impl_resolution_and_refusal_off_the_cpu():
    assert resolve_impl("c", "cpu") == "c"
    with pytest.raises(ValueError, match="only on the CPU backend"):
        resolve_impl("c", "gpu")
    with pytest.raises(ValueError, match="valid: auto, jax, warp, c"):
        resolve_impl("pgs", "cpu")
    env = envs.make("point", physics={"impl": "c"})
    assert env.impl == "c" and isinstance(env.make_data(), cphysics.CData)


@pytest.mark.parametrize("name", list(GYM_IDS))
def test_trajectory_equals_gymnasium(make, name):
    """Free-running: C MuJoCo through the callback and gymnasium's own env, same start and actions.

    Default physics everywhere, ant's pyramidal cones included (the jax path cannot match those,
    docs/envs.md); humanoid runs Newton on both sides (``apply_physics``, as the other impls do).
    Ant and humanoid read ``cfrc_ext`` (``mj_rnePostConstraint`` after the step, as gymnasium)."""
    env = make(name)
    ref = c_env(name, env.env.physics)
    state = env.reset(jax.random.PRNGKey(0))
    start = exact(state, env.env)
    ref.reset(seed=0)
    ref.set_state(start["qpos"], start["qvel"])
    np.testing.assert_array_equal(state.obs, ref._get_obs().astype(np.float32))
    rng = np.random.default_rng(0)
    forces = 0.0
    for t in range(STEPS):
        action = rng.uniform(ref.action_space.low, ref.action_space.high).astype(np.float32)
        obs_c, reward_c, terminated_c, _, info_c = ref.step(action)
        state = env.step(state, jnp.asarray(action))
        now = exact(state, env.env)
        for field in ("qpos", "qvel", "qacc_warmstart"):
            np.testing.assert_array_equal(now[field], getattr(ref.data, field), err_msg=f"{field}, step {t}")
        assert now["time"] == ref.data.time
        np.testing.assert_array_equal(state.obs, obs_c.astype(np.float32), err_msg=f"obs at step {t}")
        assert abs(float(state.reward) - reward_c) <= REWARD_ATOL * (1 + abs(reward_c)), t
        assert bool(state.done) == terminated_c, t
        for key, value in info_c.items():
            if np.ndim(value) == 0:
                assert abs(float(state.metrics[key]) - value) <= REWARD_ATOL * (1 + abs(value)), (t, key)
        if getattr(env.env, "uses_cfrc_ext", False):
            forces = max(forces, float(np.abs(ref.data.cfrc_ext).max()))
    if name in ("ant", "humanoid"):
        assert forces > 1.0  # contacts happened: cfrc_ext was exercised, not all zero


def _dm_control_start(name, env, state, init):
    """dm_control's env, reset by its own ``initialize_episode`` fed our draws; asserts it reached our
    exact initial state, bit for bit."""
    from test_dmc import check_initialize_episode, dm_env

    ref = dm_env(name)
    ref.reset()
    start = exact(state, env)
    data = types.SimpleNamespace(qpos=start["qpos"], qvel=start["qvel"])
    err = check_initialize_episode(name, ref, jax.tree.map(np.asarray, init), data)
    assert err == 0.0, err
    with ref.physics.model.disable("actuation"):
        ref.physics.forward()  # dm_control's after_reset
    np.testing.assert_array_equal(start["qacc_warmstart"], ref.physics.data.qacc_warmstart)
    assert start["time"] == ref.physics.data.time == 0.0
    return ref


@pytest.mark.parametrize("name", ["hopper-hop", "cheetah-run"])
def test_trajectory_equals_dm_control(make, name):
    """hopper-hop (touch sensors: acceleration stage of the last sub-step, then ``mj_step1``) and
    cheetah-run (dm_control's 200 settling steps, the first on stale accelerations) from dm_control's
    own reset on our draws: initial state and every later state bit-identical."""
    pytest.importorskip("dm_control")
    from test_dmc import flat_obs

    env = make(name)
    state = env.reset(jax.random.PRNGKey(1))
    init = jax.jit(env.env.sample_init)(jax.random.PRNGKey(1))
    ref = _dm_control_start(name, env.env, state, init)
    obs_c = flat_obs(ref.task.get_observation(ref.physics))
    np.testing.assert_allclose(state.obs, obs_c, rtol=1e-6, atol=1e-7)
    rng = np.random.default_rng(0)
    for t in range(STEPS):
        action = rng.uniform(env.env.action_low, env.env.action_high).astype(np.float32)
        step = ref.step(action)
        state = env.step(state, jnp.asarray(action))
        now = exact(state, env.env)
        for field in ("qpos", "qvel", "act", "qacc_warmstart"):
            expected = getattr(ref.physics.data, field)
            np.testing.assert_array_equal(now[field], expected, err_msg=f"{field}, step {t}")
        obs_c = flat_obs(step.observation)
        np.testing.assert_allclose(state.obs, obs_c, rtol=1e-6, atol=1e-7, err_msg=str(t))
        assert abs(float(state.reward) - step.reward) <= REWARD_ATOL, t


def test_vmap_over_seeds_and_envs_is_one_batch_and_equals_one_env_at_a_time():
    env = envs.make("hopper", physics={"impl": "c"})
    batches = []
    host = env.cphysics._host

    def spy(op, ftype, dtypes, packed):
        batches.append((op[0], tuple(np.shape(packed)[:-1])))
        return host(op, ftype, dtypes, packed)

    env.cphysics._host = spy
    seeds, per_seed = 2, 3
    keys = jax.random.split(jax.random.PRNGKey(0), seeds * per_seed).reshape(seeds, per_seed, -1)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (4, seeds, per_seed, 3), minval=-1, maxval=1)
    nested = jax.vmap(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(jax.vmap(env.step)))
    state = jax.jit(nested)(keys)
    for a in actions:
        state = step(state, a)
    assert ("forward", (seeds, per_seed)) in batches and ("step", (seeds, per_seed)) in batches
    assert all(shape == (seeds, per_seed) for _, shape in batches), batches  # one call per batch

    one_reset, one_step = jax.jit(env.reset), jax.jit(env.step)
    for i in range(seeds):
        for j in range(per_seed):
            single = one_reset(keys[i, j])
            for a in actions:
                single = one_step(single, a[i, j])
            np.testing.assert_array_equal(single.pipeline_state.c_state, state.pipeline_state.c_state[i, j])
            np.testing.assert_array_equal(single.obs, state.obs[i, j])
            np.testing.assert_array_equal(single.reward, state.reward[i, j])


def test_threaded_batch_equals_serial():
    """A batch split over worker threads gives the same bits as one thread."""
    serial = envs.make("hopper", physics={"impl": "c"})
    serial.cphysics.threads = 1
    pooled = envs.make("hopper", physics={"impl": "c"})
    pooled.cphysics.threads = 3
    n = 3 * cphysics.MIN_ENVS_PER_THREAD  # three chunks
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    actions = jax.random.uniform(jax.random.PRNGKey(3), (3, n, 3), minval=-1, maxval=1)
    out = []
    for env in (serial, pooled):
        state = jax.jit(jax.vmap(env.reset))(keys)
        step = jax.jit(jax.vmap(env.step))
        for a in actions:
            state = step(state, a)
        out.append(state)
    assert serial.cphysics._pool is None and pooled.cphysics._pool is not None  # the pool did run
    np.testing.assert_array_equal(out[0].pipeline_state.c_state, out[1].pipeline_state.c_state)
    np.testing.assert_array_equal(out[0].obs, out[1].obs)


def test_pure_callback_fallback_gives_the_same_bits(make):
    """The public ``jax.pure_callback`` path (used where the direct host call's probe fails, or with
    ``MJXRL_C_CALLBACK=pure``) computes exactly what the direct one does."""
    direct = make("hopper")
    assert direct.env.cphysics._host_call is not cphysics._pure_host_call  # this JAX: the direct path
    env = envs.make("hopper", physics={"impl": "c"})
    env.cphysics._host_call = cphysics._pure_host_call
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    actions = jax.random.uniform(jax.random.PRNGKey(5), (3, 3, 3), minval=-1, maxval=1)
    out = []
    for e in (direct.env, env):
        state = jax.jit(jax.vmap(e.reset))(keys)
        step = jax.jit(jax.vmap(e.step))
        for a in actions:
            state = step(state, a)
        out.append(state)
    np.testing.assert_array_equal(out[0].pipeline_state.c_state, out[1].pipeline_state.c_state)
    np.testing.assert_array_equal(out[0].obs, out[1].obs)


def test_public_state_edits_are_honoured_element_by_element(make):
    env = make("hopper")
    state = env.reset(jax.random.PRNGKey(0))
    before = exact(state, env.env)
    data = state.pipeline_state.replace(qpos=state.pipeline_state.qpos.at[2].set(0.5))
    edited = jax.jit(env.env.cphysics.forward)(data)
    after = exact(edited, env.env)
    assert after["qpos"][2] == np.float64(np.float32(0.5))
    np.testing.assert_array_equal(np.delete(after["qpos"], 2), np.delete(before["qpos"], 2))  # exact, kept
    np.testing.assert_array_equal(after["qvel"], before["qvel"])


def test_training_env_auto_reset_keeps_the_true_final_obs(make):
    hopper = make("hopper")
    action = jnp.zeros(hopper.env.action_size)

    def fresh_reset_of(before, after):
        """The auto-reset state is exactly the task's reset with the key the wrapper drew."""
        _, key_reset = jax.random.split(before.info["key"])
        expected = hopper.reset(key_reset)
        np.testing.assert_array_equal(after.pipeline_state.c_state, expected.pipeline_state.c_state)
        np.testing.assert_array_equal(after.obs, expected.obs)
        assert int(after.info["steps"]) == 0

    wrapped = envs.TrainingEnv(hopper.env, episode_length=1000)
    state = jax.jit(wrapped.reset)(jax.random.PRNGKey(0))
    tipped = state.pipeline_state.replace(qpos=state.pipeline_state.qpos.at[2].set(0.5))  # angle > 0.2
    state = state.replace(pipeline_state=tipped)
    raw = hopper.step(state.replace(info={}), action)
    nxt = jax.jit(wrapped.step)(state, action)
    assert float(raw.done) == 1.0 and float(nxt.info["terminated"]) == 1.0 and float(nxt.done) == 1.0
    np.testing.assert_array_equal(nxt.info["final_obs"], raw.obs)
    fresh_reset_of(state, nxt)

    wrapped = envs.TrainingEnv(hopper.env, episode_length=3)
    step = jax.jit(wrapped.step)
    state = jax.jit(wrapped.reset)(jax.random.PRNGKey(1))
    for _ in range(2):
        state = step(state, action)
        assert float(state.done) == 0.0
    raw = hopper.step(state.replace(info={}), action)
    nxt = step(state, action)
    assert float(nxt.info["truncated"]) == 1.0 and float(nxt.info["terminated"]) == 0.0
    np.testing.assert_array_equal(nxt.info["final_obs"], raw.obs)
    fresh_reset_of(state, nxt)


def test_staged_reset_start_is_the_tasks_own_reset():
    """cheetah-run's staged reset (settling spread over the previous episode, envs/wrappers.py) on c:
    the next episode starts exactly where the task's own ``reset`` with that key starts."""
    pytest.importorskip("dm_control")
    env = envs.make("cheetah-run", physics={"impl": "c"}, settle_steps=5)
    wrapped = envs.TrainingEnv(env, episode_length=3)
    assert wrapped.reset_stages == 4
    key = jax.random.PRNGKey(7)
    state = jax.jit(wrapped.reset)(key)
    step = jax.jit(wrapped.step)
    for _ in range(3):
        state = step(state, jnp.zeros(env.action_size))
    assert float(state.info["truncated"]) == 1.0 and int(state.info["steps"]) == 0
    _, key_next = jax.random.split(jax.random.split(key)[0])  # the key the wrapper drew at reset
    expected = jax.jit(env.reset)(key_next)
    np.testing.assert_array_equal(state.pipeline_state.c_state, expected.pipeline_state.c_state)
    np.testing.assert_array_equal(state.obs, expected.obs)


def test_bad_state_becomes_nan_and_the_guard_resets(make):
    """C MuJoCo resets a diverged state to qpos0 with a warning; we return NaN qpos instead, so the
    training wrapper discards the step (``nonfinite``) and starts a fresh episode, as on the jax path."""
    hopper = make("hopper")
    wrapped = envs.TrainingEnv(hopper.env, episode_length=1000)
    state = jax.jit(wrapped.reset)(jax.random.PRNGKey(0))
    blown = state.pipeline_state.replace(qvel=state.pipeline_state.qvel.at[3].set(1e12))
    raw = hopper.step(state.replace(info={}, pipeline_state=blown), jnp.zeros(3))
    assert np.all(np.isnan(raw.pipeline_state.qpos))
    nxt = jax.jit(wrapped.step)(state.replace(pipeline_state=blown), jnp.zeros(3))
    assert float(nxt.info["nonfinite"]) == 1.0 and float(nxt.done) == 1.0 and float(nxt.reward) == 0.0
    assert np.all(np.isfinite(nxt.pipeline_state.qpos))


def test_not_differentiable(make):
    point = make("point")
    state = point.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="impl=c is not differentiable"):
        jax.grad(lambda a: point.env.step(state, a).reward)(jnp.zeros(2))


def test_short_training_run_on_hopper_resumes_exactly():
    sets = [
        "env.physics.impl=c",
        "train.num_seeds=2",
        "train.num_env_steps=600",
        "train.log_interval=300",
        "train.eval_interval=600",
        "train.eval_episodes=2",
        "train.checkpoint_interval=300",
        "algo.warmup_steps=100",
        "algo.update_after=100",
        "algo.hidden_sizes=[32,32]",
        "buffer.capacity=1000",
    ]
    cfg = config.resolve("hopper", "sac", sets=sets)
    prog = train.compile_program(cfg)
    assert prog.components.env.impl == "c"
    saved = {}
    keep = lambda s, chunks, _: saved.setdefault(chunks, jax.tree.map(np.array, s))  # noqa: E731 (donated)
    state, evals = train.run(cfg, program=prog, on_checkpoint=keep)
    returns = evals[-1]["returns"]
    assert returns.shape == (2, 2) and np.all(np.isfinite(returns)) and np.all(returns > 0)
    resumed, evals2 = train.run(cfg, program=prog, start=(saved[1], 1))
    np.testing.assert_array_equal(evals2[-1]["returns"], returns)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
