"""Offline datasets: replay -> episode boundaries, generated training/execution batches, Minari and
D4RL-HDF5 round trips (read back by minari's own loader too), malformed files, the CLI."""

import dataclasses
import json
import os

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import checkpoint
from mjxrl import trainer as train
from mjxrl.config import ConfigError, resolve, to_json
from mjxrl.offline import config as offline_config
from mjxrl.offline import dataset_cli, generate, io, loop
from mjxrl.offline.base import Dataset
from mjxrl.types import TrainState, Transition

STEPS, EPISODE = 1000, 50  # point: 50-step time limit, never terminates
SETS = [
    "algo.hidden_sizes=[16,16]",
    "buffer.batch_size=32",
    "algo.warmup_steps=200",
    "algo.update_after=200",
    "train.eval_interval=2000",  # past the run's end: no evaluation to compile
]
TRAIN_ARGS = ["--env", "point", "--algo", "ddpg", "--sigma", "0.5", "--steps", str(STEPS), "--seeds", "2"]
EXEC_ENVS, EXEC_STEPS = 4, 240  # 60 steps per env: one full episode, then a 10-step cut
#: Tests only: LLVM -O0 compiles ~3x faster on CPU (programs then run slower: irrelevant here).
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def cli(argv):
    return dataset_cli.main(argv)


def fields_equal(a: Dataset, b: Dataset):
    for name, x, y in zip(Dataset._fields, a, b):
        assert (x is None) == (y is None), name
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)


# ------------------------------------------------------------------ boundaries on hand-made streams


def stream(obs, next_obs, discount):
    obs, next_obs = np.asarray(obs, np.float32), np.asarray(next_obs, np.float32)
    n = obs.shape[0]
    return Transition(
        obs,
        np.zeros((n, 1), np.float32),
        np.arange(n, dtype=np.float32),
        next_obs,
        np.asarray(discount, np.float32),
    )


def one_env_stream(offset=0.0):
    """Rows 0-2: an episode that terminates; 3-4: one cut by an auto-reset; 5-6: cut by the stream's end."""
    o = lambda v: [v + offset, 0.0]
    obs = [o(0), o(1), o(2), o(10), o(11), o(20), o(21)]
    next_obs = [o(1), o(2), o(3), o(11), o(12), o(21), o(22)]
    return stream(obs, next_obs, [1, 1, 0, 1, 1, 1, 1])


def test_boundaries_terminated_truncated_timestep():
    ds = generate.dataset_from_replay(one_env_stream())
    assert ds.terminated.tolist() == [0, 0, 1, 0, 0, 0, 0]
    assert ds.truncated.tolist() == [0, 0, 0, 0, 1, 0, 1]
    assert ds.timestep.tolist() == [0, 1, 2, 0, 1, 0, 1]
    assert ds.timestep.dtype == np.int32 and ds.terminated.dtype == bool
    np.testing.assert_array_equal(ds.reward, np.arange(7))  # rows kept in stream order


def test_boundaries_interleaved_envs():
    """buffer.add writes step t's num_envs rows contiguously: row t * num_envs + e."""
    a, b = one_env_stream(0.0), one_env_stream(100.0)
    b = b._replace(reward=b.reward + 100)
    mixed = jax.tree.map(lambda x, y: np.stack([x, y], 1).reshape(-1, *x.shape[1:]), a, b)
    ds = generate.dataset_from_replay(mixed, num_envs=2)
    expect = [generate.dataset_from_replay(a), generate.dataset_from_replay(b)]
    fields_equal(ds, jax.tree.map(lambda x, y: np.concatenate([x, y]), *expect))
    with pytest.raises(generate.GenerationError, match="num_envs=3"):
        generate.dataset_from_replay(mixed, num_envs=3)


def test_exact_equality_assumption():
    """A reset obs bit-equal to the previous final obs hides the reset; the time limit still finds it."""
    obs = [[0.0], [1.0], [2.0], [3.0]]
    next_obs = [[1.0], [2.0], [3.0], [4.0]]  # a time-limit reset after row 1 restarting exactly at 2.0
    ds = generate.dataset_from_replay(stream(obs, next_obs, [1, 1, 1, 1]))
    assert ds.truncated.tolist() == [0, 0, 0, 1] and ds.timestep.tolist() == [0, 1, 2, 3]  # merged
    ds = generate.dataset_from_replay(stream(obs, next_obs, [1, 1, 1, 1]), episode_length=2)
    assert ds.truncated.tolist() == [0, 1, 0, 1] and ds.timestep.tolist() == [0, 1, 0, 1]
    # Any difference in one component is a reset, however small.
    ds = generate.dataset_from_replay(
        stream(obs, [[1.0], [np.nextafter(np.float32(2), np.float32(3))], [3.0], [4.0]], [1] * 4)
    )
    assert ds.truncated.tolist() == [0, 1, 0, 1]


# ---------------------------------------------------------------------- a tiny training batch


@pytest.fixture(scope="module")
def trained():
    """A tiny DDPG (sigma 0.5) training-batch run of 2 seeds: config, final state, datasets."""
    cfg = generate.training_config("point", "ddpg", STEPS, 2, sigma=0.5, sets=SETS)
    state, evals = train.run(cfg)
    return cfg, state, generate.training_datasets(state, cfg, evals)


def test_training_batch_is_the_replay_stream(trained):
    cfg, state, results = trained
    assert cfg.buffer.capacity == STEPS and cfg.algo.explore_sigma == 0.5
    assert len(results) == 2
    for s, (ds, meta) in enumerate(results):
        buf = jax.tree.map(lambda x, s=s: np.asarray(x[s]), state.buffer.data)
        assert ds.size == STEPS
        np.testing.assert_array_equal(ds.obs, buf.obs)
        np.testing.assert_array_equal(ds.next_obs, buf.next_obs)
        np.testing.assert_array_equal(ds.reward, buf.reward)
        np.testing.assert_array_equal(ds.action, buf.action)  # point's bounds are [-1, 1] already
        # Boundaries: every 50 steps a time-limit truncation, never a termination.
        np.testing.assert_array_equal(ds.timestep, np.arange(STEPS) % EPISODE)
        assert not ds.terminated.any()
        np.testing.assert_array_equal(np.flatnonzero(ds.truncated), np.arange(EPISODE - 1, STEPS, EPISODE))
        inner = ~ds.truncated[:-1]
        np.testing.assert_array_equal(ds.obs[1:][inner], ds.next_obs[:-1][inner])
        assert np.all(ds.obs[1:][~inner] != ds.next_obs[:-1][~inner])
        # Metadata.
        assert meta["env"] == "point" and meta["env_config"]["name"] == "point"
        assert set(meta["env_config"]) >= {"task", "physics", "physics_preset", "episode_length"}
        assert meta["episode_length"] == EPISODE and meta["obs_dim"] == 4 and meta["action_dim"] == 2
        gen = meta["generator"]
        assert (gen["algo"], gen["sigma"], gen["seed"], gen["seed_index"]) == ("ddpg", 0.5, s, s)
        assert gen["config"]["buffer"]["capacity"] == STEPS
        np.testing.assert_allclose(meta["policy_returns"], ds.reward.reshape(-1, EPISODE).sum(1), rtol=1e-5)
        assert set(meta["versions"]) == {"jax", "mujoco", "mjx", "mjxrl"}
        json.dumps(meta, allow_nan=False)
    assert not np.array_equal(results[0][0].obs, results[1][0].obs)  # seeds differ
    # Warm-up: uniform random actions; afterwards the DDPG actor's mu + N(0, 0.5) clipped to [-1, 1].
    actions = results[0][0].action
    assert np.abs(actions).max() <= 1.0 and actions[:200].std() > 0.5


