"""Offline RL (thesis chapter 5): MC returns and eq. 5.17, BAIL / PBAIL, BC, MARWIL and the offline loop.

Tiny networks and datasets; the expensive compiles (one BAIL and one BC loop with their MJX
evaluations, one scan per other learner) happen once per module, with LLVM -O0 (``FAST``: CPU
compiles ~3x faster, the tiny programs run a little slower). The point-task data is stepped in numpy
(see ``point_rollout``), so only the loops' evaluations compile the MJX env.
"""

import argparse
import csv
import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl.program
from mjxrl.config import ConfigError
from mjxrl.logging import OutputDirError
from mjxrl.offline import bail, bc, io, loop, offline_cli, returns
from mjxrl.offline.base import Dataset
from mjxrl.offline.config import resolve, schedule
from mjxrl.offline.loop import compile_program, run_offline

TINY = ["algo.hidden_sizes=[32,32]", "algo.batch_size=50"]
EPISODES, LENGTH = 20, 50  # point-env dataset: 1000 transitions, even episodes good, odd random
#: Tests only: XLA compile options of every program here (LLVM -O0).
FAST = {"xla_backend_optimization_level": 0}
fast_jit = functools.partial(jax.jit, compiler_options=FAST)


@pytest.fixture(scope="module", autouse=True)
def fast_offline_programs():
    """The offline loop's programs (also those the CLI builds) compile with ``FAST`` in this module."""
    old, loop.COMPILER_OPTIONS = loop.COMPILER_OPTIONS, FAST
    yield
    loop.COMPILER_OPTIONS = old


def hand_dataset() -> Dataset:
    """Episode A (4 steps, cut by a time limit) then episode B (3 steps, terminated); 1-D obs."""
    obs = jnp.array([[0.0], [2.4], [1.1], [3.0], [5.0], [5.0], [5.0]])
    next_obs = jnp.array([[2.4], [1.1], [3.0], [0.9], [5.0], [5.0], [5.0]])
    return Dataset(
        obs=obs,
        action=jnp.zeros((7, 1)),
        reward=jnp.array([1.0, 2.0, 3.0, 4.0, 1.0, 1.0, 1.0]),
        next_obs=next_obs,
        terminated=jnp.array([0, 0, 0, 0, 0, 0, 1], bool),
        truncated=jnp.array([0, 0, 0, 1, 0, 0, 0], bool),
        timestep=jnp.array([0, 1, 2, 3, 0, 1, 2], jnp.int32),
    )


def test_mc_returns_and_eq_5_17_augmentation_by_hand():
    ds = hand_dataset()
    aug_fn = fast_jit(returns.augmented_returns)  # gamma, horizon, window may be traced: one compile
    plain = [3.25, 4.5, 5.0, 4.0, 1.75, 1.5, 1.0]  # gamma = 0.5, restarting at each episode end
    np.testing.assert_allclose(returns.discounted_returns(ds.reward, returns.episode_ends(ds), 0.5), plain)
    # Episode A: s' = next_obs[3] = 0.9; |obs - s'| = 0.9, 1.5, 0.2, 2.1. With horizon 4 and window
    # floor 2 the windows are max(4 - 1 - t, 2) = 3, 2, 2, 2 points, so j = 2 (closest of the first 3)
    # for row 0 and j = 0 for rows 1-3. G_i + 0.5^(T-i+1) G_j with G_2 = 5, G_0 = 3.25:
    expected_a = [3.25 + 0.5**4 * 5.0, 4.5 + 0.5**3 * 3.25, 5.0 + 0.5**2 * 3.25, 4.0 + 0.5 * 3.25]
    aug = aug_fn(ds, 0.5, 4, 2)
    np.testing.assert_allclose(aug, expected_a + plain[4:])  # B terminated: not augmented
    # The thesis' window (1000, 200) covers all of a short episode: j = argmin over all 4 = row 2.
    wide = aug_fn(ds, 0.5, 1000, 200)
    np.testing.assert_allclose(wide[:4], np.array(plain[:4]) + 0.5 ** np.arange(4, 0, -1) * 5.0)
    ep = returns.episodes(ds)
    np.testing.assert_array_equal(ep.start, [0, 0, 0, 0, 4, 4, 4])
    np.testing.assert_array_equal(ep.end, [3, 3, 3, 3, 6, 6, 6])
    assert returns.num_episodes(ds) == 2


