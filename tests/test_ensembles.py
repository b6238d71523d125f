"""Ensemble critics (thesis chapter 4): AQE, its variants, REDQ, TQC, schedules and Q-bias."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import config, losses
from mjxrl import trainer as train
from mjxrl.algos import ActionSpace
from mjxrl.algos import make as make_algo
from mjxrl.algos.actor_critic import ensemble_critic
from mjxrl.networks import CriticEnsemble
from mjxrl.types import Sample, Transition

Q = jnp.array([[3.0, -1.0, 2.0, 7.0, 0.0, 5.0], [1.0, 1.0, 4.0, -2.0, 6.0, 0.5]])  # [B=2, N*h=6]


def _algo_cfg(algo, *sets):
    return config.resolve("point", algo, sets=["algo.hidden_sizes=[16]", *sets]).algo


def test_keep_k_is_mean_of_k_lowest_and_k_can_be_a_traced_value():
    np.testing.assert_allclose(losses.keep_lowest_mean(Q, 2), [(-1 + 0) / 2, (-2 + 0.5) / 2])
    np.testing.assert_allclose(losses.keep_lowest_mean(Q, 6), Q.mean(-1), rtol=1e-6)
    np.testing.assert_allclose(losses.keep_lowest_mean(Q, 1), Q.min(-1))
    # K as a vmapped value (a sweep axis): one program, different K per lane.
    ks = jnp.array([1.0, 3.0, 6.0])
    out = jax.jit(jax.vmap(lambda k: losses.keep_lowest_mean(Q, k)))(ks)
    np.testing.assert_allclose(out[1], [(-1 + 0 + 2) / 3, (-2 + 0.5 + 1) / 3], rtol=1e-6)


def test_aqe_reduction_runs_over_flattened_heads():
    reduce = ensemble_critic(
        _algo_cfg("aqe", "algo.num_critics=3", "algo.critic_heads=2", "algo.keep_k=4")
    ).reduce
    np.testing.assert_allclose(
        reduce(Q, jax.random.PRNGKey(0)), [(-1 + 0 + 2 + 3) / 4, (-2 + 0.5 + 1 + 1) / 4]
    )


def test_median_and_remove_minmax():
    np.testing.assert_allclose(losses.median(Q), [(2 + 3) / 2, (1 + 1) / 2])
    np.testing.assert_allclose(losses.remove_min_max_mean(Q), [(0 + 2 + 3 + 5) / 4, (0.5 + 1 + 1 + 4) / 4])


def test_redq_subset_has_exactly_m_members_and_changes_per_update():
    masks = [np.asarray(losses.random_subset_mask(jax.random.PRNGKey(i), 10, 2)) for i in range(50)]
    assert all(m.sum() == 2 for m in masks)
    assert len({tuple(np.flatnonzero(m)) for m in masks}) > 20  # fresh subsets
    # Each member is chosen about M/N = 20% of the time.
    freq = np.mean(masks, axis=0)
    assert np.all(np.abs(freq - 0.2) < 0.15)
    # Min over the chosen members' heads (N = 3 members x h = 2 heads).
    mask = jnp.array([False, True, True])
    np.testing.assert_allclose(losses.subset_min(Q, mask, heads=2), [0.0, -2.0])


def test_tqc_drops_exactly_d_times_n_atoms():
    cfg = _algo_cfg("tqc", "algo.num_critics=2", "algo.critic_heads=5", "algo.tqc_drop=2")
    q = jnp.arange(10.0)[::-1][None, :]  # 10 atoms from 2 critics
    kept = ensemble_critic(cfg).reduce(q, jax.random.PRNGKey(0))
    assert kept.shape == (1, 2 * (5 - 2))
    np.testing.assert_allclose(kept[0], np.arange(6.0))  # the 4 = d*N largest atoms are gone


def test_quantile_huber_loss_hand_computed():
    # One sample, one critic with A = 2 atoms (tau = 0.25, 0.75), two target atoms.
    atoms = jnp.array([[[0.0, 1.0]]])
    target = jnp.array([[0.5, 3.0]])
    loss, _ = losses.quantile_huber_loss(atoms, target)
    # u = target - atom: atom0: (0.5, 3.0); atom1: (-0.5, 2.0); Huber(kappa=1): 0.125, 2.5, 0.125, 1.5
    # weights |tau - 1{u<0}|: atom0 (0.25, 0.25); atom1 (|0.75 - 1| = 0.25, 0.75)
    atom0 = (0.25 * 0.125 + 0.25 * 2.5) / 2
    atom1 = (0.25 * 0.125 + 0.75 * 1.5) / 2
    assert float(loss) == pytest.approx(atom0 + atom1)


def test_ensemble_members_are_initialised_independently_and_heads_share_hidden_layers():
    net = CriticEnsemble((8,), num_critics=4, heads=2)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 3)), jnp.zeros((1, 2)))
    hidden = params["params"]["VmapMLP_0"]["Dense_0"]["kernel"]  # [N, in, 8]
    assert hidden.shape[0] == 4
    for i in range(4):
        for j in range(i + 1, 4):
            assert not np.allclose(hidden[i], hidden[j])
    out_kernel = params["params"]["VmapMLP_0"]["Dense_1"]["kernel"]
    assert out_kernel.shape == (4, 8, 2)  # one output layer of h = 2 units on the shared hidden layer
    q = net.apply(params, jnp.ones((5, 3)), jnp.ones((5, 2)))
    assert q.shape == (5, 8)


def test_program_does_not_grow_with_n():
    def hlo_size(n):
        cfg = config.resolve(
            "point", "aqe", sets=[f"algo.num_critics={n}", "algo.keep_k=2", "algo.hidden_sizes=[16]"]
        )
        c = train.build(cfg)
        key = jax.random.PRNGKey(0)
        ls = c.algo.init(key, jnp.zeros(4), jnp.zeros(2))
        batch = train.Transition(
            jnp.zeros((8, 4)), jnp.zeros((8, 2)), jnp.zeros(8), jnp.zeros((8, 4)), jnp.ones(8)
        )
        sample = train.buffer.Sample(batch, jnp.zeros(8, jnp.int32), jnp.ones(8))
        return len(jax.jit(c.algo.update).lower(ls, sample, key, True).as_text())

    assert hlo_size(10) < 1.2 * hlo_size(2)


def _chunk(algo, sets):
    base = ["algo.hidden_sizes=[16]", "algo.warmup_steps=0", "algo.update_after=1"]
    base += ["train.log_interval=20", "train.num_env_steps=20", "train.eval_interval=20"]
    cfg = config.resolve("point", algo, sets=[*base, *sets])
    prog = train.compile_program(cfg)
    state = prog.init(train.seed_keys(cfg))
    before = state.learner.critic_target
    state, row = prog.chunk(state, jnp.asarray(0, jnp.int32))
    return cfg, prog, state, row, before


def _counts(opt_state):
    return [int(np.asarray(x)[0]) for x in jax.tree.leaves(opt_state) if np.asarray(x).dtype == np.int32]


def test_aqe_schedule_g_critic_updates_one_actor_update_per_env_step():
    cfg, prog, state, row, _ = _chunk("aqe", ["algo.keep_k=16"])
    assert _counts(state.learner.critic_opt)[0] == 20 * 5  # G = 5 per env step
    assert _counts(state.learner.actor_opt)[0] == 20  # line 17: one per env step
    assert float(row["updates"][0]) == 100 and float(row["actor_updates"][0]) == 20
    # Q-bias diagnostics come out of the evaluation
    result = prog.evaluate(state.learner, jnp.stack([train.eval_key(cfg, 0, 1)]))
    assert np.isfinite(result["q_bias_mean"]).all() and np.isfinite(result["q_bias_std"]).all()


def test_targets_move_every_critic_update_for_aqe():
    """With target_update = every_update the target moves on critic-only updates too (Alg. 3 line 14)."""
    c = train.build(
        config.resolve("point", "aqe", sets=["algo.num_critics=3", "algo.keep_k=2", "algo.tau=0.5"])
    )
    key = jax.random.PRNGKey(0)
    ls = c.algo.init(key, jnp.zeros(4), jnp.zeros(2))
    batch = train.Transition(jnp.ones((8, 4)), jnp.ones((8, 2)), jnp.ones(8), jnp.ones((8, 4)), jnp.ones(8))
    sample = train.buffer.Sample(batch, jnp.zeros(8, jnp.int32), jnp.ones(8))
    new, _, _ = c.algo.update(ls, sample, key, jnp.asarray(False))
    leaf = lambda t: np.asarray(jax.tree.leaves(t)[0])  # noqa: E731
    np.testing.assert_allclose(
        leaf(new.critic_target), 0.5 * leaf(ls.critic_target) + 0.5 * leaf(new.critic), rtol=1e-5
    )
    np.testing.assert_array_equal(leaf(new.actor), leaf(ls.actor))


def test_q_bias_episodes_beside_the_deterministic_ones():
    """The Q-bias episodes run beside the deterministic ones without changing their returns; their
    Q comes from ``q_value`` at the actions ``policy_sample`` draws; 0 episodes give nan."""
    results = {}
    for n in (0, 3):
        cfg = config.resolve(
            "point",
            "sac",
            sets=["algo.hidden_sizes=[16]", "train.eval_episodes=4", f"train.qbias_episodes={n}"],
        )
        c = train.build(cfg)
        ls = c.algo.init(jax.random.PRNGKey(0), jnp.zeros(4), jnp.zeros(2))
        for shift in (0.0, 50.0):
            stub = c.algo._replace(q_value=lambda learner, obs, action, s=shift: jnp.full(obs.shape[0], s))
            evaluate = jax.jit(train.make_evaluate(c._replace(algo=stub)))
            results[n, shift] = jax.device_get(evaluate(ls, jax.random.PRNGKey(1)))
        real = jax.device_get(jax.jit(train.make_evaluate(c))(ls, jax.random.PRNGKey(1)))
    np.testing.assert_allclose(results[0, 0.0]["returns"], results[3, 0.0]["returns"], rtol=1e-6)
    assert np.isnan(results[0, 0.0]["q_bias_mean"]) and np.isnan(results[0, 0.0]["q_bias_std"])
    # Q = 0 and point's negative rewards (G < 0): each pair's bias is -G / max(|G|, 10), in (0, 1].
    assert results[3, 0.0]["returns"].max() < 0
    assert 0 < float(results[3, 0.0]["q_bias_mean"]) <= 1
    # A larger Q estimate gives a larger bias; the real critics give yet another value.
    assert float(results[3, 50.0]["q_bias_mean"]) > float(results[3, 0.0]["q_bias_mean"]) + 1
    assert np.isfinite(real["q_bias_mean"]) and real["q_bias_mean"] != results[3, 0.0]["q_bias_mean"]


def test_q_value_is_the_mean_of_all_estimates_and_policy_sample_draws():
    """REDQ code: Q = the ensemble average (not the actor's min); SAC's bias episodes sample actions
    and carry alpha log pi, the deterministic learners act greedily with a zero entropy term."""
    obs, key = jnp.ones((5, 4)), jax.random.PRNGKey(3)
    for algo, stochastic in (("sac", True), ("aqe", True), ("td3", False)):
        c = train.build(config.resolve("point", algo, sets=["algo.hidden_sizes=[16]"]))
        ls = c.algo.init(jax.random.PRNGKey(0), jnp.zeros(4), jnp.zeros(2))
        action, ent = c.algo.policy_sample(ls, obs, key)
        greedy = c.algo.act(ls, obs)
        assert action.shape == greedy.shape and ent.shape == (5,)
        if stochastic:
            assert not np.allclose(action, greedy) and np.all(np.asarray(ent) != 0)
        else:
            np.testing.assert_array_equal(action, greedy)
            np.testing.assert_array_equal(ent, np.zeros(5))
        cfg = c.cfg.algo
        net = CriticEnsemble(tuple(cfg.hidden_sizes), cfg.num_critics, cfg.weight_init, cfg.critic_heads)
        every = net.apply(ls.critic, obs, greedy)
        np.testing.assert_allclose(c.algo.q_value(ls, obs, greedy), np.mean(every, axis=-1), rtol=1e-6)


@pytest.mark.parametrize(
    "sets, message",
    [
        (["algo.keep_k=25"], r"exceeds the N\*h = 10\*2 = 20"),
        (["algo.target_reduction=redq", "algo.redq_m=11"], "exceeds algo.num_critics"),
    ],
)
def test_bad_ensemble_settings_are_refused(sets, message):
    with pytest.raises(config.ConfigError, match=message):
        config.resolve("hopper", "aqe", sets=sets)


def test_tqc_drop_must_leave_atoms():
    with pytest.raises(config.ConfigError, match="tqc_drop"):
        config.resolve("hopper", "tqc", sets=["algo.tqc_drop=25"])


def test_presets_match_tables_4_9_and_4_10():
    aqe = config.resolve("hopper", "aqe").algo
    assert (aqe.num_critics, aqe.critic_heads, aqe.utd_ratio, aqe.actor_q) == (10, 2, 5, "mean")
    assert aqe.keep_k == 10  # Hopper: K = 10 (Table 4.10)
    assert config.resolve("walker2d", "aqe").algo.keep_k == 16
    assert config.resolve("halfcheetah", "aqe").algo.keep_k == 20
    tqc = config.resolve("hopper", "tqc").algo
    assert (tqc.num_critics, tqc.critic_heads, tqc.critic_hidden_sizes, tqc.tqc_drop) == (
        5,
        25,
        (512, 512, 512),
        5,
    )
    assert config.resolve("halfcheetah", "tqc").algo.tqc_drop == 0
    redq = config.resolve("hopper", "redq").algo
    assert (redq.num_critics, redq.redq_m, redq.utd_ratio) == (10, 2, 5)
    assert config.resolve("hopper", "redq-g20").algo.utd_ratio == 20


def test_theorem_4_1_monte_carlo():
    """Parts 1-4 of Theorem 4.1 on the tabular model (Monte-Carlo, 5 standard errors of slack)."""
    from mjxrl.theory import expected_bias

    key = jax.random.PRNGKey(0)
    z = {
        (n, k): expected_bias(jax.random.fold_in(key, 100 * n + k), n, k, samples=100_000)
        for n, k in [(2, 1), (2, 2), (5, 1), (5, 3), (5, 5), (10, 1), (10, 5), (10, 10), (11, 5)]
    }
    for n in (2, 5, 10):
        mean, err = z[(n, n)]
        assert mean > -5 * err  # 1. E[Z_{N,N}] >= 0 (clearly > 0: max over actions of a mean)
        assert mean > 0
    for n, k_lo, k_hi in [(5, 1, 3), (5, 3, 5), (10, 1, 5), (10, 5, 10)]:
        assert z[(n, k_lo)][0] < z[(n, k_hi)][0]  # 2. monotone in K
    assert z[(11, 5)][0] < z[(10, 5)][0]  # 3. more critics, lower bias for a fixed K
    assert z[(10, 1)][0] < -0.1  # 4. a negative bias for small K and large N


# One update of each ensemble learner, recomputed by hand in numpy (float64): the next action, every
# member's heads from its own slice of the vmapped parameters (so the member-major column order is
# checked too), the target reduction, the critic loss with importance weights, td_abs, the actor
# loss on the ensemble mean and the per-critic-update target move.
ENSEMBLES = {
    "aqe": ["algo.num_critics=3", "algo.critic_heads=2", "algo.keep_k=4"],
    "redq": ["algo.num_critics=4", "algo.redq_m=2"],
    "tqc": ["algo.num_critics=2", "algo.critic_heads=5", "algo.tqc_drop=2"],
}
OBS_DIM, ACT_DIM, BATCH = 4, 2, 16


def _np_mlp(layers, x):
    """ReLU MLP from a list of (kernel, bias) numpy pairs (the last layer linear)."""
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return x


def _np_layers(tree, member=None):
    """(kernel, bias) pairs of an MLP's Dense_0, Dense_1, ... (of one ensemble member if given)."""
    names = sorted(tree, key=lambda n: int(n.split("_")[1]))

    def pick(a):
        return np.asarray(a if member is None else a[member], np.float64)

    return [(pick(tree[n]["kernel"]), pick(tree[n]["bias"])) for n in names]


def _np_heads(cfg, critic, obs, action):
    """[B, N*h]: member i's heads in columns i*h .. i*h + h - 1, each member from its own parameters."""
    mlp = critic["params"]["VmapMLP_0"]
    x = np.concatenate([obs, action], axis=-1)
    return np.concatenate([_np_mlp(_np_layers(mlp, i), x) for i in range(cfg.num_critics)], axis=-1)


def _np_sac_action(actor, obs, key):
    """SAC's tanh-Gaussian sample a = tanh(mu + sigma z), z = normal(key), and log pi(a|s)."""
    out = _np_mlp(_np_layers(actor["params"]["MLP_0"]), obs)
    mu, log_std = out[:, :ACT_DIM], np.clip(out[:, ACT_DIM:], -20.0, 2.0)
    z = np.asarray(jax.random.normal(key, (obs.shape[0], ACT_DIM)), np.float64)
    u = mu + np.exp(log_std) * z
    gauss = -0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi)
    return np.tanh(u), np.sum(gauss - np.log(1.0 - np.tanh(u) ** 2), axis=-1)