def test_training_config_guards():
    with pytest.raises(ValueError, match="state-dependent"):
        generate.training_config("point", "sac", 1000, 1, sigma=0.5)
    with pytest.raises(ValueError, match="must hold every transition"):
        generate.training_config("point", "ddpg", 1000, 1, sets=["buffer.capacity=500"])
    sac = generate.training_config("point", "sac", 1000, 1)
    assert sac.buffer.capacity == 1000 and sac.algo.name == "sac"
    assert generate.training_config("point", "ddpg", 1000, 1, sigma=0.1).algo.explore_sigma == 0.1


# --------------------------------------------------------------------- execution batches


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """A SAC run directory with checkpoints at 500 and 1000 env steps, 2 seeds each.

    Their learners are freshly initialised (a different key per checkpoint and seed), not trained:
    the execution batch only needs checkpointed policies, and training SAC here would cost a compile.
    Only the ``learner`` part of the train state is saved, which is all ``load_policy`` reads.
    """
    run_dir = tmp_path_factory.mktemp("sac")
    sets = ["algo.hidden_sizes=[16,16]", "train.num_seeds=2", "buffer.capacity=100"]
    cfg = resolve("point", "sac", sets=sets)
    (run_dir / "config.json").write_text(to_json(cfg))
    c = train.build(cfg)
    obs, action = jnp.zeros(c.env.observation_size), jnp.zeros(c.space.low.shape)
    init = jax.jit(jax.vmap(lambda key: c.algo.init(key, obs, action)), compiler_options=FAST_COMPILE)
    learners = {}
    for steps in (500, 1000):
        learners[steps] = init(jax.random.split(jax.random.PRNGKey(steps), 2))
        state = TrainState(None, None, learners[steps], None, None)
        checkpoint.save(str(run_dir), state, cfg, steps // 500, steps)
    return cfg, c, learners, str(run_dir)


def final_obs_by_mujoco(c, obs, action):
    """Point's next obs after one env step from obs = qpos ++ qvel, by MuJoCo's C reference (no jit)."""
    import mujoco

    model = c.env.mj_model
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:], data.ctrl[:] = obs[:2], obs[2:], action
    for _ in range(c.env.config.frame_skip):
        mujoco.mj_step(model, data)
    return np.concatenate([data.qpos, data.qvel])


def seed_learner(learner, i):
    return jax.tree.map(lambda x: x[i], learner)


@pytest.fixture
def small_chunks(monkeypatch):
    """25-step chunks for 4 envs: 3 chunks for 60 steps, the last trimmed (one compiled shape)."""
    monkeypatch.setattr(generate, "EXECUTION_CHUNK", 100)
    monkeypatch.setattr(generate, "COMPILER_OPTIONS", FAST_COMPILE)


def test_execution_batch(sac_run, small_chunks):
    """sigma = 0: the deterministic SAC policy; two seeds; exact boundaries and true final obs."""
    cfg, c, learners, run_dir = sac_run
    (ds, meta), (ds4, _) = generate.generate_execution(run_dir, EXEC_STEPS, "0", EXEC_ENVS, seeds=(3, 4))
    assert not np.array_equal(ds.obs, ds4.obs)  # rollout seeds give different datasets
    np.testing.assert_array_equal(ds4.truncated, ds.truncated)  # with the same boundaries
    length = EXEC_STEPS // EXEC_ENVS
    assert ds.obs.shape == (EXEC_STEPS, 4) and ds.next_obs.shape == (EXEC_STEPS, 4)
    assert ds.action.shape == (EXEC_STEPS, 2) and ds.reward.shape == (EXEC_STEPS,)
    assert ds.terminated.dtype == bool and ds.timestep.dtype == np.int32
    per_env = np.arange(length)
    np.testing.assert_array_equal(ds.timestep, np.tile(per_env % EPISODE, EXEC_ENVS))
    truncated = (per_env == EPISODE - 1) | (per_env == length - 1)  # time limit, then the collection cut
    np.testing.assert_array_equal(ds.truncated, np.tile(truncated, EXEC_ENVS))
    assert not ds.terminated.any()
    inner = ~ds.truncated[:-1]
    np.testing.assert_array_equal(ds.obs[1:][inner], ds.next_obs[:-1][inner])
    # sigma 0: the deterministic actions of the newest checkpoint's seed-0 learner.
    newest = seed_learner(learners[1000], 0)
    np.testing.assert_allclose(ds.action, c.algo.act(newest, ds.obs), atol=1e-6)
    # next_obs at a time-limit truncation is the TRUE final obs (one physics step on from the row's
    # state), not the auto-reset obs that the next row starts from.
    for r in np.flatnonzero(ds.truncated & (ds.timestep == EPISODE - 1)):
        np.testing.assert_allclose(ds.next_obs[r], final_obs_by_mujoco(c, ds.obs[r], ds.action[r]), atol=1e-4)
        assert np.abs(ds.next_obs[r] - ds.obs[r + 1]).max() > 1e-3
    gen = meta["generator"]
    assert (gen["algo"], gen["source_run"], gen["checkpoint_step"]) == ("sac", run_dir, 1000)
    assert (gen["sigma"], gen["seed"], gen["checkpoint"]) == (0.0, 3, checkpoint.latest(run_dir))
    assert meta["kind"] == "execution" and meta["env"] == "point" and meta["env_config"]["name"] == "point"
    assert meta["policy_episodes"] == EXEC_ENVS  # one complete episode per env; the 10-step tails are cut
    np.testing.assert_allclose(
        meta["policy_returns"], ds.reward.reshape(EXEC_ENVS, length)[:, :EPISODE].sum(1), rtol=1e-5
    )


def test_execution_named_checkpoint_and_policy_seed(sac_run, small_chunks):
    """--run RUN/checkpoints/step_N picks an earlier (e.g. mediocre) policy; seed_index which seed acts."""
    cfg, c, learners, run_dir = sac_run
    early = os.path.join(run_dir, "checkpoints", f"step_{500:012d}")
    assert checkpoint.latest(run_dir) != early
    [(ds, meta)] = generate.generate_execution(early, EXEC_STEPS, "0", EXEC_ENVS, seeds=(0,), seed_index=1)
    gen = meta["generator"]
    assert (gen["checkpoint_step"], gen["train_seed"], gen["source_run"], gen["checkpoint"]) == (
        500,
        1,
        run_dir,
        early,
    )
    np.testing.assert_allclose(ds.action, c.algo.act(seed_learner(learners[500], 1), ds.obs), atol=1e-6)
    for other in (seed_learner(learners[500], 0), seed_learner(learners[1000], 1)):
        assert np.abs(c.algo.act(other, ds.obs) - ds.action).max() > 1e-3


