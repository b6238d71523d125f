"""BCQ and BEAR (thesis chapter 5 baselines): their math on hand-computed arrays, and tiny offline runs.

One jitted runner per learner (jit(vmap over 2 seeds(scan over updates))) is compiled once and reused
for every dataset of the same shape, so the whole file stays a few compiles.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import losses
from mjxrl.offline import bcq, bear, registry
from mjxrl.offline.base import Dataset

OBS, ACT, ROWS, EP_LEN = 3, 2, 512, 32
NUM_UPDATES, BATCH = 300, 64
TINY = dict(vae_hidden_sizes=(64, 64), critic_hidden_sizes=(32, 32), actor_hidden_sizes=(32, 32))
#: Tests only: LLVM -O0 compiles these programs ~3x faster on CPU (they then run ~2x slower).
fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
mmd = fast_jit(bear.mmd, static_argnums=(2, 3))
_W = np.random.default_rng(123).normal(size=(OBS, ACT)).astype(np.float32)


def behaviour(obs: np.ndarray) -> np.ndarray:
    """The deterministic part of the behaviour policy: a = f(s) in (-0.8, 0.8)."""
    return 0.8 * np.tanh(1.5 * obs @ _W)


@functools.cache
def behaviour_dataset() -> Dataset:
    """One run of a deterministic (good) behaviour policy a = f(s): episodes of EP_LEN steps, truncated.

    Every state has exactly one action in the data, so off-data actions have no Q evidence at all:
    what BCQ and BEAR must do is stay near f(s) where a plain actor-critic would follow the critic's
    extrapolation. reward = -|s|^2.
    """
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (ROWS, OBS)).astype(np.float32)
    timestep = (np.arange(ROWS) % EP_LEN).astype(np.int32)
    next_obs = np.clip(0.8 * obs + 0.3 * rng.normal(size=obs.shape), -1, 1).astype(np.float32)
    # within an episode the next row's obs IS this row's next_obs (a stream, as the contract says)
    cont = timestep[1:] != 0
    obs[1:][cont] = next_obs[:-1][cont]
    action = behaviour(obs).astype(np.float32)
    reward = -np.sum(np.square(obs), -1).astype(np.float32)
    truncated = (timestep == EP_LEN - 1) | (np.arange(ROWS) == ROWS - 1)
    terminated = np.zeros(ROWS, bool)
    return Dataset(*map(jnp.asarray, (obs, action, reward, next_obs, terminated, truncated, timestep)))


def make_algo(name: str, **overrides):
    spec = registry.get(name)
    # BEAR: a 100-step warm start, and a dual step fast enough to matter within NUM_UPDATES (the authors'
    # lr 1e-3 moves log alpha by ~1e-3 per update: it needs thousands of updates, not hundreds)
    extra = {"warmstart_steps": 100, "lagrange_lr": 0.05, "log_lagrange_init": 0.0} if name == "bear" else {}
    return spec.make(spec.config_cls(**TINY, **extra, **overrides), OBS, ACT)


@functools.cache
def runner(name: str):
    """(train, act) jitted once per learner; the dataset is an argument, so same-shape data reuse them.

    train(keys [S], dataset) -> (state, metrics [NUM_UPDATES, S]): init and all updates in ONE compile.
    """
    algo = make_algo(name)

    def train(keys, dataset):
        def body(carry, step):
            state, keys = carry
            split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)  # [S, 3, 2]
            indices = jax.vmap(algo.sample_indices, in_axes=(0, 0, None))(state, split[:, 1], BATCH)
            state, metrics = jax.vmap(algo.update, in_axes=(0, None, 0, 0, None))(
                state, dataset, indices, split[:, 2], step
            )
            return (state, split[:, 0]), metrics

        state = jax.vmap(algo.init, in_axes=(0, None))(keys, dataset)
        (state, _), metrics = jax.lax.scan(body, (state, keys), jnp.arange(NUM_UPDATES))
        return state, metrics

    return fast_jit(train), fast_jit(jax.vmap(algo.act, in_axes=(0, None)))


@functools.cache
def trained(name: str):
    train, _ = runner(name)
    state, metrics = train(jax.random.split(jax.random.PRNGKey(0), 2), behaviour_dataset())
    return state, jax.tree.map(np.asarray, metrics)


def test_registry_resolves_and_every_field_has_help():
    for name, cls in (("bcq", bcq.BCQConfig), ("bear", bear.BEARConfig)):
        spec = registry.get(name)
        assert spec.config_cls is cls
        assert all(f.metadata.get("help") for f in dataclasses.fields(cls))
    assert bear.BEARConfig().mmd_sigma == 10.0 and bear.BEARConfig().num_mmd_samples == 5
    assert bcq.BCQConfig().phi == 0.05 and bcq.BCQConfig().soft_clip_lambda == 0.75


def test_mmd_laplacian_hand_computed():
    x = jnp.array([[0.0], [1.0]])
    y = jnp.array([[0.0], [3.0]])
    # sigma = 0.5: k(a, b) = exp(-|a - b| / (2 * 0.5)) = exp(-|a - b|)
    kxx = (2 + 2 * math.exp(-1)) / 4
    kyy = (2 + 2 * math.exp(-3)) / 4
    kxy = (math.exp(0) + math.exp(-3) + math.exp(-1) + math.exp(-2)) / 4
    expected = math.sqrt(kxx + kyy - 2 * kxy + 1e-6)
    np.testing.assert_allclose(mmd(x, y, 0.5), expected, rtol=1e-6)
    # the authors' Gaussian form exp(-|a - b|^2 / (2 sigma)), sigma = 0.5: exp(-d^2)
    gxx = (2 + 2 * math.exp(-1)) / 4
    gyy = (2 + 2 * math.exp(-9)) / 4
    gxy = (1 + math.exp(-9) + math.exp(-1) + math.exp(-4)) / 4
    np.testing.assert_allclose(mmd(x, y, 0.5, "gaussian"), math.sqrt(gxx + gyy - 2 * gxy + 1e-6), rtol=1e-6)
    # L1 over action dims: two 2-d points at L1 distance 3 (sigma = 1.5 -> k = exp(-1))
    a, b = jnp.array([[0.0, 0.0]]), jnp.array([[1.0, -2.0]])
    np.testing.assert_allclose(mmd(a, b, 1.5), math.sqrt(2 - 2 * math.exp(-1) + 1e-6), rtol=1e-6)


def test_mmd_zero_for_identical_sets_and_grows_with_shift():
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 5, ACT))  # 4 rows of 5 samples
    same = mmd(x, x, 10.0)
    assert same.shape == (4,)
    np.testing.assert_allclose(same, math.sqrt(1e-6), rtol=1e-3)  # only the epsilon floor is left
    by_shift = [float(jnp.mean(mmd(x, x + s, 10.0))) for s in (0.1, 0.5, 2.0, 8.0)]
    assert by_shift[0] > 2 * math.sqrt(1e-6)
    assert all(a < b for a, b in zip(by_shift, by_shift[1:], strict=False))


def test_vae_loss_decreases_and_reconstructs_a_deterministic_behaviour():
    state, metrics = trained("bcq")  # the behaviour VAE trained inside BCQ's updates
    assert metrics["vae_loss"][-20:].mean() < 0.2 * metrics["vae_loss"][:20].mean()
    vae = bcq.make_behaviour_vae(bcq.BCQConfig(**TINY), ACT)
    obs = behaviour_dataset().obs
    decoded, raw = fast_jit(jax.vmap(vae.sample, in_axes=(0, None, None, None)), static_argnums=3)(
        state.vae, obs, jax.random.PRNGKey(4), 3
    )
    assert decoded.shape == raw.shape == (2, ROWS, 3, ACT)  # [S, D, n, A]
    np.testing.assert_allclose(decoded, jnp.tanh(raw), atol=1e-6)
    err = np.abs(np.asarray(decoded) - behaviour(np.asarray(obs))[None, :, None, :]).mean(axis=(1, 2, 3))
    assert np.all(err < 0.05), err  # vs. a mean |a| of about 0.4


def test_sampled_latents_are_clipped():
    vae = bcq.make_behaviour_vae(bcq.BCQConfig(**TINY), ACT)
    z = vae.latents(jax.random.PRNGKey(0), (1000,))
    assert z.shape == (1000, 2 * ACT)
    assert float(jnp.max(jnp.abs(z))) <= 0.5 and float(jnp.max(jnp.abs(z))) == pytest.approx(0.5)


def test_bcq_perturbation_is_bounded_by_phi():
    phi = 0.05
    net = bcq.Perturbation((16,), ACT, phi)
    obs = jax.random.normal(jax.random.PRNGKey(0), (500, OBS))
    action = jax.random.uniform(jax.random.PRNGKey(1), (500, ACT), minval=-1, maxval=1)

    @fast_jit
    def perturbed(key):
        params = net.init(key, obs[0], action[0])
        big = jax.tree.map(lambda p: 100.0 * p, params)  # saturate the tanh: the bound must still hold
        return net.apply(params, obs, action), net.apply(big, obs, action)

    for out in perturbed(jax.random.PRNGKey(2)):
        assert float(jnp.max(jnp.abs(out - action))) <= phi * bcq.MAX_ACTION + 1e-6
        assert float(jnp.max(jnp.abs(out))) <= bcq.MAX_ACTION
    inside = np.asarray(jnp.all(jnp.abs(action) < 1 - phi, axis=-1))
    reach = np.max(np.abs(np.asarray(out - action))[inside])
    assert reach > 0.9 * phi  # ... and is reached


def test_soft_clipped_double_q_target_hand_computed():
    # q_next [B=2, n=3 sampled actions, N=2 critics]
    q_next = jnp.array([[[1.0, 3.0], [2.0, 2.0], [0.0, 5.0]], [[-1.0, -2.0], [4.0, 0.0], [1.0, 1.0]]])
    # lambda 0.75: row 0 -> max(1.5, 2.0, 1.25) = 2; row 1 -> max(-1.75, 1.0, 1.0) = 1
    np.testing.assert_allclose(bcq.soft_clipped_target(q_next, 0.75), [2.0, 1.0])
    np.testing.assert_allclose(bcq.soft_clipped_target(q_next, 1.0), [2.0, 1.0])  # hard clip: max_i min_j
    np.testing.assert_allclose(bcq.soft_clipped_target(q_next, 0.0), [5.0, 4.0])  # max_i max_j
    np.testing.assert_allclose(bcq.soft_clipped_target(q_next, 0.5), [2.5, 2.0])
    # the second transition terminated: no bootstrap
    reward, discount = jnp.array([1.0, 0.5]), jnp.array([1.0, 0.0])
    y = losses.td_target(reward, discount, bcq.soft_clipped_target(q_next, 0.75), 0.99)
    np.testing.assert_allclose(y, [1.0 + 0.99 * 2.0, 0.5])


def test_gather_discount_is_one_minus_terminated_and_truncation_bootstraps():
    ds = behaviour_dataset()
    ds = ds._replace(terminated=ds.terminated.at[5].set(True))
    rows = jnp.array([5, EP_LEN - 1, 7], jnp.int32)  # terminated, truncated, neither
    batch = bcq.gather_batch(ds, rows)
    np.testing.assert_array_equal(batch.discount, [0.0, 1.0, 1.0])
    np.testing.assert_array_equal(batch.obs, ds.obs[rows])
    np.testing.assert_array_equal(batch.next_obs, ds.next_obs[rows])
    assert bool(ds.truncated[EP_LEN - 1])


def test_argmax_action_picks_the_best_candidate():
    q = jnp.array([[0.0, 2.0, 1.0], [5.0, -1.0, 4.0]])
    cands = jnp.arange(12.0).reshape(2, 3, 2)
    np.testing.assert_array_equal(bcq.argmax_action(q, cands), [[2.0, 3.0], [6.0, 7.0]])


@pytest.mark.parametrize("name", ["bcq", "bear"])
def test_learner_stays_close_to_the_data_under_jit_vmap(name):
    state, metrics = trained(name)
    for key, value in metrics.items():
        assert value.shape == (NUM_UPDATES, 2), key
        assert np.all(np.isfinite(value)), key
    assert np.all(metrics["critic_loss"][-20:].mean(0) < metrics["critic_loss"][:20].mean(0))

    ds = behaviour_dataset()
    _, act = runner(name)
    action = np.asarray(act(state, ds.obs))  # [S, D, A]
    assert action.shape == (2, ROWS, ACT) and np.all(np.abs(action) <= 1.0)
    err = np.abs(action - np.asarray(ds.action)).mean(axis=(1, 2))
    spread = np.abs(np.asarray(ds.action) - np.asarray(ds.action).mean(0)).mean()
    assert np.all(err < 0.1), err  # BCQ: VAE error + |xi| <= 0.05; BEAR: the MMD constraint
    assert spread > 0.35  # so staying close is not trivial
    # deterministic, and a function of each observation alone (permuting the batch permutes the actions)
    perm = np.random.default_rng(1).permutation(ROWS)
    np.testing.assert_array_equal(np.asarray(act(state, ds.obs)), action)
    np.testing.assert_allclose(np.asarray(act(state, ds.obs[perm])), action[:, perm], atol=1e-6)
    # seeds differ
    leaves = jax.tree.leaves(getattr(state, "ac", state).critic)  # BEARState nests BCQ's state as .ac
    assert not np.allclose(leaves[0][0], leaves[0][1])
    assert not np.allclose(metrics["critic_loss"][:, 0], metrics["critic_loss"][:, 1])

    if name == "bcq":
        assert np.all(metrics["perturbation_abs"] <= 0.05 + 1e-6)
    else:
        warm = metrics["warmstart"][:, 0]
        np.testing.assert_array_equal(warm, (np.arange(NUM_UPDATES) < 100).astype(np.float32))
        # actor loss = -(1 - warm) Q-hat + alpha MMD, alpha the multiplier before this update's dual
        # step (exp(log_lagrange_init) = 1 at the first update): no Q term during the warm start
        alpha = np.concatenate([np.ones((1, 2)), metrics["lagrange"][:-1]])
        want = -(1.0 - warm[:, None]) * metrics["q_pi"] + alpha * metrics["mmd"]
        np.testing.assert_allclose(metrics["actor_loss"], want, rtol=1e-4, atol=1e-5)
        assert np.all(np.abs(metrics["q_pi"][100:]) > 1e-3)  # so the Q term is visible after it
        assert np.all(metrics["lagrange"] >= math.exp(-5) - 1e-6)
        assert np.all(metrics["lagrange"] <= math.exp(10) * (1 + 1e-6))
        assert metrics["mmd"][-20:].mean() < 0.5 * metrics["mmd"][:20].mean()
        # dual ascent: while MMD > eps = 0.05 the multiplier grows
        assert np.all(metrics["mmd"][:20] > 0.05) and np.all(metrics["lagrange"][20] > metrics["lagrange"][0])


@pytest.mark.parametrize("name", ["bcq", "bear"])
def test_terminated_transitions_do_not_bootstrap_in_update(name):
    ds = behaviour_dataset()
    ds = ds._replace(terminated=jnp.ones_like(ds.terminated), reward=jnp.full_like(ds.reward, 0.25))
    train, _ = runner(name)  # same shapes: no new compile
    _, metrics = train(jax.random.split(jax.random.PRNGKey(7), 2), ds)
    np.testing.assert_allclose(np.asarray(metrics["target_mean"]), 0.25, rtol=1e-6)


def test_bcq_update_target_and_perturbation_step_written_out():
    """One BCQ update against its parts assembled by hand: the target takes n VAE actions at s' from
    the VAE AFTER this update's VAE step, perturbs them with the TARGET perturbation net, scores them
    with the TARGET critics, soft-clips (lambda min + (1 - lambda) max over critics), maxes over the
    n and bootstraps where not terminated; the perturbation step then ascends Q_1 of the updated critic."""
    cfg = bcq.BCQConfig(**TINY)
    algo = make_algo("bcq")
    ds = behaviour_dataset()
    ds = ds._replace(terminated=ds.terminated.at[jnp.arange(0, BATCH, 5)].set(True))
    state = algo.init(jax.random.PRNGKey(0), ds)
    rng = np.random.default_rng(4)
    apart = lambda t: jax.tree.map(lambda x: x + 0.2 * rng.standard_normal(x.shape).astype(x.dtype), t)  # noqa: E731
    state = state._replace(critic_target=apart(state.critic_target), actor_target=apart(state.actor_target))
    rows, key = jnp.arange(BATCH), jax.random.PRNGKey(3)
    new, metrics = jax.jit(algo.update)(state, ds, rows, key, jnp.int32(0))

    learner = bcq.make_learner(cfg, ACT)
    perturb = bcq.Perturbation(tuple(cfg.actor_hidden_sizes), ACT, cfg.phi, cfg.weight_init)
    batch = bcq.gather_batch(ds, rows)
    key_vae, key_target, key_actor = jax.random.split(key, 3)
    vae_params = learner.vae.step(state.vae, state.vae_opt, batch.obs, batch.action, key_vae)[0]
    n = cfg.num_target_actions

    def target(actor, critic):
        sampled = learner.vae.sample(vae_params, batch.next_obs, key_target, n)[0]  # [B, n, A]
        reps = bcq.repeat_obs(batch.next_obs, n)
        q = np.asarray(
            learner.critic_net.apply(critic, reps, perturb.apply(actor, reps, sampled)), np.float64
        )
        lam = cfg.soft_clip_lambda
        v = (lam * q.min(-1) + (1 - lam) * q.max(-1)).max(-1)  # [B]
        return np.asarray(batch.reward) + cfg.gamma * np.asarray(batch.discount) * v

    y = target(state.actor_target, state.critic_target)
    np.testing.assert_allclose(float(metrics["target_mean"]), y.mean(), rtol=1e-5, atol=1e-6)
    for other in (target(state.actor, state.critic_target), target(state.actor_target, state.critic)):
        assert abs(other.mean() - y.mean()) > 1e-4  # the check (tolerance ~1e-5) tells the networks apart

    sampled = learner.vae.sample(vae_params, batch.obs, key_actor, 1)[0][..., 0, :]

    def q1(actor):
        return np.asarray(
            learner.critic_net.apply(new.critic, batch.obs, perturb.apply(actor, batch.obs, sampled))
        )[:, 0]

    np.testing.assert_allclose(float(metrics["actor_loss"]), -q1(state.actor).mean(), rtol=1e-5, atol=1e-6)
    assert q1(new.actor).mean() > q1(state.actor).mean()  # one Adam step up Q_1