def _np_quantile_loss(atoms, target, weights):
    """TQC eq. 10 written as loops: for each sample, critic n and quantile m, the mean over target
    atoms of |tau_m - 1{u < 0}| Huber(u), u = y - theta_m; summed over n and m, weighted mean over B."""
    batch, n_critics, n_atoms = atoms.shape
    per_sample = np.zeros(batch)
    for b in range(batch):
        for n in range(n_critics):
            for m in range(n_atoms):
                tau = (2 * m + 1) / (2 * n_atoms)
                u = target[b] - atoms[b, n, m]
                huber = np.where(np.abs(u) <= 1.0, 0.5 * u**2, np.abs(u) - 0.5)
                per_sample[b] += np.mean(np.abs(tau - (u < 0)) * huber)
    return np.mean(weights * per_sample)


def _ensemble_case(name):
    sets = ["algo.hidden_sizes=[16]", "algo.critic_hidden_sizes=[16]", "algo.init_alpha=0.5", "algo.tau=0.25"]
    cfg = config.resolve("point", name, sets=[*sets, *ENSEMBLES[name]]).algo
    algo = make_algo(cfg, ActionSpace(low=-jnp.ones(ACT_DIM), high=jnp.ones(ACT_DIM)))
    ls = algo.init(jax.random.PRNGKey(0), jnp.zeros(OBS_DIM), jnp.zeros(ACT_DIM))
    rng = np.random.default_rng(1)  # targets apart from the online critics, so that "which net" shows
    noisy = lambda x: jnp.asarray(x + 0.1 * rng.standard_normal(x.shape), x.dtype)  # noqa: E731
    ls = ls._replace(critic_target=jax.tree.map(noisy, ls.critic_target))
    k = jax.random.split(jax.random.PRNGKey(7), 4)
    batch = Transition(
        obs=jax.random.normal(k[0], (BATCH, OBS_DIM)),
        action=jax.random.uniform(k[1], (BATCH, ACT_DIM), minval=-1.0, maxval=1.0),
        reward=jax.random.normal(k[2], (BATCH,)),
        next_obs=jax.random.normal(k[3], (BATCH, OBS_DIM)),
        discount=jnp.asarray(np.arange(BATCH) % 4 != 0, jnp.float32),  # every 4th row terminated
    )
    weights = jnp.linspace(0.5, 1.5, BATCH)  # PER-style importance weights
    sample = Sample(batch, jnp.arange(BATCH, dtype=jnp.int32), weights)
    return cfg, ls, jax.jit(algo.update), sample