ORACLE_HORIZON, ORACLE_GAMMA = 100, 0.9  # tiny stand-ins for the thesis' 2000 and 0.99


def continue_by_mujoco(c, policy, state, steps, gamma):
    """Discounted return of ``steps`` more point-env steps from the full state ``state`` (qpos ++ qvel)
    with the deterministic policy: MuJoCo's C stepping and the task's reward formula, not MJX."""
    import mujoco

    act = jax.jit(c.algo.act, compiler_options=FAST_COMPILE)
    model = c.env.mj_model
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = state[:2], state[2:]
    total = 0.0
    for k in range(steps):
        obs = np.concatenate([data.qpos, data.qvel]).astype(np.float32)
        action = np.asarray(act(policy, obs), np.float64)
        data.ctrl[:] = action
        for _ in range(c.env.config.frame_skip):
            mujoco.mj_step(model, data)
        reward = -np.linalg.norm(data.qpos) - c.env.config.ctrl_cost_weight * np.sum(action**2)
        total += gamma**k * reward
    return total


def test_execution_oracle_continuations(sac_run, small_chunks, tmp_path, capsys, monkeypatch):
    """--oracle-horizon: the same data layout, and each cut episode's continuation return equals the
    deterministic policy rolled on from the cut state by MuJoCo; BAIL's oracle returns use it."""
    cfg, c, learners, run_dir = sac_run
    out = tmp_path / "oracle.hdf5"
    argv = ["generate", "--kind", "execution", "--run", run_dir, "--sigma", "0", "--steps", str(EXEC_STEPS)]
    argv += ["--num-envs", str(EXEC_ENVS), "--seeds", "1", "--out", str(out), "--quiet"]
    assert cli([*argv, "--oracle-horizon", str(ORACLE_HORIZON), "--oracle-gamma", str(ORACLE_GAMMA)]) == 0
    line = json.loads(capsys.readouterr().out)
    assert line["oracle"] == {"horizon": ORACLE_HORIZON, "gamma": ORACLE_GAMMA, "truncated_episodes": 8}
    ds, meta = io.load(str(out))
    # The data are laid out as without the oracle: per env one 50-step episode, then a 10-step cut.
    length = EXEC_STEPS // EXEC_ENVS
    per_env = np.arange(length)
    np.testing.assert_array_equal(ds.timestep, np.tile(per_env % EPISODE, EXEC_ENVS))
    cut = np.tile((per_env == EPISODE - 1) | (per_env == length - 1), EXEC_ENVS)
    np.testing.assert_array_equal(ds.truncated, cut)
    assert not ds.terminated.any() and meta["policy_episodes"] == EXEC_ENVS
    assert meta["episode_length"] == EPISODE  # the data's time limit, not the oracle's horizon
    policy = seed_learner(learners[1000], 0)
    np.testing.assert_allclose(ds.action, c.algo.act(policy, ds.obs), atol=1e-6)
    oracle = meta["oracle"]
    assert (oracle["horizon"], oracle["gamma"], oracle["time_limit"]) == (ORACLE_HORIZON, ORACLE_GAMMA, 50)
    assert oracle["continuation_steps"] == EXEC_ENVS * (50 + 90) and oracle["nonfinite_continuations"] == 0
    # One value per episode; equal to an independent continuation from the true state at the cut.
    ends = np.flatnonzero(cut)
    np.testing.assert_array_equal(ds.continuation, np.repeat(ds.continuation[ends], [50, 10] * EXEC_ENVS))
    for r in ends:
        steps = ORACLE_HORIZON - (int(ds.timestep[r]) + 1)
        expected = continue_by_mujoco(c, policy, ds.next_obs[r], steps, ORACLE_GAMMA)
        np.testing.assert_allclose(ds.continuation[r], expected, rtol=1e-4, atol=1e-4)
    # The Minari copy holds the same continuations.
    io.convert(str(out), str(tmp_path / "oracle-v0"))
    fields_equal(io.load(str(tmp_path / "oracle-v0"))[0], ds)
    # BAIL with algo.returns=oracle: G_i (plain, within the data) + gamma^(T-i+1) C at cut episodes.
    monkeypatch.setattr(loop, "COMPILER_OPTIONS", FAST_COMPILE)
    sets = [
        "algo.hidden_sizes=[8]",
        "algo.envelope_hidden_sizes=[8]",
        "algo.batch_size=40",
        "algo.envelope_epochs=1",
    ]
    run_cfg, algo_cfg = offline_config.resolve(
        "bail", [*sets, "algo.returns=oracle", f"algo.gamma={ORACLE_GAMMA}"], dataset=str(out), epochs=2
    )
    program = loop.compile_program(run_cfg, algo_cfg, ds, meta)
    g = np.asarray(program.init(program.keys(), ds).learner.returns[0])
    expected = np.zeros(ds.size)
    for s, e in zip(np.concatenate([[0], ends[:-1] + 1]), ends):
        for i in range(s, e + 1):
            plain = sum(ORACLE_GAMMA ** (t - i) * float(ds.reward[t]) for t in range(i, e + 1))
            expected[i] = plain + ORACLE_GAMMA ** (e - i + 1) * float(ds.continuation[e])
    np.testing.assert_allclose(g, expected, rtol=1e-5, atol=1e-4)
    # The learner's gamma must be the continuation's; a dataset without continuations is named.
    run_cfg, algo_cfg = offline_config.resolve("bail", [*sets, "algo.returns=oracle"], dataset=str(out))
    with pytest.raises(
        ConfigError, match=f"dataset {out}'s continuation returns are discounted with gamma=0.9"
    ):
        loop.compile_program(run_cfg, algo_cfg, ds, meta)
    plain_ds = ds._replace(continuation=None)
    with pytest.raises(
        ConfigError, match="dataset plain.hdf5 has no oracle continuation returns .*--oracle-horizon"
    ):
        loop.compile_program(dataclasses.replace(run_cfg, dataset="plain.hdf5"), algo_cfg, plain_ds, meta)


def test_default_num_envs_leaves_each_env_a_full_episode():
    assert generate.default_num_envs(1_000_000, 1000) == 1000
    assert generate.default_num_envs(1_000_000, 50) == 1000  # capped
    assert generate.default_num_envs(5000, 50) == 100
    assert generate.default_num_envs(EXEC_STEPS, EPISODE) == EXEC_ENVS
    assert generate.default_num_envs(900, 50) == 18 and generate.default_num_envs(30, 50) == 1
    assert generate.default_num_envs(999_983, 1000) == 1  # a prime: one env


def test_execution_errors(sac_run, tmp_path):
    run_dir = sac_run[3]
    with pytest.raises(generate.GenerationError, match="outside the run's 2 seed"):
        generate.generate_execution(run_dir, 8, "0", 4, seed_index=2)
    with pytest.raises(generate.GenerationError, match="valid for execution batches: 0"):
        generate.generate_execution(run_dir, 10, "0.3")
    with pytest.raises(generate.GenerationError, match="multiple of --num-envs 3"):
        generate.generate_execution(run_dir, 10, "0", 3)
    with pytest.raises(generate.GenerationError, match="must exceed the run's time limit of 50 steps"):
        generate.generate_execution(run_dir, 8, "0", 4, oracle_horizon=50)
    (tmp_path / "config.json").write_text((open(os.path.join(run_dir, "config.json"))).read())
    with pytest.raises(generate.GenerationError, match="no checkpoint"):
        generate.generate_execution(str(tmp_path), 8, "0", 4)
    (tmp_path / "empty").mkdir()
    with pytest.raises(generate.GenerationError, match="has no config.json"):
        generate.generate_execution(str(tmp_path / "empty"), 8, "0", 4)