def test_oracle_returns_add_the_continuation():
    ds = hand_dataset()
    g = returns.oracle_returns(ds, jnp.array([10.0, 99.0]), 0.5)  # 99 belongs to the terminated episode
    expected = [3.875, 5.75, 7.5, 9.0, 1.75, 1.5, 1.0]
    np.testing.assert_allclose(g, expected)
    # The dataset's own per-row continuation (algo.returns=oracle) gives the same returns.
    with_c = ds._replace(continuation=jnp.array([10.0] * 4 + [0.0] * 3))
    _, cfg = resolve("bail", ["algo.returns=oracle", "algo.gamma=0.5"])
    np.testing.assert_allclose(returns.mc_returns(with_c, cfg), expected)
    meta = {"oracle": {"horizon": 2000, "gamma": 0.5}}
    returns.check_returns(cfg, with_c, meta, "d.hdf5")  # matching gamma: accepted
    for data, bad_meta, message in (
        (ds, meta, "dataset d.hdf5 has no oracle continuation returns"),
        (with_c, {"oracle": {"gamma": 0.99}}, "discounted with gamma=0.99, the learner's algo.gamma=0.5"),
        (with_c, {}, "does not record their discount"),
    ):
        with pytest.raises(ConfigError, match=message) as e:
            returns.check_returns(cfg, data, bad_meta, "d.hdf5")
        assert "--oracle-horizon 2000 --oracle-gamma 0.5" in str(e.value)
    with pytest.raises(ConfigError, match="needs a dataset with continuation returns"):
        returns.mc_returns(ds, cfg)
    returns.check_returns(resolve("bail")[1], ds, {}, "d.hdf5")  # augmented needs nothing


def test_envelope_loss_and_selection_scores_by_hand():
    v, g = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.0, 3.0, 3.0])
    # (V - G)^2 {1[V >= G] + K 1[V < G]} = 1, 10, 0 with K = 10
    assert float(bail.penalty_loss(v, g, 10.0)) == pytest.approx(11 / 3)
    assert float(bail.penalty_loss(v, g, 10.0, jnp.array([1.0, 1.0, 0.0]))) == pytest.approx(5.5)
    assert float(bail.penalty_loss(v, g, 1.0)) == pytest.approx(2 / 3)  # K = 1: plain L2 (Fig. 5.5)
    ratio = bail.selection_score(jnp.array([2.0, 0.5, -1.0]), jnp.ones(3), "ratio")
    np.testing.assert_allclose(ratio, [0.5, 1 / np.exp(-0.5), 1 / np.exp(-2.0)], rtol=1e-6)
    diff = bail.selection_score(jnp.array([2.0, 0.5, -1.0]), jnp.array([1.0, 1.0, 3.0]), "difference")
    np.testing.assert_allclose(diff, [-1.0, 0.5, 4.0])  # eq. 5.16: G - V
    mask, order, border = bail.top_k(jnp.array([0.3, 0.9, 0.1, 0.5]), 2)
    np.testing.assert_array_equal(mask, [False, True, False, True])
    assert list(order[:2]) == [1, 3] and float(border) == pytest.approx(0.5)


def test_apply_in_blocks_matches_one_pass():
    x = jnp.arange(30.0).reshape(10, 3)
    fn = lambda rows: rows.sum(axis=-1) * 2.0
    np.testing.assert_allclose(bc.apply_in_blocks(fn, x, block=4), fn(x))  # 3 blocks, 2 padded rows


def test_marwil_weights_favour_high_advantage():
    adv = jnp.array([-1.0, 0.0, 2.0])
    w = bc.marwil_weights(adv, jnp.float32(1.0), beta=1.0)
    np.testing.assert_allclose(w, np.exp([-3.0, -2.0, 0.0]), rtol=1e-6)  # exp(beta A / c), max -> 1
    flat = bc.marwil_weights(adv, jnp.float32(1.0), beta=0.0)
    np.testing.assert_allclose(flat, 1.0)  # beta = 0 is behaviour cloning
    # c is the square root of the moving average of A^2: 4 -> c = 2; beta scales the exponent
    w4 = bc.marwil_weights(adv, jnp.float32(4.0), beta=0.5)
    np.testing.assert_allclose(w4, np.exp(0.5 * np.array([-3.0, -2.0, 0.0]) / 2.0), rtol=1e-6)


@pytest.mark.parametrize("rate", [0.0, 0.3, 1.0])
def test_marwil_moving_average_of_squared_advantage(rate):
    """c^2 <- c^2 + rate (mean_batch A^2 - c^2), with A = G - V(s) at the update's value params:
    mean A^2 is 2 value_loss / vf_coeff of the same update."""
    ds = two_action_dataset()
    sets = [*TINY, "algo.value_hidden_sizes=[16]", "algo.adv_norm_start=0.25", f"algo.adv_norm_rate={rate}"]
    _, algo_cfg = resolve("marwil", [*sets, "algo.vf_coeff=0.5"])
    algo = bc.MARWIL.make(algo_cfg, 2, 1)
    state = algo.init(jax.random.PRNGKey(0), ds)
    _, metrics = jax.jit(algo.update)(state, ds, jnp.arange(50), jax.random.PRNGKey(1), jnp.int32(0))
    mean_sq = 2.0 * float(metrics["value_loss"]) / 0.5
    assert mean_sq > 0.05  # the value net starts far from the returns: the two terms differ
    want = 0.25 + rate * (mean_sq - 0.25)
    np.testing.assert_allclose(float(metrics["adv_scale"]) ** 2, want, rtol=1e-5)