def _np_target(cfg, ls, sample, key):
    """r + gamma d (reduce(Q'(s', a')) - alpha log pi(a'|s')): [B], or [B, kept atoms] for TQC."""
    b = jax.tree.map(lambda x: np.asarray(x, np.float64), sample.batch)
    key_target = jax.random.split(key)[0]
    a_next, logp = _np_sac_action(ls.actor, b.next_obs, key_target)
    q = _np_heads(cfg, ls.critic_target, b.next_obs, a_next)
    if cfg.target_reduction == "keep_k":
        v = np.sort(q, axis=-1)[:, : int(cfg.keep_k)].mean(-1)
    elif cfg.target_reduction == "redq":
        subset_key = jax.random.fold_in(key_target, 1)
        mask = np.asarray(losses.random_subset_mask(subset_key, cfg.num_critics, cfg.redq_m))
        v = q[:, mask].min(-1)  # h = 1: one column per member
    else:  # tqc: pool all atoms, sort, drop the d*N largest
        v = np.sort(q, axis=-1)[:, : cfg.num_critics * (cfg.critic_heads - cfg.tqc_drop)]
    entropy = 0.5 * logp  # alpha = init_alpha
    if v.ndim == 2:
        return b.reward[:, None] + cfg.gamma * b.discount[:, None] * (v - entropy[:, None])
    return b.reward + cfg.gamma * b.discount * (v - entropy)