def test_dataset_from_rollout_drops_nonfinite_steps():
    t, e = 4, 2
    rec = {
        "obs": np.arange(t * e * 1, dtype=np.float32).reshape(t, e, 1),
        "action": np.zeros((t, e, 1), np.float32),
        "reward": np.ones((t, e), np.float32),
        "next_obs": np.arange(t * e * 1, dtype=np.float32).reshape(t, e, 1) + 0.5,
        "terminated": np.zeros((t, e), bool),
        "truncated": np.zeros((t, e), bool),
        "timestep": np.array([[0, 0], [1, 1], [0, 2], [1, 3]], np.int32),
        "valid": np.array([[1, 1], [1, 1], [0, 1], [1, 1]], bool),  # env 0's step 2 was NaN-guarded
    }
    ds = generate.dataset_from_rollout(rec)
    assert ds.size == 7
    assert ds.truncated.tolist() == [0, 1, 1, 0, 0, 0, 1]  # cut before the drop; each env's last row
    assert ds.timestep.tolist() == [0, 1, 1, 0, 1, 2, 3]


def oracle_records():
    """Two envs, 11 records each, of a rollout at an oracle horizon H = 5 for a time limit T = 3.

    env 0: episode A runs to H (data ts 0-2, continuation ts 3-4), episode B terminates at ts 3 (its
    data end at the 5-row collection cut after ts 1), then the start of an unused episode.
    env 1: an episode terminated at ts 1; one whose ts 2 is non-finite (dropped: a cut after ts 1); one
    cut by the collection after ts 0 and continued to H; one unused record.
    """
    ts = np.array([[0, 1, 2, 3, 4, 0, 1, 2, 3, 0, 1], [0, 1, 0, 1, 2, 0, 1, 2, 3, 4, 0]]).T
    term = np.zeros((11, 2), bool)
    term[8, 0] = term[1, 1] = True
    trunc = np.zeros((11, 2), bool)
    trunc[4, 0] = trunc[9, 1] = True
    valid = np.ones((11, 2), bool)
    valid[4, 1] = False
    reward = (np.arange(11)[:, None] + np.array([0, 100])).astype(np.float32)
    reward[4, 1] = 0.0  # the NaN guard zeroes a dropped step's reward
    obs = np.arange(22, dtype=np.float32).reshape(11, 2, 1)
    return {
        "obs": obs,
        "action": np.zeros((11, 2, 1), np.float32),
        "reward": reward,
        "next_obs": obs + 0.5,
        "terminated": term,
        "truncated": trunc,
        "timestep": ts.astype(np.int32),
        "valid": valid,
    }


def test_oracle_rollout_by_hand():
    rec, g = oracle_records(), 0.5
    status = generate.OracleStatus(2, time_limit=3, rows=5)
    for lo, hi, complete in ((0, 4, [0, 0]), (4, 9, [1, 0]), (9, 11, [1, 1])):
        status.update({k: v[lo:hi] for k, v in rec.items()})
        assert status.complete.tolist() == complete, (lo, hi)
    assert status.data_rows() == 10
    ds, stats = generate.dataset_from_oracle_rollout(rec, 3, 5, g)
    # env 0: A = records 0-2 (time-limit cut), B = records 5-6 (collection cut); env 1: records 0-1
    # (terminated), 2-3 (cut before the dropped record 4), 5 (collection cut).
    np.testing.assert_array_equal(ds.obs[:, 0], [0, 2, 4, 10, 12, 1, 3, 5, 7, 11])
    assert ds.timestep.tolist() == [0, 1, 2, 0, 1, 0, 1, 0, 1, 0]
    assert ds.terminated.tolist() == [0, 0, 0, 0, 0, 0, 1, 0, 0, 0]
    assert ds.truncated.tolist() == [0, 0, 1, 0, 1, 0, 0, 0, 1, 1]
    c_a = 3 + g * 4  # records 3-4 of env 0
    c_b = 7 + g * 8  # records 7 (past the cut) and 8 (terminated)
    c_e = 106 + g * 107 + g**2 * 108 + g**3 * 109  # env 1, records 6-9 (to H)
    np.testing.assert_allclose(ds.continuation, [c_a] * 3 + [c_b] * 2 + [0, 0] + [0, 0] + [c_e])
    assert stats == {
        "truncated_episodes": 4,
        "continuation_mean": pytest.approx((c_a + c_b + c_e) / 4),
        "continuation_steps": 2 + 2 + 4,
        "nonfinite_continuations": 1,
        "env_steps": 9 + 10,
        "dropped_steps": 1,
    }
    with pytest.raises(generate.GenerationError, match="before every env's last continuation"):
        generate.dataset_from_oracle_rollout({k: v[:9] for k, v in rec.items()}, 3, 5, g)


# ------------------------------------------------------------ oracle of training batches

#: A deterministic DDPG training batch (sigma 0) whose continuations an independent rollout can redo.
ORACLE_SETS = [
    "algo.hidden_sizes=[16,16]",
    "buffer.batch_size=32",
    "algo.warmup_steps=100",  # the cut at step 60 is continued with uniform actions (warm-up rule)
    "algo.update_after=201",  # no update in the first chunk: the learner at step 0 is the one at 200
    "train.eval_interval=2000",
    "train.log_interval=200",  # 5 chunks: boundaries at 0, 200, ..., 1000
    "train.checkpoint_interval=200",  # on_checkpoint after every chunk: the learner at each boundary
    "env.episode_length=60",  # time-limit cuts at 60, 120, ..., 960, then a 40-step last episode
]


def nearest_boundary(cut: int, chunk: int) -> int:
    """The chunk boundary nearest to a time-limit cut at run step ``cut`` (ties: the earlier one)."""
    lo = (cut - 1) // chunk * chunk  # the cut's chunk is (lo, lo + chunk]
    return lo if cut - lo <= lo + chunk - cut else lo + chunk


