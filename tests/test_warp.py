"""The MuJoCo Warp physics path (``env.physics.impl=warp``) on the CPU: parity with gymnasium's C envs,
the training wrapper's auto-reset on warp's Data, and the overflow stop.

MJX runs warp's kernels on the CPU through JAX (slowly: each model's kernels build once, ~30 s, then
are cached in ~/.cache/warp), so these tests are few and short; the GPU numbers are in
docs/benchmarks.md. Skipped where warp-lang is not installed (it is in the ``test`` extra).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("warp")

from mjxrl.envs.base import resolve_impl, tree_where, warp_available, warp_sizes  # noqa: E402
from test_envs import F32_TOL, PARITY_STEPS, Compiled, check_parity, run_parity, steep_ant_pose  # noqa: E402

from mjxrl import envs  # noqa: E402

pytestmark = pytest.mark.skipif(not warp_available(), reason="MJX's warp backend is not importable")


@pytest.fixture(scope="module")
def hopper():
    return Compiled(envs.make("hopper", physics={"impl": "warp"}))


def test_impl_resolution():
    assert resolve_impl("auto", "cpu") == "jax"  # warp's CPU kernels are slow: auto keeps jax there
    assert resolve_impl("auto", "gpu") == "warp"
    assert resolve_impl("warp", "cpu") == "warp"
    with pytest.raises(ValueError, match="valid: auto, jax, warp"):
        resolve_impl("pgs", "cpu")


def test_hopper_warp_matches_gymnasium_float32(hopper):
    assert hopper.impl == "warp" and hopper.mjx_model.impl == envs.base.mjx.Impl.WARP
    result = run_parity(hopper, "hopper", PARITY_STEPS)
    check_parity(result, **F32_TOL["hopper"])
    assert 0 < result["num_terminated"] < PARITY_STEPS  # random actions topple it: both flags seen


def test_ant_warp_gets_c_mujocos_plane_capsule_frame(hopper):
    """``env.physics.faithful_contacts`` on warp: MuJoCo Warp's plane-capsule collider (a process-global
    table, envs/contacts.py) gives C MuJoCo's contact frame, where its own puts (0, 1, 0) for the steep
    foot; a warp env asking for MuJoCo Warp's own frame in the same process is refused."""
    env = envs.make("ant", physics={"impl": "warp"})
    d, steep = steep_ant_pose(env.mj_model)
    data = env.pipeline_init(jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32))
    imp = data._impl
    nacon = int(np.asarray(imp.nacon).ravel()[0])
    for con in d.contact[: d.ncon]:
        (k,) = [k for k in range(nacon) if sorted(np.asarray(imp.contact__geom[k])) == sorted(con.geom)
                and np.allclose(imp.contact__pos[k], con.pos, atol=1e-4)]
        np.testing.assert_allclose(np.asarray(imp.contact__frame[k]), con.frame.reshape(3, 3), atol=1e-5)
    with pytest.raises(ValueError, match="global to the process"):
        envs.make("hopper", physics={"impl": "warp", "faithful_contacts": False})