@pytest.mark.parametrize("name", list(ENSEMBLES))
def test_ensemble_update_matches_the_update_written_out(name):
    cfg, ls, update, sample = _ensemble_case(name)
    key = jax.random.PRNGKey(11)
    new, metrics, td_abs = update(ls, sample, key, jnp.asarray(True))
    y = _np_target(cfg, ls, sample, key)
    np.testing.assert_allclose(float(metrics["target_mean"]), y.mean(), rtol=2e-5, atol=2e-6)
    b = jax.tree.map(lambda x: np.asarray(x, np.float64), sample.batch)
    w = np.asarray(sample.weights, np.float64)
    q = _np_heads(cfg, ls.critic, b.obs, b.action)  # online, before the step
    if name == "tqc":
        atoms = q.reshape(BATCH, cfg.num_critics, cfg.critic_heads)
        want_loss, want_td = _np_quantile_loss(atoms, y, w), np.abs(y.mean(-1) - atoms.mean((1, 2)))
    else:  # sum over the N*h estimates of each one's weighted mean squared TD error
        err = q - y[:, None]
        want_loss, want_td = np.sum(np.mean(w[:, None] * err**2, axis=0)), np.mean(np.abs(err), -1)
    np.testing.assert_allclose(float(metrics["critic_loss"]), want_loss, rtol=2e-5)
    np.testing.assert_allclose(np.asarray(td_abs), want_td, rtol=2e-5, atol=1e-6)
    # Targets move after the critic update (every_update), toward the updated critic.
    want = jax.tree.map(lambda t, o: 0.75 * t + 0.25 * o, ls.critic_target, new.critic)
    for got, exp in zip(jax.tree.leaves(new.critic_target), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(exp), rtol=1e-5, atol=1e-6)
    # Actor loss: alpha log pi(a|s) - mean of all estimates of the UPDATED critics, a from key_actor.
    a, logp = _np_sac_action(ls.actor, b.obs, jax.random.split(key)[1])
    q_pi = _np_heads(cfg, new.critic, b.obs, a).mean(-1)
    np.testing.assert_allclose(float(metrics["actor_loss"]), np.mean(0.5 * logp - q_pi), rtol=2e-5, atol=2e-6)


def test_redq_target_draws_a_new_subset_each_update():
    """Two update keys whose subsets differ give two targets, each the min over its own subset."""
    cfg, ls, update, sample = _ensemble_case("redq")
    subset = lambda key: tuple(  # noqa: E731
        np.flatnonzero(losses.random_subset_mask(jax.random.fold_in(jax.random.split(key)[0], 1), 4, 2))
    )
    keys = [jax.random.PRNGKey(i) for i in range(20)]
    k0 = keys[0]
    k1 = next(k for k in keys[1:] if subset(k) != subset(k0))
    targets = []
    for key in (k0, k1):
        got = float(update(ls, sample, key, jnp.asarray(False))[1]["target_mean"])
        np.testing.assert_allclose(got, _np_target(cfg, ls, sample, key).mean(), rtol=2e-5, atol=2e-6)
        targets.append(got)
    assert abs(targets[0] - targets[1]) > 1e-3