def test_training_oracle_continuations():
    """Training batch + oracle: each cut is continued from its recorded state by the learner of the
    nearest chunk boundary; MuJoCo's C stepping with that learner's parameters gives the same return."""
    cfg = generate.training_config("point", "ddpg", STEPS, 2, sigma=0.0, sets=ORACLE_SETS)
    oracle = generate.TrainingOracle(cfg, ORACLE_HORIZON, ORACLE_GAMMA)
    assert oracle.slots == 4  # ceil(200 / 60) cuts per env and chunk at most
    learners = {}

    def keep(state, chunks, env_steps):
        learners[env_steps] = jax.tree.map(np.asarray, state.learner)

    state, evals = train.run(cfg, program=oracle.program, on_checkpoint=keep)
    oracle.finish(state)
    results = generate.training_datasets(state, cfg, evals, oracle)
    learners[0] = learners[200]  # update_after=201: chunk 0 made no update
    c = train.build(cfg)
    cuts = [*range(60, STEPS, 60), STEPS]
    for s, (ds, meta) in enumerate(results):
        ends = np.flatnonzero(ds.truncated | ds.terminated)
        assert not ds.terminated.any() and ds.size == STEPS
        np.testing.assert_array_equal(ds.timestep[ends], [59] * 16 + [39])
        # One value per episode, on its every row, on every truncated episode; never 0 here.
        np.testing.assert_array_equal(ds.continuation, np.repeat(ds.continuation[ends], np.diff([-1, *ends])))
        assert ds.continuation.dtype == np.float32 and np.all(ds.continuation < 0)
        o = meta["oracle"]
        assert (o["horizon"], o["gamma"], o["time_limit"]) == (ORACLE_HORIZON, ORACLE_GAMMA, 60)
        assert (o["truncated_episodes"], o["time_limit_cuts"], o["collection_cuts"]) == (17, 16, 1)
        assert o["continuation_steps"] == 16 * 40 + 60 and o["env_steps"] == STEPS + 16 * 40 + 60
        assert o["nonfinite_continuations"] == 0 and o["chunk_env_steps"] == 200
        assert o["cut_env_steps"] == cuts
        assert o["policy_env_steps"] == [nearest_boundary(t, 200) for t in cuts[:-1]] + [STEPS]
        assert o["policy_lag_max_env_steps"] == o["policy_lag_bound_env_steps"] == 100
        json.dumps(meta, allow_nan=False)
        # The independent continuation: the point task's full state is its observation (qpos ++ qvel).
        differs = 0
        for n, r in enumerate(ends):
            used = o["policy_env_steps"][n]
            steps = ORACLE_HORIZON - (int(ds.timestep[r]) + 1)
            expected = continue_by_mujoco(
                c, seed_learner(learners[used], s), ds.next_obs[r], steps, ORACLE_GAMMA
            )
            if n == 0:  # run steps 60-99 are warm-up steps: uniform actions, not the policy
                assert abs(ds.continuation[r] - expected) > 0.1
                continue
            np.testing.assert_allclose(ds.continuation[r], expected, rtol=1e-4, atol=1e-4)
            # The learner matters: the other boundary's (not also an unchanged one) gives another return.
            other = used + 200 if used < o["cut_env_steps"][n] else used - 200
            if n < 16 and max(used, other) > 200 and differs < 3:
                alt = continue_by_mujoco(
                    c, seed_learner(learners[other], s), ds.next_obs[r], steps, ORACLE_GAMMA
                )
                differs += abs(alt - expected) > 1e-3
        assert differs >= 3
    assert not np.array_equal(results[0][0].continuation, results[1][0].continuation)


def tail(value, obs, episode_step=3, nonfinite=False, steps=2, tick=10):
    return generate.Tail(value, nonfinite, steps, np.asarray(obs, np.float32), episode_step, tick + 1, tick)


def test_training_continuations_by_hand():
    """Which episodes of a training batch get which continuation (time limit T = 3, two envs)."""
    # env 0 (rows 0-11): A a time-limit cut, B terminated, C cut before a step the NaN guard dropped,
    # D a time-limit cut, E the last, partial episode (continued from the final state). env 1 (rows
    # 12-23): three time-limit cuts (the third's continuation blew up), a cut before a dropped step,
    # a last episode whose final step was dropped (no final state).
    ts = [0, 1, 2, 0, 1, 0, 1, 0, 1, 2, 0, 1] + [0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 0]
    term = np.zeros(24, bool)
    term[4] = True
    trunc = np.zeros(24, bool)
    trunc[[2, 6, 9, 11, 14, 17, 20, 22, 23]] = True
    next_obs = np.arange(24, dtype=np.float32)[:, None] + 0.5
    ds = Dataset(
        obs=next_obs - 0.5,
        action=np.zeros((24, 1), np.float32),
        reward=np.ones(24, np.float32),
        next_obs=next_obs,
        terminated=term,
        truncated=trunc,
        timestep=np.asarray(ts, np.int32),
    )
    tails = [
        [tail(-1.0, [2.5]), tail(-2.0, [9.5], tick=30)],
        [tail(-3.0, [14.5]), tail(-4.0, [17.5]), tail(-5.0, [20.5], nonfinite=True)],
    ]
    finals = [tail(-7.0, [11.5], episode_step=2, steps=4, tick=12), None]
    cont, stats = generate.training_continuations(ds, 2, 3, tails, finals)
    np.testing.assert_array_equal(
        cont, [-1] * 3 + [0] * 4 + [-2] * 3 + [-7] * 2 + [-3] * 3 + [-4] * 3 + [-5] * 3 + [0] * 3
    )
    assert (stats["truncated_episodes"], stats["time_limit_cuts"], stats["collection_cuts"]) == (9, 5, 1)
    assert stats["nonfinite_continuations"] == 4  # C, env 1's blown continuation, its last two episodes
    assert stats["continuation_steps"] == 5 * 2 + 4
    assert stats["cut_env_steps"] == [20, None, 60, 24, 20, 20, 20, None, None]  # ticks x 2 envs
    assert stats["policy_env_steps"] == [22, None, 62, 26, 22, 22, 22, None, None]
    assert stats["policy_lag_max_env_steps"] == 2 and stats["continuation_mean"] == pytest.approx(-22 / 9)
    # Mismatches are internal errors, never silently misassigned continuations.
    bad = [[tail(-1.0, [2.25]), tails[0][1]], tails[1]]
    with pytest.raises(generate.GenerationError, match="row 2 starts from another state"):
        generate.training_continuations(ds, 2, 3, bad, finals)
    with pytest.raises(generate.GenerationError, match=r"1 continuation\(s\) have no time-limit cut"):
        generate.training_continuations(ds, 2, 3, [tails[0], [*tails[1], tails[1][0]]], finals)
    with pytest.raises(generate.GenerationError, match="cut at row 9 has no continuation"):
        generate.training_continuations(ds, 2, 3, [tails[0][:1], tails[1]], finals)
    with pytest.raises(generate.GenerationError, match="final state is 3 steps into its episode"):
        generate.training_continuations(ds, 2, 3, tails, [tail(-7.0, [11.5]), None])


# --------------------------------------------------------------------------------- formats


@pytest.fixture
def small():
    """Two episodes: 3 steps terminated, 2 steps cut (truncated), obs continuous inside episodes."""
    rng = np.random.default_rng(0)
    states = rng.normal(size=(7, 3)).astype(np.float32)
    obs = np.concatenate([states[0:3], states[4:6]])
    next_obs = np.concatenate([states[1:4], states[5:7]])
    return Dataset(
        obs=obs,
        action=rng.uniform(-1, 1, size=(5, 2)).astype(np.float32),
        reward=rng.normal(size=5).astype(np.float32),
        next_obs=next_obs,
        terminated=np.array([0, 0, 1, 0, 0], bool),
        truncated=np.array([0, 0, 0, 0, 1], bool),
        timestep=np.array([0, 1, 2, 0, 1], np.int32),
    )