def test_offline_config_is_strict():
    cfg, algo_cfg = resolve("bail", ["algo.penalty_k=500", "eval_episodes=3"], seeds=2)
    assert (algo_cfg.penalty_k, cfg.eval_episodes, cfg.seeds) == (500.0, 3, 2)
    assert (algo_cfg.select_fraction, resolve("pbail")[1].select_fraction) == (0.30, 0.25)
    with pytest.raises(ConfigError, match="valid in algo.: .*penalty_k"):
        resolve("bail", ["algo.no_such_key=1"])
    with pytest.raises(ConfigError, match="ratio, difference, return"):
        resolve("bail", ["algo.selection=best"])
    with pytest.raises(ConfigError, match="augmented, plain, oracle"):
        resolve("pbail", ["algo.returns=mc"])
    assert resolve("pbail", ["algo.returns=oracle"])[1].returns == "oracle"
    with pytest.raises(ConfigError, match="eval_interval_epochs"):
        resolve("bc", [], epochs=1.3)
    with pytest.raises(ConfigError, match="envelope_epochs"):
        resolve("bail", [], epochs=40)
    with pytest.raises(ConfigError, match="valid: .*bail"):
        resolve("nope")
    # 1 epoch = dataset.size samples; evaluations every 0.5 epoch in whole mini-batches.
    cfg, algo_cfg = resolve("bc", ["batch_size=50"], epochs=20)
    sched = schedule(cfg, algo_cfg, 1000)
    assert (sched.updates_per_eval, sched.num_evals, sched.total_updates) == (10, 40, 400)
    assert sched.epoch(30) == 1.5
    with pytest.raises(ConfigError, match="less than one mini-batch of 1000; valid: batch_size <= 500"):
        schedule(*resolve("bail"), 1000)  # the authors' batch of 1000 on a 1000-row dataset
    with pytest.raises(ConfigError, match="would run 133.333 epochs instead of 100"):
        schedule(*resolve("bc", ["batch_size=100"]), 300)


def test_cli_help_lists_learner_fields_and_dry_run(capsys):
    import argparse

    from mjxrl.offline import offline_cli

    parser = argparse.ArgumentParser(prog="mjxrl")
    offline_cli.add_parser(parser.add_subparsers(dest="command"))
    with pytest.raises(SystemExit):
        parser.parse_args(["offline", "--help"])
    text = capsys.readouterr().out
    assert "--algo bail learner fields" in text and "algo.penalty_k" in text and "algo.beta" in text
    args = parser.parse_args(["offline", "--dataset", "x.hdf5", "--algo", "bc", "--dry-run", "--epochs", "4"])
    assert offline_cli.cmd_offline(args) == 0
    resolved = json.loads(capsys.readouterr().out)
    assert resolved["offline"]["epochs"] == 4 and resolved["algo"]["name"] == "bc"
    args = parser.parse_args(["offline", "--dataset", "/no/such/file.hdf5"])
    with pytest.raises(ConfigError, match="no such file"):
        offline_cli.cmd_offline(args)


def train_direct(algo, dataset: Dataset, num_updates: int, batch_size: int, seed: int = 0):
    """One seed, ``num_updates`` (sample -> update) steps in one jitted scan; (state, metrics [T])."""

    def run(key, data):
        state = algo.init(key, data)

        def one(s, t):
            k_s, k_u = jax.random.split(jax.random.fold_in(key, t))
            return algo.update(s, data, algo.sample_indices(s, k_s, batch_size), k_u, t)

        return jax.lax.scan(one, state, jnp.arange(num_updates, dtype=jnp.int32))

    return fast_jit(run)(jax.random.PRNGKey(seed), dataset)


def two_action_dataset(rows: int = 512) -> Dataset:
    """One-step episodes: action +0.5 earns 1, action -0.5 earns 0 (half each), from random states."""
    key_obs, key_act = jax.random.split(jax.random.PRNGKey(3))
    obs = jax.random.uniform(key_obs, (rows, 2), minval=-1.0, maxval=1.0)
    good = jax.random.bernoulli(key_act, 0.5, (rows,))
    action = jnp.where(good, 0.5, -0.5)[:, None]
    return Dataset(
        obs,
        action,
        good.astype(jnp.float32),
        obs,
        jnp.ones(rows, bool),
        jnp.zeros(rows, bool),
        jnp.zeros(rows, jnp.int32),
    )


