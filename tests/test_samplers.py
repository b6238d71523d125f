"""Replay samplers: ERE (eq. 3.7, Algorithm 2, Figure 3.3), PER (eqs. 3.3-3.5), EXP (eq. 3.6)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import buffer, config
from mjxrl import trainer as train


def _ids(n):
    return {"id": jnp.arange(n, dtype=jnp.int32)}


def _filled(sampler, capacity, batch_size, n=None, **params):
    buf = buffer.make(capacity, sampler, batch_size, params)
    state = buf.init({"id": jnp.zeros((), jnp.int32)})
    return buf, buf.add(state, _ids(capacity if n is None else n))


def test_ere_window_is_eq_3_7():
    n, eta, c_min, big_k = 1_000_000, 0.995, 5000, 1000
    for k in (0, 1, 10, 500, 999, 1000):
        expected = max(n * eta ** (k * 1000 / big_k), c_min)
        assert float(buffer.ere_window(k, big_k, eta, n, c_min)) == pytest.approx(expected, rel=1e-5)
    # Shorter phases shrink faster: the last update always reaches eta^1000 (section 3.4.4).
    assert float(buffer.ere_window(200, 200, 0.999, n, 1)) == pytest.approx(n * 0.999**1000, rel=1e-4)
    # c_min binds when eta^1000 N is smaller (eta = 0.99: N eta^1000 = 43 < 5000).
    assert float(buffer.ere_window(1000, 1000, 0.99, n, c_min)) == c_min
    # "It does not have any effect for eta >= 0.995 since the range cannot be lower than 6000".
    assert float(buffer.ere_window(1000, 1000, 0.995, n, c_min)) > 6000


@pytest.mark.parametrize("window", ["capacity", "size"])
def test_ere_samples_only_the_most_recent_c_k(window):
    capacity, size, c_min = 10_000, 4_000, 50
    buf, state = _filled(
        "ere", capacity, 4096, n=size, ere_window=window, ere_c_min=c_min, ere_adaptive=False
    )
    # Start a phase of K = 100 updates (an episode of 100 steps, 1 update per step) ...
    state = buf.observe(state, jnp.array(True), jnp.array(100), jnp.array(0.0), jnp.array(size), 1)
    n = capacity if window == "capacity" else size
    for step in (0, 40, 99):
        ids = np.asarray(buf.sample(state, jax.random.PRNGKey(step), step).batch["id"])
        c_k = min(max(n * 0.995 ** (step * 1000 / 100), c_min), size)
        newest = size - 1
        assert ids.min() >= newest - int(c_k) + 1 and ids.max() >= newest - 10
        # ... uniform inside the window: the oldest allowed id is reached too.
        assert ids.min() <= newest - int(c_k) + 1 + int(0.02 * c_k) + 1
    # The next env step continues the phase: k advances by the updates per step.
    nxt = buf.observe(state, jnp.array(False), jnp.array(0), jnp.array(0.0), jnp.array(size + 1), 1)
    assert int(nxt.sampler["phase_k"]) == 1 and int(nxt.sampler["phase_updates"]) == 100


def _expected_counts(sampler, prefill, reps=4000, **params):
    """Figure 3.3: a 1000-slot FIFO; add one point, make one update of batch 1 (x reps), 1000 times."""
    capacity = 1000
    buf = buffer.make(capacity, sampler, reps, params)
    state = buf.init({"id": jnp.zeros((), jnp.int32)})
    if prefill:
        state = buf.add(state, {"id": jnp.full((capacity,), -1, jnp.int32)})
    state = buf.observe(state, jnp.array(True), jnp.array(capacity), jnp.array(0.0), jnp.array(0), 1)

    def step(carry, t):
        state, counts = carry
        state = buf.add(state, {"id": t[None]})
        state = buf.observe(state, jnp.array(False), jnp.array(0), jnp.array(0.0), t + 1, 1)
        # observe() advanced k by one before the first update: undo for an exact k = t.
        ids = buf.sample(state, jax.random.PRNGKey(t), jnp.asarray(-1) if sampler == "ere" else 0).batch["id"]
        counts = counts.at[jnp.where(ids >= 0, ids, capacity)].add(1.0, mode="drop")
        return (state, counts), None

    (_, counts), _ = jax.lax.scan(step, (state, jnp.zeros(capacity)), jnp.arange(capacity))
    return np.asarray(counts) / reps


def test_figure_3_3_uniform_matches_analytic_and_ere_flattens():
    t = np.arange(1, 1001)
    empty = _expected_counts("uniform", prefill=False)
    analytic_empty = np.array([np.sum(1.0 / np.arange(i, 1001)) for i in t])  # 1/t + ... + 1/1000
    np.testing.assert_allclose(empty, analytic_empty, atol=0.22)  # 5 sigma of the estimate at t = 1
    full = _expected_counts("uniform", prefill=True)
    np.testing.assert_allclose(full, (1000 - t + 1) / 1000, atol=0.08)  # (1000 - t)/1000 0-based; 5 sigma
    ere_params = {"ere_eta0": 0.996, "ere_c_min": 1, "ere_adaptive": False}
    ere_empty = _expected_counts("ere", prefill=False, **ere_params)
    ere_full = _expected_counts("ere", prefill=True, **ere_params)

    def spread(c):  # coefficient of variation over the positions (0 = perfectly flat)
        return np.std(c) / np.mean(c)

    assert spread(ere_empty) < 0.6 * spread(empty)
    assert spread(ere_full) < 0.6 * spread(full)
    # ERE gives the newest data far more samples than uniform sampling does.
    assert ere_full[-100:].mean() > 5 * full[-100:].mean()


def test_ere_adaptive_eta_follows_algorithm_2():
    """Episodes of 1000 steps; eta after each episode from the return improvement over 20K steps."""
    eta0, horizon, length = 0.995, 20_000, 1000
    buf = buffer.make(100, "ere", 4, {"ere_eta0": eta0, "ere_horizon": horizon})

    @jax.jit
    def run(returns):  # returns[i]: return of episode i, which ends at env step (i + 1) * length
        def step(state, t):
            i = t // length - 1
            done = t % length == 0
            state = buf.observe(state, done, jnp.array(length), returns[jnp.maximum(i, 0)], t, 1)
            return state, state.sampler["eta"]

        init = buf.init({"id": jnp.zeros((), jnp.int32)})
        state, eta = jax.lax.scan(step, init, jnp.arange(1, len(returns) * length + 1))
        return state, eta[length - 1 :: length]  # eta after each episode

    rising = 50.0 * np.arange(60)  # +1000 return per 20 episodes (= the horizon)
    flat = np.full(40, rising[-1])
    returns = np.concatenate([rising, flat]).astype(np.float32)
    state, etas = run(jnp.asarray(returns))
    etas = np.asarray(etas)
    np.testing.assert_allclose(etas[:20], eta0)  # before the horizon: eta0
    np.testing.assert_allclose(etas[20:60], eta0, rtol=1e-6)  # steady improvement = I_max -> eta0
    assert float(state.sampler["max_improvement"]) == pytest.approx(1000.0)
    for i in range(60, 100):  # plateau: improvement shrinks linearly to 0 after 20 episodes
        r = np.clip((returns[i] - returns[i - 20]) / 1000.0, 0, 1)
        assert etas[i] == pytest.approx(eta0 * r + (1 - r), abs=1e-6), i
    assert etas[-1] == pytest.approx(1.0)  # no improvement: uniform sampling
    assert float(buffer.ere_eta(eta0, jnp.array(250.0), jnp.array(1000.0))) == pytest.approx(
        eta0 * 0.25 + 0.75
    )


def test_ere_compares_only_against_returns_that_happened():
    """Before the first episode ends there is no return to compare against (thesis l.1604: "the
    episode return 500,000 timesteps earlier"): a steady +1 per episode from 500 is a steady
    improvement, so eta stays eta0, not dragged towards 1 by a comparison with a made-up 0."""
    eta0, horizon, length = 0.995, 3000, 1000
    buf = buffer.make(100, "ere", 4, {"ere_eta0": eta0, "ere_horizon": horizon})

    @jax.jit
    def run(returns):
        def step(state, t):
            i = t // length - 1
            state = buf.observe(state, t % length == 0, jnp.array(length), returns[jnp.maximum(i, 0)], t, 1)
            return state, state.sampler["eta"]

        state, eta = jax.lax.scan(step, buf.init({"id": jnp.zeros((), jnp.int32)}), jnp.arange(1, 20_001))
        return state, eta[length - 1 :: length]

    state, etas = run(jnp.asarray(500.0 + np.arange(20), jnp.float32))
    np.testing.assert_allclose(np.asarray(etas), eta0, rtol=1e-6)
    assert float(state.sampler["max_improvement"]) == pytest.approx(3.0)  # R_i - R_{i-3}


@pytest.mark.parametrize("structure", ["sumtree", "flat"])
def test_per_frequencies_and_weights(structure):
    capacity, beta1, beta2 = 8, 0.4, 0.4
    params = {"per_beta1": beta1, "per_beta2": beta2, "per_eps": 0.0, "per_structure": structure}
    buf, state = _filled("per", capacity, 50_000, **params)
    p = jnp.array([0.1, 0.5, 1.0, 2.0, 4.0, 8.0, 0.2, 3.0])
    state = buf.update_priorities(state, jnp.arange(capacity), p)
    sample = buf.sample(state, jax.random.PRNGKey(0))
    freq = np.bincount(np.asarray(sample.indices), minlength=capacity) / 50_000
    expected = np.asarray(p) ** beta1 / np.sum(np.asarray(p) ** beta1)
    chi2 = 50_000 * np.sum((freq - expected) ** 2 / expected)
    assert chi2 < 24.3  # 99.9% quantile of chi-square with 7 degrees of freedom
    # Weights (1 / (N P(i)))^beta2 normalised by the largest one (the smallest priority's).
    w = (capacity * expected) ** -beta2
    np.testing.assert_allclose(
        np.asarray(sample.weights), (w / w.max())[np.asarray(sample.indices)], rtol=1e-5
    )
    # A new transition enters with the largest priority seen so far.
    state = buf.add(state, {"id": jnp.array([99], jnp.int32)})
    assert float(state.sampler["priority"][0]) == pytest.approx(8.0)


def test_per_weights_as_eq_3_5_are_not_normalised():
    """``per_weights = "eq3.5"``: w_i = (1 / (N P(i)))^beta2 exactly, the thesis' equation."""
    capacity, beta1, beta2 = 8, 0.4, 0.4
    params = {"per_beta1": beta1, "per_beta2": beta2, "per_eps": 0.0, "per_weights": "eq3.5"}
    buf, state = _filled("per", capacity, 1000, **params)
    p = jnp.array([0.1, 0.5, 1.0, 2.0, 4.0, 8.0, 0.2, 3.0])
    state = buf.update_priorities(state, jnp.arange(capacity), p)
    sample = buf.sample(state, jax.random.PRNGKey(0))
    prob = np.asarray(p) ** beta1 / np.sum(np.asarray(p) ** beta1)
    w = (capacity * prob) ** -beta2
    np.testing.assert_allclose(np.asarray(sample.weights), w[np.asarray(sample.indices)], rtol=1e-5)
    assert np.asarray(sample.weights).max() > 1  # not divided by the maximum


def test_per_sumtree_stays_consistent_with_skipped_rows():
    capacity = 6
    buf = buffer.make(capacity, "per", 4, {"per_beta1": 1.0, "per_eps": 0.0})
    state = buf.init({"id": jnp.zeros((), jnp.int32)})
    state = buf.add(state, _ids(4), valid=jnp.array([True, False, True, True]))  # 3 rows written
    state = buf.update_priorities(state, jnp.array([0, 2]), jnp.array([0.5, 3.0]))
    tree = state.sampler["tree"]
    leaves = np.asarray(tree["sum"][-1])
    np.testing.assert_allclose(leaves[:3], [0.5, 1.0, 3.0])  # row 1 got the max priority (1.0) on add
    np.testing.assert_array_equal(leaves[3:], 0.0)  # skipped rows never reached a leaf
    assert float(tree["sum"][0][0]) == pytest.approx(4.5)
    assert float(tree["min"][0][0]) == pytest.approx(0.5)


def test_per_under_vmap_keeps_each_seeds_priorities():
    buf, _ = _filled("per", 4, 2000, per_eps=0.0)
    states = jax.vmap(lambda _: buf.add(buf.init({"id": jnp.zeros((), jnp.int32)}), _ids(4)))(jnp.arange(2))
    prios = jnp.array([[1.0, 0.0001, 0.0001, 0.0001], [0.0001, 0.0001, 0.0001, 1.0]])
    states = jax.vmap(buf.update_priorities)(states, jnp.tile(jnp.arange(4), (2, 1)), prios)
    samples = jax.vmap(buf.sample)(states, jax.random.split(jax.random.PRNGKey(1), 2))
    assert np.mean(np.asarray(samples.indices[0]) == 0) > 0.9
    assert np.mean(np.asarray(samples.indices[1]) == 3) > 0.9


def test_exp_frequencies_follow_density():
    capacity, lam, batch = 1000, 3e-3, 200_000
    buf, state = _filled("exp", capacity, batch, exp_lambda=lam)
    ids = np.asarray(buf.sample(state, jax.random.PRNGKey(2)).batch["id"])
    recency = capacity - 1 - ids
    bins = np.linspace(0, capacity, 11)
    freq = np.histogram(recency, bins)[0] / batch
    density = np.exp(-lam * np.arange(capacity))
    expected = np.add.reduceat(density / density.sum(), bins[:-1].astype(int))
    chi2 = batch * np.sum((freq - expected) ** 2 / expected)
    assert chi2 < 27.9  # 99.9% quantile, 9 degrees of freedom
    assert recency.min() >= 0 and recency.max() < capacity


def test_per_in_the_loop_updates_priorities_from_td_errors():
    """The loop hands each update's sampled indices and |TD errors| to the PER sampler: with an update
    whose |TD error| of a sampled row i is 0.001 i + 0.01, every row ever sampled ends at priority
    0.001 i + 0.01 + eps, every other row at the priority new rows enter with."""
    sets = [
        "algo.hidden_sizes=[16,16]",
        "algo.warmup_steps=0",
        "algo.update_after=50",
        "train.log_interval=100",
    ]
    sets += ["train.num_env_steps=100", "train.eval_interval=100", "buffer.capacity=1000"]
    cfg = config.resolve("point", "sop-per", sets=sets)
    c = train.build(cfg)
    real_update = c.algo.update

    def update(learner, sample, key, do_actor):
        learner, metrics, td_abs = real_update(learner, sample, key, do_actor)
        return learner, metrics, 0.001 * sample.indices.astype(jnp.float32) + 0.01 + 0 * td_abs

    prog = train.compile_program(cfg, components=c._replace(algo=c.algo._replace(update=update)))
    state, row = prog.chunk(prog.init(train.seed_keys(cfg)), jnp.asarray(0, jnp.int32))
    prio = np.asarray(state.buffer.sampler["priority"][0][:100])
    eps = cfg.buffer.per_eps
    by_index = 0.001 * np.arange(100) + 0.01 + eps
    sampled = np.isclose(prio, by_index, rtol=1e-6)
    assert sampled.sum() > 50  # 50 updates of batch 256 from 50-100 rows reach most rows
    # the rest still hold the entry priority (the largest seen so far when they entered: 1, as no
    # |TD error| + eps here exceeds it)
    np.testing.assert_array_equal(prio[~sampled], 1.0)
    assert np.isfinite(row["critic_loss"][0])


def test_ere_in_the_loop_follows_the_episodes_of_the_first_env():
    """The loop tells ERE of each episode end: after 220 steps of 50-step episodes the current
    phase has K = 50 x G updates and is 20 x G updates old, and the latest return is the sum of
    the stored rewards of the episode that ended at step 200."""
    sets = ["algo.hidden_sizes=[16]", "algo.warmup_steps=0", "algo.update_after=1", "algo.utd_ratio=2"]
    sets += ["algo.policy_delay=2", "train.num_env_steps=220", "train.log_interval=220"]
    sets += ["train.eval_interval=220", "buffer.capacity=1000"]
    cfg = config.resolve("point", "sop-ere", sets=sets)
    prog = train.compile_program(cfg)
    state, row = prog.chunk(prog.init(train.seed_keys(cfg)), jnp.asarray(0, jnp.int32))
    s = jax.tree.map(lambda x: np.asarray(x[0]), state.buffer.sampler)
    assert int(s["phase_updates"]) == 50 * 2
    assert int(s["phase_k"]) == 20 * 2
    reward = np.asarray(state.buffer.data.reward[0])
    np.testing.assert_allclose(float(s["last_return"]), reward[150:200].sum(), rtol=1e-5)
    # four completed episodes, their mean return in the chunk's row
    np.testing.assert_allclose(
        float(row["train_return_mean"][0]), reward[:200].reshape(4, 50).sum(1).mean(), rtol=1e-5
    )