META = {
    "env": "point",
    "env_config": {"name": "point", "task": {}},
    "generator": {"algo": "ddpg", "sigma": 0.5},
}


def test_minari_round_trip_and_minari_reads_it(small, tmp_path, monkeypatch):
    import minari

    path = tmp_path / "point-test-v0"
    assert io.save(str(path), small, META) == str(path)
    assert sorted(os.listdir(path / "data")) == ["main_data.hdf5", "metadata.json"]
    ds, meta = io.load(str(path))
    fields_equal(ds, small)
    assert meta == META
    # minari's own readers: by path and by id under MINARI_DATASETS_PATH.
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    for theirs in (minari.MinariDataset(str(path / "data")), minari.load_dataset("point-test-v0")):
        assert (theirs.total_episodes, theirs.total_steps) == (2, 5)
        episodes = list(theirs.iterate_episodes())
        np.testing.assert_array_equal(
            episodes[0].observations, np.concatenate([small.obs[:3], small.next_obs[2:3]])
        )
        np.testing.assert_array_equal(episodes[1].actions, small.action[3:])
        np.testing.assert_array_equal(episodes[0].terminations, [0, 0, 1])
        np.testing.assert_array_equal(episodes[1].truncations, [0, 1])
    assert "point-test-v0" in minari.list_local_datasets()


def test_hdf5_round_trip_and_convert(small, tmp_path):
    path = tmp_path / "d.hdf5"
    io.save(str(path), small, META)
    with h5py.File(path) as f:
        assert set(f) == {
            "observations",
            "actions",
            "rewards",
            "terminals",
            "timeouts",
            "next_observations",
            "timesteps",
        }
        assert json.loads(f.attrs["metadata"]) == META
    ds, meta = io.load(str(path))
    fields_equal(ds, small)
    assert meta == META
    io.convert(str(path), str(tmp_path / "m-v0"))
    io.convert(str(tmp_path / "m-v0"), str(tmp_path / "back.h5"))
    ds2, meta2 = io.load(str(tmp_path / "back.h5"))
    fields_equal(ds2, small)
    assert meta2 == META
    info = io.info(str(tmp_path / "m-v0"))
    assert (info["format"], info["transitions"], info["episodes"], info["terminated"], info["truncated"]) == (
        "minari",
        5,
        2,
        1,
        1,
    )
    assert info["env"] == "point" and info["generator"]["sigma"] == 0.5


def test_continuation_round_trip_both_formats(small, tmp_path):
    """Oracle continuation returns: a D4RL key and a Minari episode attribute; files without load as None."""
    import minari

    ds = small._replace(continuation=np.array([0.0] * 3 + [2.5] * 2, np.float32))
    meta = {**META, "oracle": {"horizon": 2000, "gamma": 0.99}}
    io.save(str(tmp_path / "c.hdf5"), ds, meta)
    with h5py.File(tmp_path / "c.hdf5") as f:
        np.testing.assert_array_equal(f["oracle_continuations"][()], ds.continuation)
    for path in (tmp_path / "c.hdf5", tmp_path / "c-v0", tmp_path / "back.h5"):
        if not path.exists():
            io.convert(str(tmp_path / ("c.hdf5" if path.name == "c-v0" else "c-v0")), str(path))
        back, back_meta = io.load(str(path))
        fields_equal(back, ds)
        assert back_meta == meta and io.info(str(path))["oracle_continuations"] is True
    theirs = minari.MinariDataset(str(tmp_path / "c-v0" / "data"))
    assert [m["oracle_continuation"] for m in theirs.storage.get_episode_metadata([0, 1])] == [0.0, 2.5]
    assert len(list(theirs.iterate_episodes())) == 2  # minari's own reader is not disturbed
    # Datasets without it (every older file) load with continuation None.
    io.save(str(tmp_path / "plain.hdf5"), small, META)
    io.save(str(tmp_path / "plain-v0"), small, META)
    for path in ("plain.hdf5", "plain-v0"):
        assert io.load(str(tmp_path / path))[0].continuation is None
        assert io.info(str(tmp_path / path))["oracle_continuations"] is False