def test_marwil_imitates_high_advantage_actions_more_than_bc():
    ds = two_action_dataset()
    sets = [*TINY, "algo.value_hidden_sizes=[32,32]", "algo.adv_norm_start=0.25", "algo.lr=3e-3"]
    _, algo_cfg = resolve("marwil", sets)
    algo = bc.MARWIL.make(algo_cfg, 2, 1)
    state, metrics = train_direct(algo, ds, 400, 64)
    mean_action = float(jnp.mean(algo.act(state, ds.obs)))
    # BC would average +0.5 and -0.5 to ~0; weights exp(A / 0.5) with A = +-0.5 give ~(e^2 - 1)/(e^2 + 1)/2.
    assert mean_action > 0.25, mean_action
    assert np.all(np.isfinite(np.asarray(metrics["value_loss"])))


def test_progressive_bail_selects_p_percent_of_each_batch_and_the_good_actions():
    ds = two_action_dataset()
    _, algo_cfg = resolve("pbail", [*TINY, "algo.envelope_hidden_sizes=[32,32]", "algo.lr=3e-3"])
    algo = bail.PBAIL.make(algo_cfg, 2, 1)
    state, metrics = train_direct(algo, ds, 400, 64)
    np.testing.assert_allclose(metrics["selected_fraction"], 16 / 64)  # int(0.25 * 64) of each batch
    assert float(jnp.mean(algo.act(state, ds.obs))) > 0.4
    env_loss = np.asarray(metrics["envelope_loss"])
    assert env_loss[-20:].mean() < env_loss[:5].mean()
    # Algorithm 6 draws every mini-batch from the training split only.
    assert not np.any(np.asarray(state.val_mask)[np.asarray(state.pool[: int(state.pool_size)])])


def point_rollout(env, good: np.ndarray, key: int = 0):
    """Episodes of the ``point`` task stepped in numpy with the task's own model constants.

    MuJoCo's Euler step with implicit damping for two slide joints of unit mass: per substep
    ``v += dt (gear a - damping v) / (1 + dt damping)``, ``q += dt v``; reward ``-|q| - c |a|^2``
    (equal to the MJX env to 3e-7 over random actions; checked when this test was written). Numpy
    keeps this fixture free of an MJX compile; the loop still evaluates in the real MJX env.
    """
    m = env.mj_model
    dt, gear, damping = float(m.opt.timestep), float(m.actuator_gear[0, 0]), float(m.dof_damping[0])
    rng = np.random.default_rng(key)
    n = len(good)
    q = rng.uniform(-1.0, 1.0, (n, 2)) * env.config.reset_noise_scale
    v = np.zeros((n, 2))
    rows = []
    for _ in range(LENGTH):
        obs = np.concatenate([q, v], axis=1)
        scripted = np.clip(-2.0 * q - 0.5 * v, -1.0, 1.0)
        action = np.where(good[:, None], scripted, rng.uniform(-1.0, 1.0, (n, 2)))
        for _ in range(env.config.frame_skip):
            v = v + dt * (gear * action - damping * v) / (1.0 + dt * damping)
            q = q + dt * v
        reward = -np.linalg.norm(q, axis=1) - env.config.ctrl_cost_weight * np.sum(action**2, axis=1)
        rows.append((obs, action, reward, np.concatenate([q, v], axis=1)))
    # [T, N, ...] -> episode-major stream [N * T, ...]
    return [np.swapaxes(np.stack(x), 0, 1).reshape(n * LENGTH, -1).astype(np.float32) for x in zip(*rows)]


def make_point_dataset(good: np.ndarray, key: int = 0) -> tuple[Dataset, float]:
    """Point-task episodes (``good[e]``: scripted, else uniform random) and their mean episode return.

    Rewards are shifted by +1.5 so returns are positive, as BAIL-ratio assumes (same-length episodes:
    the shift keeps the ranking of behaviours); the returned mean episode return is the unshifted
    one, comparable with evaluations. Every episode ends by the 50-step time limit.
    """
    from mjxrl.envs import make

    obs, action, reward, next_obs = point_rollout(make("point"), good, key)
    rows = len(good) * LENGTH
    timestep = jnp.tile(jnp.arange(LENGTH, dtype=jnp.int32), len(good))
    ds = Dataset(
        jnp.asarray(obs),
        jnp.asarray(action),
        jnp.asarray(reward[:, 0]) + 1.5,
        jnp.asarray(next_obs),
        jnp.zeros(rows, bool),
        timestep == LENGTH - 1,
        timestep,
    )
    return ds, float(reward.sum() / len(good))


@pytest.fixture(scope="module")
def point_dataset():
    """Point-task data mixing good and bad behaviour: even episodes drive to the origin, odd ones
    act uniformly at random."""
    good = np.arange(EPISODES) % 2 == 0
    ds, _ = make_point_dataset(good)
    return ds, np.repeat(good, LENGTH)


POINT_META = {"env": "point", "env_config": {}, "episode_length": LENGTH}  # horizon 0 -> 50