def test_warp_sizes_bound_the_contacts_and_follow_the_batch():
    env = envs.make("hopper", physics={"impl": "warp"})
    # hopper: its 4 capsule links against the floor plane (2 contacts each at most) and the 3 pairs of
    # links that are not parent and child (capsule-capsule, 2 each): 14 contacts, 4 rows each.
    naconmax, njmax = warp_sizes(env.mj_model, env.physics, 1)
    assert naconmax == 14
    limits = int(env.mj_model.jnt_limited.sum())
    assert njmax == -(-(limits + 14 * 4) // 8) * 8
    env.set_worlds(16)
    assert env.warp_sizes == (14 * 16, njmax)
    set_by_hand = envs.make("hopper", physics={"impl": "warp", "naconmax": 5, "njmax": 3})
    set_by_hand.set_worlds(16)
    assert set_by_hand.warp_sizes == (5, 3)


def test_training_env_auto_reset_on_warp_data(hopper):
    """Episodes that end are replaced by fresh resets per env (Data.where), the others continue, and
    the true final observation is kept; warp's shared contact buffers keep their (unbatched) shape."""
    env = hopper.env
    env.set_worlds(3)
    wrapped = envs.TrainingEnv(env, episode_length=1000)
    reset = jax.jit(jax.vmap(wrapped.reset))
    step = jax.jit(jax.vmap(wrapped.step))
    raw_step = jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), 3))
    contact_shape = state.pipeline_state._impl.contact__dist.shape
    assert contact_shape == (env.warp_sizes[0],)
    # Tip env 1 over (angle > 0.2): it terminates on its next step; envs 0 and 2 stay healthy.
    qpos = state.pipeline_state.qpos.at[1, 2].set(0.5)
    state = state.replace(pipeline_state=state.pipeline_state.replace(qpos=qpos))
    action = jnp.zeros((3, env.action_size))
    raw = raw_step(state.replace(info={}), action)
    nxt = step(state, action)
    np.testing.assert_array_equal(np.asarray(nxt.done), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(nxt.info["final_obs"], raw.obs)  # the true final obs, all envs
    np.testing.assert_array_equal(np.asarray(nxt.obs)[[0, 2]], np.asarray(raw.obs)[[0, 2]])  # continuing envs untouched
    assert int(nxt.info["steps"][1]) == 0 and not np.array_equal(nxt.obs[1], raw.obs[1])
    fresh = nxt.pipeline_state
    scale = env.config.reset_noise_scale
    assert np.all(np.abs(np.asarray(fresh.qpos[1]) - env.mj_model.qpos0) <= scale + 1e-6)
    assert fresh._impl.contact__dist.shape == contact_shape
    # tree_where on warp Data: per-world fields come from `new`, the shared buffers stay the old one's.
    merged = tree_where(jnp.asarray(True), state.pipeline_state, nxt.pipeline_state)
    np.testing.assert_array_equal(merged.qpos, state.pipeline_state.qpos)
    assert merged._impl.contact__dist is nxt.pipeline_state._impl.contact__dist


def test_overflow_is_detected_and_stops_the_run(tmp_path, capsys):
    """njmax too small for hopper's contacts: the step flags it, and train stops naming the field."""
    from mjxrl import cli

    out = tmp_path / "run"
    rc = cli.main(
        [
            "train", "--env", "hopper", "--algo", "sac", "--seeds", "1", "--steps", "100", "--quiet",
            "--out", str(out), "--set", "env.physics.impl=warp", "--set", "env.physics.njmax=2",
            "--set", "train.log_interval=50", "--set", "train.eval_interval=100",
            "--set", "train.eval_episodes=1", "--set", "train.qbias_episodes=0",
            "--set", "algo.warmup_steps=100", "--set", "algo.update_after=100",
            "--set", "buffer.capacity=200", "--set", "algo.hidden_sizes=8,8",
        ]
    )  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "env.physics.njmax (now 2 per world)" in err and "overflowed" in err
    assert not (out / "checkpoints").exists() or not any((out / "checkpoints").iterdir())


def test_an_evaluation_overflow_is_popped_and_named():
    """The evaluation's per-entry flags never reach eval.csv; a set one becomes the error to raise."""
    from mjxrl.trainer import PhysicsOverflowError, pop_eval_overflow

    env = envs.make("hopper", physics={"impl": "warp"})
    env.set_worlds(4)
    clean = {"returns": np.zeros((2, 2)), "physics_overflow": np.zeros(2)}
    assert pop_eval_overflow(clean, env, ["seed 0", "seed 1"], "400 env steps") is None
    assert "physics_overflow" not in clean
    bad = {"returns": np.zeros((2, 2)), "physics_overflow": np.asarray([0.0, 1.0])}
    err = pop_eval_overflow(bad, env, ["seed 0", "seed 1"], "400 env steps")
    assert isinstance(err, PhysicsOverflowError) and "physics_overflow" not in bad
    assert "at 400 env steps for seed 1 " in str(err) and "naconmax (now 56," in str(err)
    assert pop_eval_overflow({"returns": np.zeros(2)}, env, ["seed 0"], "x") is None  # jax: no flags