def test_reads_minari_written_by_minari(small, tmp_path, monkeypatch):
    """A dataset written by minari's own create_dataset_from_buffers (no mjxrl metadata) loads too."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    buffers = [
        EpisodeBuffer(
            observations=np.concatenate([small.obs[s:e], small.next_obs[e - 1 : e]]),
            actions=small.action[s:e],
            rewards=small.reward[s:e],
            terminations=small.terminated[s:e],
            truncations=small.truncated[s:e],
        )
        for s, e in ((0, 3), (3, 5))
    ]
    with pytest.warns(UserWarning):
        minari.create_dataset_from_buffers(
            "theirs-v0",
            buffers,
            observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            action_space=gym.spaces.Box(-1, 1, (2,), np.float32),
            algorithm_name="x",
        )
    ds, meta = io.load(str(tmp_path / "theirs-v0"))
    fields_equal(ds, small)
    assert meta["minari"]["dataset_id"] == "theirs-v0"


def test_refuses_overwrite_and_non_contiguous_minari(small, tmp_path):
    path = tmp_path / "d.hdf5"
    io.save(str(path), small, META)
    with pytest.raises(io.DatasetError, match="already exists"):
        io.save(str(path), small, META)
    io.save(str(path), small, {**META, "x": 1}, overwrite=True)
    assert io.load(str(path))[1]["x"] == 1
    jumpy = small._replace(next_obs=small.next_obs + 1)
    with pytest.raises(io.DatasetError, match="only as .hdf5"):
        io.save(str(tmp_path / "m-v0"), jumpy, META)
    assert not (tmp_path / "m-v0").exists() and not [p for p in os.listdir(tmp_path) if ".tmp-" in p]
    io.save(str(tmp_path / "jumpy.hdf5"), jumpy, META)  # D4RL keeps next_observations explicitly


def _hdf5(tmp_path, small, edit):
    path = tmp_path / "bad.hdf5"
    io.save(str(path), small, META)
    with h5py.File(path, "a") as f:
        edit(f)
    return path


def _replace(key, value):
    def edit(f):
        del f[key]
        f[key] = value

    return edit


HDF5_CASES = {
    "missing key": (lambda f: f.__delitem__("timeouts"), "missing key 'timeouts'; expected the D4RL keys"),
    "wrong length": (_replace("actions", np.zeros((4, 2), np.float32)), "'actions' has 4 rows; expected 5"),
    "wrong shape": (_replace("observations", np.zeros(5, np.float32)), "'observations' has shape [5]"),
    "obs size": (_replace("next_observations", np.zeros((5, 2), np.float32)), "has 2 columns; expected 3"),
    "int dtype": (_replace("rewards", np.zeros(5, np.int64)), "'rewards' has dtype int64; expected float32"),
    "string dtype": (_replace("actions", np.array([b"a"] * 5)), "'actions' has dtype |S1; expected numbers"),
    "non-finite": (_replace("rewards", np.array([0, 0, np.nan, 0, 0], np.float32)), "non-finite values"),
    "flag values": (_replace("terminals", np.array([0, 2, 0, 0, 0])), "values other than 0 and 1"),
    "timestep": (_replace("timesteps", np.arange(5, dtype=np.int32)), "'timesteps'[3] = 3; expected 0"),
    "metadata": (lambda f: f.attrs.__setitem__("metadata", "{oops"), "'metadata' is not valid JSON"),
    "both flags": (_replace("timeouts", np.array([0, 0, 1, 0, 1], bool)), "row 2 is both"),
    "continuation": (
        lambda f: f.create_dataset("oracle_continuations", data=np.arange(5, dtype=np.float32)),
        "'oracle_continuations'[0] = 0.0 differs from its episode's last row (2.0)",
    ),
    "continuation rows": (
        lambda f: f.create_dataset("oracle_continuations", data=np.zeros(4, np.float32)),
        "'oracle_continuations' has 4 rows; expected 5",
    ),
}


@pytest.mark.parametrize("case", sorted(HDF5_CASES))
def test_malformed_hdf5(case, small, tmp_path):
    edit, message = HDF5_CASES[case]
    path = _hdf5(tmp_path, small, edit)
    with pytest.raises(io.DatasetError, match=None) as e:
        io.load(str(path))
    assert str(path) in str(e.value) and message in str(e.value), str(e.value)


def _minari(tmp_path, small, edit):
    path = tmp_path / "bad-v0"
    io.save(str(path), small, META)
    edit(path / "data")
    return path


def _episode(edit):
    def run(data):
        with h5py.File(data / "main_data.hdf5", "a") as f:
            edit(f["episode_1"])

    return run


def _metadata(update):
    def run(data):
        meta = json.loads((data / "metadata.json").read_text())
        (data / "metadata.json").write_text(update(meta))

    return run


MINARI_CASES = {
    "obs rows": (
        _episode(_replace("observations", np.zeros((2, 3), np.float32))),
        "one more row than actions",
    ),
    "missing key": (_episode(lambda g: g.__delitem__("rewards")), "missing key 'rewards'"),
    "mid flag": (_episode(_replace("terminations", np.array([1, 0]))), "before the last step"),
    "episode count": (
        _metadata(lambda m: json.dumps({**m, "total_episodes": 3})),
        "missing group 'episode_2'",
    ),
    "json": (_metadata(lambda m: "{nope"), "metadata.json: not valid JSON"),
    "no data file": (lambda data: os.remove(data / "main_data.hdf5"), "main_data.hdf5: missing"),
    "nan obs": (_episode(_replace("observations", np.full((3, 3), np.inf, np.float32))), "non-finite"),
    "continuation on one episode": (
        _episode(lambda g: g.attrs.__setitem__("oracle_continuation", 1.0)),
        "(episode_1): has the attribute 'oracle_continuation' that episode_0 lacks",
    ),
}


@pytest.mark.parametrize("case", sorted(MINARI_CASES))
def test_malformed_minari(case, small, tmp_path):
    edit, message = MINARI_CASES[case]
    path = _minari(tmp_path, small, edit)
    with pytest.raises(io.DatasetError) as e:
        io.load(str(path))
    assert str(path) in str(e.value) and message in str(e.value), str(e.value)


def test_not_a_dataset(small, tmp_path):
    text = tmp_path / "notes.hdf5"
    text.write_text("hello")
    cases = [
        (lambda: io.load(str(text)), f"{text}: not an HDF5 file"),
        (lambda: io.load(str(tmp_path / "nope")), "no such file or directory"),
        (lambda: io.load(str(tmp_path)), "without data/metadata.json"),
        (lambda: io.save(str(tmp_path / "x.csv"), small, META, format="csv"), "unknown dataset format 'csv'"),
        (lambda: io.save(str(tmp_path / "x-v0"), small, META, format="hdf5"), "needs a .hdf5 or .h5"),
        (lambda: io.save(str(tmp_path / "x.hdf5"), small, {"a": float("nan")}), "not JSON-serialisable"),
        (
            lambda: io.save(
                str(tmp_path / "x.hdf5"), small._replace(truncated=small.truncated * False), META
            ),
            "the last row is neither",
        ),
    ]
    for call, message in cases:
        with pytest.raises(io.DatasetError) as e:
            call()
        assert message in str(e.value), str(e.value)


# ------------------------------------------------------------------------------------------ CLI


def test_cli_training_info_convert(trained, tmp_path, capsys):
    out = tmp_path / "point-ddpg-v0"
    assert (
        cli(
            [
                "generate",
                "--kind",
                "training",
                *TRAIN_ARGS,
                "--out",
                str(out),
                "--quiet",
                *sum((["--set", s] for s in SETS), []),
            ]
        )
        == 0
    )
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    paths = [tmp_path / "point-ddpg-seed0-v0", tmp_path / "point-ddpg-seed1-v0"]
    assert [line["out"] for line in lines] == [str(p) for p in paths]
    for (ds_fixture, _), p in zip(trained[2], paths):
        fields_equal(io.load(str(p))[0], ds_fixture)  # same config and seeds: the same stream
    assert cli(["info", str(paths[0])]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["transitions"], info["episodes"], info["env"], info["kind"]) == (
        STEPS,
        20,
        "point",
        "training",
    )
    assert cli(["convert", str(paths[0]), str(tmp_path / "s0.hdf5")]) == 0
    fields_equal(io.load(str(tmp_path / "s0.hdf5"))[0], trained[2][0][0])


def test_cli_execution(sac_run, small_chunks, tmp_path, capsys):
    """sigma own: SAC samples from pi(.|s); two seeds by default, one file each."""
    cfg, c, learners, run_dir = sac_run
    out = tmp_path / "exec.hdf5"
    argv = ["generate", "--kind", "execution", "--run", run_dir, "--sigma", "own", "--steps", str(EXEC_STEPS)]
    assert cli([*argv, "--num-envs", str(EXEC_ENVS), "--out", str(out), "--seed", "7", "--quiet"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    paths = [tmp_path / "exec-seed7.hdf5", tmp_path / "exec-seed8.hdf5"]
    assert [line["out"] for line in lines] == [str(p) for p in paths] and not out.exists()
    policy = seed_learner(learners[1000], 0)
    for line, path, seed in zip(lines, paths, (7, 8)):
        assert line["transitions"] == EXEC_STEPS and line["policy_episodes"] == EXEC_ENVS
        ds, meta = io.load(str(path))
        gen = meta["generator"]
        assert (gen["algo"], gen["sigma"], gen["explore_sigma"], gen["seed"]) == ("sac", "own", None, seed)
        assert np.abs(ds.action).max() <= 1.0
        assert np.abs(ds.action - c.algo.act(policy, ds.obs)).mean() > 0.1  # exploring, not the mean
        inner = ~ds.truncated[:-1]
        np.testing.assert_array_equal(ds.obs[1:][inner], ds.next_obs[:-1][inner])
    # An existing output of any seed stops the command before any rollout.
    assert cli([*argv, "--num-envs", str(EXEC_ENVS), "--out", str(out), "--seed", "8", "--quiet"]) == 2
    assert "exec-seed8.hdf5 already exists" in capsys.readouterr().err
    assert not (tmp_path / "exec-seed9.hdf5").exists()


@pytest.mark.slow  # (CI time: the oracle and BAIL are covered by the tests above and tests/test_offline.py)
def test_cli_training_oracle_and_offline_bail(trained, tmp_path, capsys, monkeypatch):
    """--kind training --oracle-horizon: the same stream as without the oracle (DDPG sigma 0.5), a
    continuation on every (time-limit) truncated episode, and `mjxrl offline --set algo.returns=oracle`
    trains BAIL on it."""
    from mjxrl.offline import offline_cli

    monkeypatch.setattr(generate, "COMPILER_OPTIONS", FAST_COMPILE)
    out = tmp_path / "point-ddpg-oracle.hdf5"
    argv = ["generate", "--kind", "training", *TRAIN_ARGS, "--out", str(out), "--quiet"]
    argv += [*sum((["--set", s] for s in SETS), []), "--oracle-horizon", str(ORACLE_HORIZON)]
    assert cli([*argv, "--oracle-gamma", str(ORACLE_GAMMA)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line["oracle"]["truncated_episodes"] for line in lines] == [20, 20]
    paths = [tmp_path / "point-ddpg-oracle-seed0.hdf5", tmp_path / "point-ddpg-oracle-seed1.hdf5"]
    for (plain, _), path in zip(trained[2], paths):
        ds, meta = io.load(str(path))
        fields_equal(ds._replace(continuation=None), plain)  # the oracle leaves the stream as it is
        ends = np.flatnonzero(ds.truncated)
        np.testing.assert_array_equal(ends, np.arange(EPISODE - 1, STEPS, EPISODE))  # all time-limit cuts
        np.testing.assert_array_equal(ds.continuation, np.repeat(ds.continuation[ends], EPISODE))
        assert np.all(ds.continuation < 0)  # point's rewards are negative
        o = meta["oracle"]
        assert (o["gamma"], o["horizon"], o["time_limit_cuts"], o["collection_cuts"]) == (0.9, 100, 20, 0)
        assert (
            o["continuation_steps"] == 20 * 50 and o["policy_lag_bound_env_steps"] == 250
        )  # 500-step chunks
        assert max(abs(p - c) for p, c in zip(o["policy_env_steps"], o["cut_env_steps"])) <= 250
    monkeypatch.setattr(loop, "COMPILER_OPTIONS", FAST_COMPILE)
    run = tmp_path / "bail"
    sets = [
        "algo.hidden_sizes=[8]",
        "algo.envelope_hidden_sizes=[8]",
        "algo.batch_size=50",
        "algo.envelope_epochs=1",
    ]
    sets += ["algo.returns=oracle", f"algo.gamma={ORACLE_GAMMA}"]
    args = ["--dataset", str(paths[0]), "--algo", "bail", "--seeds", "1", "--epochs", "2", "--out", str(run)]
    assert offline_cli.main([*args, "--quiet", *sum((["--set", s] for s in sets), [])]) == 0
    score = json.load(open(run / "score.json"))
    assert score["algo"] == "bail" and np.isfinite(score["score_mean"])
    assert json.load(open(run / "config.json"))["algo"]["returns"] == "oracle"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--kind", "training", "--algo", "ddpg"], "needs --env ENV and --algo ALGO"),
        (["--kind", "training", "--env", "point", "--algo", "sac", "--sigma", "0.5"], "state-dependent"),
        (["--kind", "training", "--env", "point", "--algo", "ddpg", "--sigma", "big"], "not a number"),
        (["--kind", "training", "--env", "nope", "--algo", "ddpg"], "unknown env 'nope'"),
        (["--kind", "training", "--env", "point", "--algo", "ddpg", "--set", "algo.x=1"], "algo.x"),
        (["--kind", "training", "--env", "point", "--algo", "ddpg", "--steps", "1234"], "multiple of"),
        (["--kind", "training", "--env", "point", "--algo", "ddpg", "--format", "hdf5"], "needs a .hdf5"),
        (["--kind", "execution", "--sigma", "0"], "needs --run RUN_DIR"),
        (["--kind", "execution", "--run", "RUN", "--sigma", "0.2"], "--sigma 0 (deterministic)"),
        (["--kind", "execution", "--run", "RUN", "--sigma", "0", "--env", "point"], "takes env, algo"),
        (["--kind", "execution", "--run", "/nonexistent", "--sigma", "0"], "does not exist"),
        (
            ["--kind", "training", "--env", "point", "--algo", "ddpg", "--oracle-horizon", "50"],
            "--oracle-horizon 50 must exceed the run's time limit of 50 steps",
        ),
        (
            [
                "--kind",
                "training",
                "--env",
                "point",
                "--algo",
                "ddpg",
                "--oracle-horizon",
                "99",
                "--oracle-gamma",
                "2",
            ],
            "--oracle-gamma 2 must be in [0, 1]",
        ),
        (
            ["--kind", "training", "--env", "point", "--algo", "ddpg", "--oracle-gamma", "0.9"],
            "needs --oracle-horizon",
        ),
        (
            ["--kind", "execution", "--run", "RUN", "--sigma", "0", "--oracle-gamma", "0.9"],
            "needs --oracle-horizon",
        ),
    ],
)
def test_cli_bad_input_exit_2(argv, message, tmp_path, capsys):
    out = tmp_path / "d-v0"
    assert cli(["generate", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not out.exists()


def test_cli_keeps_existing_and_reports_malformed(small, tmp_path, capsys, monkeypatch):
    precious = tmp_path / "keep.hdf5"
    io.save(str(precious), small, META)
    before = precious.read_bytes()
    argv = ["generate", "--kind", "training", "--env", "point", "--algo", "ddpg", "--seeds", "1"]
    assert cli([*argv, "--out", str(precious)]) == 2
    assert "already exists" in capsys.readouterr().err and precious.read_bytes() == before
    bad = tmp_path / "bad.hdf5"
    bad.write_text("x")
    assert cli(["info", str(bad)]) == 2
    assert "not an HDF5 file" in capsys.readouterr().err
    assert cli(["convert", str(precious), str(precious)]) == 2  # refuses to replace without --overwrite
    assert precious.read_bytes() == before
    # --overwrite replaces datasets only: a file or directory of anything else is kept.
    notes = tmp_path / "notes.hdf5"
    notes.write_text("not a dataset")
    assert cli(["convert", str(precious), str(notes), "--overwrite"]) == 2
    assert "is not a hdf5 dataset; refusing to replace it" in capsys.readouterr().err
    assert notes.read_text() == "not a dataset"
    (tmp_path / "dir-v0").mkdir()
    (tmp_path / "dir-v0" / "mine.txt").write_text("x")
    assert cli(["convert", str(precious), str(tmp_path / "dir-v0"), "--overwrite"]) == 2
    assert (tmp_path / "dir-v0" / "mine.txt").exists()
    capsys.readouterr()
    # An unwritable destination is refused up front (before hours of generation); faked, as root
    # may write anywhere.
    monkeypatch.setattr(io.os, "access", lambda path, mode: path != str(tmp_path / "locked"))
    (tmp_path / "locked").mkdir()
    assert cli(["convert", str(precious), str(tmp_path / "locked" / "new" / "x.hdf5")]) == 2
    assert f"cannot write there ({tmp_path / 'locked'} is not writable)" in capsys.readouterr().err
    assert cli([]) == 2  # no action: help