BAIL_SETS = [
    *TINY,
    "algo.envelope_hidden_sizes=[32,32]",
    "algo.envelope_lr=1e-2",  # 205 envelope updates instead of the protocol's 50 000
    "algo.gamma=0.9",
    "algo.aug_min_window=10",
    "algo.envelope_epochs=10.25",  # 20 updates per epoch: the switch is at update 205, mid-chunk
]


@pytest.fixture(scope="module")
def bail_run(point_dataset, tmp_path_factory):
    ds, good = point_dataset
    cfg, algo_cfg = resolve("bail", BAIL_SETS, seeds=2, epochs=20)
    out = tmp_path_factory.mktemp("bail")
    program = compile_program(cfg, algo_cfg, ds, POINT_META)
    with open(out / "progress.txt", "w") as progress:
        result = run_offline(cfg, ds, POINT_META, str(out), algo_cfg, program=program, stream=progress)
    return cfg, algo_cfg, result, good, program


def test_bail_envelope_recovers_a_known_upper_envelope():
    """Eq. 5.13 fits the upper envelope, not the mean: one-step episodes with G = sin(2 s) - |noise|
    have the envelope sin(2 s) while E[G | s] lies ~0.8 below it; 1,000 envelope steps recover it."""
    rows = 1000
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    s = jax.random.uniform(k1, (rows, 1), minval=-2.0, maxval=2.0)
    envelope = jnp.sin(2.0 * s[:, 0])
    g = envelope - jnp.abs(jax.random.normal(k2, (rows,)))
    ds = Dataset(
        s, jnp.zeros((rows, 1)), g, s, jnp.ones(rows, bool), jnp.zeros(rows, bool), jnp.zeros(rows, jnp.int32)
    )
    _, algo_cfg = resolve("bail", ["algo.envelope_hidden_sizes=[32,32]", "algo.envelope_lr=3e-3"], epochs=100)
    parts = bail.make_parts(algo_cfg, 1, 1)
    state = parts.init(jax.random.PRNGKey(0), ds)
    np.testing.assert_allclose(state.returns, g, rtol=1e-6)  # one-step episodes: G = r

    def one(st, t):
        idx = jax.random.randint(jax.random.fold_in(jax.random.PRNGKey(1), t), (100,), 0, rows)
        return parts.envelope_step(st, ds, idx)

    state, _ = jax.jit(lambda st: jax.lax.scan(one, st, jnp.arange(1000)))(state)
    v = parts.envelope.apply(state.envelope.params, s)[:, 0]
    assert float(jnp.mean(v >= g)) >= 0.97
    assert float(jnp.mean(jnp.abs(v - envelope))) < 0.1  # plain regression (K = 1) would sit ~0.8 lower


def test_bail_envelope_lies_above_the_returns(bail_run, point_dataset):
    ds, _ = point_dataset
    _, algo_cfg, result, _, _ = bail_run
    parts = bail.make_parts(algo_cfg, 4, 2)
    learner = result.state.learner
    for s in range(2):
        phi_best = jax.tree.map(lambda x, s=s: x[s], learner.best_envelope)
        v = parts.envelope.apply(phi_best, ds.obs)[:, 0]
        assert float(jnp.mean(v >= learner.returns[s])) >= 0.95


def test_bail_selects_p_percent_and_the_good_behaviour(bail_run, point_dataset):
    _, algo_cfg, result, good, _ = bail_run
    selected = np.asarray(result.state.learner.selected)  # [S, D]
    assert np.all(selected.sum(axis=1) == int(algo_cfg.select_fraction * selected.shape[1]))
    # Half the data is good; BAIL keeps the best actions per state, and states that only the random
    # episodes visit keep their (random) best, so most but not all selected rows are good ones.
    assert np.all(selected[:, good].sum(axis=1) / selected.sum(axis=1) > 0.85)
    # The selection is Algorithm 5's: the top p% of G / V_phi'(s) with phi' the best envelope on the
    # validation rows, not the top p% by return alone.
    learner, ds = result.state.learner, point_dataset[0]
    parts = bail.make_parts(algo_cfg, 4, 2)
    k = int(algo_cfg.select_fraction * selected.shape[1])
    for s in range(2):
        phi_best = jax.tree.map(lambda x, s=s: x[s], learner.best_envelope)
        v = parts.envelope.apply(phi_best, ds.obs)[:, 0]
        score = bail.selection_score(v, learner.returns[s], algo_cfg.selection, algo_cfg.project_small_values)
        np.testing.assert_array_equal(selected[s], np.asarray(bail.top_k(score, k)[0]))
        by_return = np.asarray(bail.top_k(learner.returns[s], k)[0])
        assert np.sum(selected[s] != by_return) > 0.05 * k
    # The last evaluations beat the random behaviour by far (-40 per episode on the point env).
    assert result.score["score_mean"] > -25


def test_background_evaluation_compile_gives_the_same_run(bail_run, point_dataset, monkeypatch):
    """With the evaluation program compiled in a thread (what "auto" does off the CPU), the same
    program repeats the run exactly: every evaluation and the final learner."""
    ds, _ = point_dataset
    cfg, algo_cfg, result, _, program = bail_run
    started = []

    class Recording(mjxrl.program.BackgroundCompile):
        def run(self):
            super().run()
            started.append(self.compiled is not None)

    monkeypatch.setattr(loop, "background_compile", lambda setting="auto": True)
    monkeypatch.setattr(mjxrl.program, "BackgroundCompile", Recording)
    again = run_offline(cfg, ds, POINT_META, None, algo_cfg, program=program, quiet=True)
    assert started == [True]
    for a, b in zip(result.evals, again.evals, strict=True):
        np.testing.assert_array_equal(a["returns"], b["returns"])
    for x, y in zip(jax.tree.leaves(result.state.learner), jax.tree.leaves(again.state.learner)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_loop_writes_eval_csv_and_the_protocol_score(bail_run):
    cfg, _, result, _, _ = bail_run
    with open(f"{result.out_dir}/eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    # 20 epochs, an evaluation every 0.5 epoch once the policy trains: the switch is at update 205
    # (epoch 10.25), so the first evaluation is the chunk ending at update 210 (epoch 10.5).
    assert len(rows) == cfg.seeds * 20
    assert min(float(r["epoch"]) for r in rows) == 10.5
    lines = open(f"{result.out_dir}/progress.txt").read().splitlines()
    assert sum("no eval: the policy trains from epoch 10.25" in line for line in lines) == 20
    assert "| envelope loss " in lines[1] and "| val loss " in lines[-22]  # validated once per epoch
    assert sum("eval return" in line for line in lines) == 20 and "score" in lines[-1]
    per_seed = []
    for seed in (0, 1):
        means = [float(r["return_mean"]) for r in rows if int(r["seed"]) == seed]
        assert [float(r["epoch"]) for r in rows if int(r["seed"]) == seed][-1] == 20.0
        per_seed.append(np.mean(means[-10:]))
    score = json.load(open(f"{result.out_dir}/score.json"))
    assert score["score_mean"] == pytest.approx(np.mean(per_seed), rel=1e-5)
    assert score["score_std"] == pytest.approx(np.std(per_seed), rel=1e-4, abs=1e-4)
    assert score["score_epochs"] == [15.5 + 0.5 * i for i in range(10)]
    config = json.load(open(f"{result.out_dir}/config.json"))
    assert config["algo"]["name"] == "bail" and config["env"]["name"] == "point"
    # Seeds are independent runs.
    assert not np.allclose(*[np.asarray(result.evals[-1]["returns"][s]) for s in (0, 1)])


def test_bail_phase_switch_at_the_right_update(bail_run):
    _, _, result, _, _ = bail_run
    with open(f"{result.out_dir}/train.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["seed"]) == 0]
    flags = [float(r["policy_phase_flag"]) for r in rows]  # chunk means over 10 updates each
    assert flags[:20] == [0.0] * 20 and flags[21:] == [1.0] * 19
    assert flags[20] == pytest.approx(0.5)  # updates 200-209: imitation from update 205 on
    policy_loss = [float(r["policy_loss"]) for r in rows]
    assert np.isnan(policy_loss[:20]).all() and np.isfinite(policy_loss[20:]).all()
    # The selection happens at the last envelope update (204): pool 80% (training split) -> the 30%
    # selected rows, so updates 200-203 draw from 80% and 204-209 (after their update) from 30%.
    assert float(rows[20]["pool_fraction"]) == pytest.approx((4 * 0.8 + 6 * 0.3) / 10, rel=1e-5)
    assert float(rows[20]["selected_fraction"]) == pytest.approx(6 * 0.3 / 10, rel=1e-5)
    assert float(rows[19]["selected_fraction"]) == 0.0


def test_loop_same_seed_same_results(bail_run, point_dataset):
    ds, _ = point_dataset
    cfg, algo_cfg, result, _, program = bail_run
    meta = {"env": "point", "episode_length": LENGTH}
    again = run_offline(cfg, ds, meta, None, algo_cfg, program=program, quiet=True)
    for a, b in zip(result.evals, again.evals):
        np.testing.assert_array_equal(a["returns"], b["returns"])
    assert again.score == result.score
    assert again.out_dir is None


def test_early_stopping_restores_the_best_envelope_after_c_rises():
    ds = hand_dataset()
    _, algo_cfg = resolve("bail", ["algo.envelope_hidden_sizes=[4]", "algo.hidden_sizes=[4]"])
    parts = bail.make_parts(algo_cfg, 1, 1)
    validate = fast_jit(parts.validate)
    state = fast_jit(parts.init)(jax.random.PRNGKey(0), ds)
    assert int(state.val_mask.sum()) == int(0.2 * 7) and not bool(state.val_mask[jnp.argmax(state.returns)])
    state = validate(state, ds)  # first validation: phi' <- phi
    assert float(state.best_val) == float(state.val_loss) and int(state.bad_count) == 0
    phi_best = state.envelope.params
    # A worse envelope: V lowered by 10 everywhere (output bias), deeper under G in eq. 5.13.
    out = phi_best["params"]["Dense_1"]
    moved = {"params": {**phi_best["params"], "Dense_1": {**out, "bias": out["bias"] - 10.0}}}
    state = state._replace(envelope=state.envelope._replace(params=moved))
    for rise in range(1, algo_cfg.patience + 1):
        assert not bool(state.stopped)
        state = validate(state, ds)
        assert int(state.bad_count) == rise and float(state.val_loss) > float(state.best_val)
    assert bool(state.stopped)  # C = 4 consecutive rises: phi <- phi' and the envelope stops
    jax.tree.map(np.testing.assert_array_equal, state.envelope.params, phi_best)
    frozen, _ = fast_jit(parts.envelope_step)(state, ds, jnp.arange(7))
    jax.tree.map(np.testing.assert_array_equal, frozen.envelope.params, phi_best)


def test_ablation_variants_select_by_return_and_regress_with_l2(point_dataset):
    ds, _ = point_dataset
    key = jax.random.PRNGKey(0)
    _, by_return = resolve("bail", [*TINY, "algo.selection=return", "algo.horizon=50"])
    state = fast_jit(bail.BAIL.make(by_return, 4, 2).init)(key, ds)  # Figure 5.4: selected at init
    k = int(0.3 * ds.size)
    top = np.argsort(-np.asarray(state.returns))[:k]
    assert set(np.flatnonzero(np.asarray(state.selected))) == set(top) and int(state.pool_size) == k
    # Figure 5.5: plain regression (K = 1) validates with the plain MSE; eq. 5.13 weighs rows under
    # the envelope K = 1000 times (V of the untrained envelope is below most returns).
    val_loss = {}
    for loss in ("l2", "penalty"):
        _, cfg = resolve("bail", [*TINY, f"algo.envelope_loss={loss}", "algo.horizon=50"])
        parts = bail.make_parts(cfg, 4, 2)
        s = fast_jit(lambda k, d, parts=parts: parts.validate(parts.init(k, d), d))(key, ds)
        v = np.asarray(parts.envelope.apply(s.envelope.params, ds.obs)[:, 0])
        g, val = np.asarray(s.returns), np.asarray(s.val_mask)
        weight = np.where(v >= g, 1.0, 1000.0 if loss == "penalty" else 1.0)
        expected = np.sum((weight * (v - g) ** 2)[val]) / val.sum()
        val_loss[loss] = float(s.val_loss)
        assert val_loss[loss] == pytest.approx(expected, rel=1e-4)
    assert val_loss["penalty"] > 100 * val_loss["l2"]


def cli_args(*argv: str) -> argparse.Namespace:
    """``mjxrl offline ARGV`` parsed by the parser ``offline_cli.add_parser`` adds."""
    parser = argparse.ArgumentParser(prog="mjxrl")
    offline_cli.add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["offline", *argv])


def test_cli_end_to_end_bc_and_bail_beats_bc(bail_run, point_dataset, tmp_path, capsys):
    """`mjxrl offline --algo bc` on the mixed data, written to and read from an HDF5 file, with BAIL's run
    length, seeds and evaluation episodes: BAIL (the fixture's run) scores far above BC."""
    ds, _ = point_dataset
    cfg, _, result, _, _ = bail_run
    path = io.save(str(tmp_path / "point-mixed.hdf5"), ds, POINT_META)
    out = tmp_path / "bc"
    sets = [x for item in TINY for x in ("--set", item)]
    args = cli_args(
        "--dataset",
        path,
        "--algo",
        "bc",
        "--seeds",
        "2",
        "--epochs",
        "20",
        "--out",
        str(out),
        "--quiet",
        *sets,
    )
    assert offline_cli.cmd_offline(args) == 0
    assert capsys.readouterr().out.strip() == str(out)
    score = json.load(open(out / "score.json"))
    assert (score["algo"], score["seeds"], len(score["per_seed"])) == ("bc", [0, 1], 2)
    with open(out / "eval.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 2 * 40  # every 0.5 epoch for 20 epochs, 2 seeds
    config = json.load(open(out / "config.json"))
    assert config["algo"]["hidden_sizes"] == [32, 32] and config["env"]["name"] == "point"
    # Same evaluation keys (seed and eval index) for both learners: the same start states.
    assert result.score["score_mean"] > score["score_mean"] + 4.0, (result.score, score)
    # Running into the same --out again is refused unless --overwrite.
    with pytest.raises(OutputDirError, match="already holds a run"):
        offline_cli.cmd_offline(args)


def test_bc_reaches_the_behaviour_return_on_easy_data():
    """BC on data of one good policy (the scripted point controller) scores that policy's return."""
    from mjxrl.envs import make

    ds, _ = make_point_dataset(np.ones(EPISODES, bool), key=1)
    cfg, algo_cfg = resolve("bc", TINY, seeds=2, epochs=20)
    result = run_offline(cfg, ds, POINT_META, None, algo_cfg, quiet=True)
    # The behaviour policy's expected return (2000 numpy episodes: standard error 0.1; a random
    # policy scores about -45). The score averages 200 evaluation episodes (standard error ~0.3).
    reward = point_rollout(make("point"), np.ones(2000, bool), key=2)[2]
    behaviour_return = float(reward.sum() / 2000)
    assert -12 < behaviour_return < -9
    assert result.score["score_mean"] >= 1.1 * behaviour_return, (result.score, behaviour_return)


def test_cli_bad_input_names_what_is_valid(tmp_path, capsys):
    with pytest.raises(ConfigError, match="bail, bc, bcq, bear, marwil, pbail"):
        offline_cli.cmd_offline(cli_args("--dataset", "x.hdf5", "--algo", "nope"))
    with pytest.raises(ConfigError, match="no such file"):
        offline_cli.cmd_offline(cli_args("--dataset", str(tmp_path / "missing.hdf5"), "--algo", "bc"))
    bad = tmp_path / "broken.hdf5"
    bad.write_text("not an hdf5 file")
    with pytest.raises(ConfigError, match="broken.hdf5"):
        offline_cli.cmd_offline(cli_args("--dataset", str(bad), "--algo", "bc"))
    with pytest.raises(ConfigError, match="seeds"):
        offline_cli.cmd_offline(cli_args("--dataset", str(bad), "--seeds", "0"))
    # An occupied --out is refused before the dataset is read (here it could not even be loaded).
    done = tmp_path / "done"
    done.mkdir()
    (done / "score.json").write_text("{}")
    with pytest.raises(OutputDirError, match=r"already holds a run \(score.json\)"):
        offline_cli.cmd_offline(cli_args("--dataset", str(bad), "--algo", "bc", "--out", str(done)))
    assert offline_cli.main(["--dataset", str(tmp_path / "missing.hdf5")]) == 2
    assert "mjxrl offline: error: --dataset" in capsys.readouterr().err


def test_cli_env_names_the_env_of_a_d4rl_file_without_metadata(point_dataset, tmp_path, monkeypatch):
    """A D4RL-layout HDF5 file without mjxrl's metadata (as D4RL ships them): ``--env`` names its env,
    whose observation/action sizes must match; ``--overwrite`` keeps the replaced run until the new
    one has finished."""
    import h5py

    ds, _ = point_dataset
    path = io.save(str(tmp_path / "d4rl.hdf5"), ds, POINT_META)
    with h5py.File(path, "a") as f:
        for key in list(f.attrs):
            del f.attrs[key]
    sets = [x for item in TINY for x in ("--set", item)]
    base = ["--dataset", path, "--algo", "bc", "--seeds", "2", "--epochs", "1", "--quiet", *sets]
    with pytest.raises(ConfigError, match="names no env .* give --env ENV"):
        offline_cli.cmd_offline(cli_args(*base, "--out", str(tmp_path / "a")))
    with pytest.raises(ConfigError, match=r"sizes 4/2 but env 'hopper' \(from --env\) has 11/3"):
        offline_cli.cmd_offline(cli_args(*base, "--env", "hopper", "--out", str(tmp_path / "b")))
    with pytest.raises(ConfigError, match="unknown env 'nope'"):
        offline_cli.cmd_offline(cli_args(*base, "--env", "nope"))
    with_meta = io.save(str(tmp_path / "ours.hdf5"), ds, POINT_META)  # names point: --env must agree
    with pytest.raises(ConfigError, match="was collected in 'point'"):
        offline_cli.cmd_offline(cli_args(*[with_meta if a == path else a for a in base], "--env", "hopper"))

    old = tmp_path / "old"
    old.mkdir()
    for name in ("config.json", "eval.csv", "score.json"):
        (old / name).write_text(f"old {name}")
    args = cli_args(*base, "--env", "point", "--out", str(old), "--overwrite")
    with monkeypatch.context() as m:
        m.setattr(loop, "protocol_score", lambda *a: (_ for _ in ()).throw(RuntimeError("died")))
        with pytest.raises(RuntimeError):
            offline_cli.cmd_offline(args)
    assert sorted(os.listdir(old)) == ["config.json", "eval.csv", "score.json"]
    assert (old / "score.json").read_text() == "old score.json"  # the replaced run is back
    assert offline_cli.cmd_offline(args) == 0
    assert json.load(open(old / "config.json"))["env"]["name"] == "point"
    assert json.load(open(old / "score.json"))["env"] == "point" and not (old / ".replaced-run").exists()
