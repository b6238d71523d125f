"""The shared actor-critic update and every registered learner, on tiny networks (CPU).

Each algo's update is compiled once (``do_actor`` traced, so both the actor and the critic-only branch
run the same program) and reused by every test; learner states are cached per algo.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import algos, config, losses
from mjxrl.algos import ActionSpace
from mjxrl.algos.dpg import inverting_identity
from mjxrl.networks import Actor, CriticEnsemble
from mjxrl.types import Sample, Transition

# The chapter-3 learners (sampler presets reuse them unchanged; the ensembles of chapter 4 have
# their own semantics and tests in tests/test_ensembles.py).
ALGOS = ["ddpg", "sac", "sac-noentropy", "sop", "sop-ig", "td3", "td3plus"]
TARGET_POLICY = {"ddpg", "td3", "td3plus"}  # the presets with a Polyak-averaged target actor


def _stochastic(name: str) -> bool:
    """Whether ``name`` runs SAC's tanh-Gaussian actor (else a deterministic DPG-family actor)."""
    return algos.learner_of(name).name == "sac"


# Tiny nets; a large tau and learning rates so that one step moves every parameter measurably;
# init_alpha != 1 so that log_alpha != 0 and alpha * logp != logp.
SETS = [
    "algo.hidden_sizes=[16]",
    "algo.tau=0.25",
    "algo.actor_lr=0.01",
    "algo.critic_lr=0.01",
    "algo.alpha_lr=0.01",  # (sac's own fields: dropped for the deterministic presets by sets_for)
    "algo.init_alpha=0.5",
]


def sets_for(name: str, extra: tuple = ()) -> list[str]:
    """SETS without the temperature fields where ``name``'s learner has none."""
    sac_only = ("algo.alpha_lr", "algo.init_alpha")
    own = SETS if _stochastic(name) else [s for s in SETS if not s.startswith(sac_only)]
    return [*own, *extra]


OBS, ACT, B = 4, 2, 32  # the point env: obs [4], actions [2] in [-1, 1]
SPACE = ActionSpace(low=-jnp.ones(ACT), high=jnp.ones(ACT))
# Asymmetric bounds (centre [-0.5, 1], half range M = [1.5, 2]) for the action-formula tests.
ASYM = ActionSpace(low=jnp.array([-2.0, -1.0]), high=jnp.array([1.0, 3.0]))


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(*map(jax.tree.leaves, (a, b))))


def _assert_tree_close(a, b, atol=1e-6):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=atol)


def _perturb(tree, seed: int, scale: float = 0.1):
    """Every leaf plus scale * N(0, 1) (numpy: no per-shape XLA compiles)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(
        lambda x: jnp.asarray(np.asarray(x) + scale * rng.standard_normal(x.shape), x.dtype), tree
    )


def _last_layer(actor_params, kernel_scale: float, bias=None):
    """Actor params with the output layer's kernel scaled and (optionally) its bias replaced."""
    mlp = dict(actor_params["params"]["MLP_0"])
    name = sorted(mlp, key=lambda n: int(n.split("_")[1]))[-1]
    layer = dict(mlp[name])
    layer["kernel"] = jnp.asarray(kernel_scale * np.asarray(layer["kernel"]))
    if bias is not None:
        layer["bias"] = jnp.asarray(np.asarray(bias, np.float32))
    mlp[name] = layer
    return {"params": {"MLP_0": mlp}}


@functools.cache
def _built(name: str):
    """(cfg, algo, learner state, jitted update) for ``name`` on SPACE, shared by all tests."""
    cfg = config.resolve("point", name, sets=sets_for(name)).algo
    algo = algos.make(cfg, SPACE)
    ls = algo.init(jax.random.PRNGKey(0), jnp.zeros(OBS), jnp.zeros(ACT))  # eager: cheaper than compiling
    # Targets start equal to the online nets; move them apart so that Polyak steps and "which
    # network forms the target" are observable.
    ls = ls._replace(critic_target=_perturb(ls.critic_target, 1))
    if ls.actor_target is not None:
        ls = ls._replace(actor_target=_perturb(ls.actor_target, 2))
    return cfg, algo, ls, jax.jit(algo.update)


def _sample(discount, seed: int = 0) -> Sample:
    k = jax.random.split(jax.random.PRNGKey(100 + seed), 4)
    batch = Transition(
        obs=jax.random.normal(k[0], (B, OBS)),
        action=jax.random.uniform(k[1], (B, ACT), minval=-1.0, maxval=1.0),
        reward=jax.random.normal(k[2], (B,)),
        next_obs=jax.random.normal(k[3], (B, OBS)),
        discount=jnp.broadcast_to(jnp.asarray(discount, jnp.float32), (B,)),
    )
    return Sample(batch, jnp.arange(B, dtype=jnp.int32), jnp.ones((B,), jnp.float32))


KEY = jax.random.PRNGKey(42)


@functools.cache
def _stepped(name: str):
    """One update on the same batch and key, with and without the actor step."""
    _, _, ls, update = _built(name)
    sample = _sample(1.0)
    with_actor = update(ls, sample, KEY, jnp.asarray(True))
    critic_only = update(ls, sample, KEY, jnp.asarray(False))
    return with_actor, critic_only


@functools.cache
def _policy_fns(name: str):
    """jitted explore/act of ``name`` on the asymmetric action space (actor params do not depend on it)."""
    cfg = _built(name)[0]
    algo = algos.make(cfg, ASYM)
    return jax.jit(algo.explore), jax.jit(algo.act)


def _net_out(name: str, actor_params, obs):
    cfg = _built(name)[0]
    return Actor(tuple(cfg.hidden_sizes), ACT, out_per_dim=2 if _stochastic(name) else 1).apply(
        actor_params, obs
    )


def _scaled_actor(name: str, ls, obs):
    """Actor whose output layer is rescaled so that G = mean_k |mu_k| > 1 on about two thirds of ``obs``."""
    out = _net_out(name, ls.actor, obs)
    g = np.mean(np.abs(np.asarray(out[0] if _stochastic(name) else out)), -1)  # output biases start at zero
    return _last_layer(ls.actor, 1.5 / float(np.median(g)))


def _normalize_np(mu):
    """SOP normalisation by hand: mu / G where G = mean_k |mu_k| > 1."""
    mu = np.asarray(mu, np.float64)
    g = np.mean(np.abs(mu), axis=-1, keepdims=True)
    return np.where(g > 1.0, mu / g, mu)


def test_registry_and_presets():
    assert set(ALGOS) >= {"ddpg", "sac", "sac-noentropy", "sop", "sop-ig", "td3", "td3plus"}
    for name in ALGOS:
        cfg, algo, ls, _ = _built(name)
        assert cfg.name == name and cfg.hidden_sizes == (16,)
        assert algo.policy_delay == cfg.policy_delay
        if name in {"sac", "sac-noentropy", "sop", "sop-ig", *TARGET_POLICY}:
            assert cfg.target_policy == (name in TARGET_POLICY)
        assert (ls.actor_target is None) == (not cfg.target_policy)
        # the temperature (log_alpha and its optimiser) exists only for SAC's stochastic actor
        assert (ls.extra is None) == (not _stochastic(name))
        assert type(cfg).learner == ("sac" if _stochastic(name) else "dpg")
    assert not _stochastic("sac-noentropy")
    assert _built("td3")[1].policy_delay == 2 and _built("td3plus")[1].policy_delay == 2
    assert _built("sop")[1].policy_delay == 1
    assert _built("sac")[2].extra.log_alpha.shape == ()
    np.testing.assert_allclose(float(_built("sac")[2].extra.log_alpha), np.log(0.5), rtol=1e-6)
    with pytest.raises(ValueError, match="valid"):
        algos.learner_of("nope")


def test_action_space_from_point_env():
    from mjxrl import envs

    env = envs.make("point")
    space = ActionSpace.from_env(env)
    np.testing.assert_array_equal(np.asarray(space.low), np.asarray(SPACE.low))
    np.testing.assert_array_equal(np.asarray(space.high), np.asarray(SPACE.high))
    assert env.observation_size == OBS


@pytest.mark.parametrize("name", ALGOS)
def test_explore_and_act_within_bounds(name):
    _, _, ls, _ = _built(name)
    explore, act = _policy_fns(name)
    obs = jax.random.normal(jax.random.PRNGKey(1), (512, OBS))
    low, high = np.asarray(ASYM.low), np.asarray(ASYM.high)
    for scale in (1.0, 100.0):  # ordinary and huge network outputs (the squashing-exploration regime)
        ls_s = ls._replace(actor=_last_layer(ls.actor, scale))
        a_explore, raw = explore(ls_s, obs, jax.random.PRNGKey(2))
        a_act = act(ls_s, obs)
        for a in (a_explore, a_act):
            a = np.asarray(a)
            assert a.shape == (512, ACT) and np.isfinite(a).all()
            assert np.all(a >= low) and np.all(a <= high)
        assert raw.shape == (512, ACT)
        # exploration is noisy, acting is not
        a2, _ = explore(ls_s, obs, jax.random.PRNGKey(3))
        assert not np.allclose(np.asarray(a_explore), np.asarray(a2))
        np.testing.assert_array_equal(np.asarray(act(ls_s, obs)), np.asarray(a_act))


@pytest.mark.parametrize("name", ALGOS)
def test_act_formula(name):
    """act(): c + M tanh(mu) (SAC, tanh, tanh_net), clip(p) (SOP_IG), with SOP's normalisation where set."""
    cfg, _, ls, _ = _built(name)
    _, act = _policy_fns(name)
    obs = jax.random.normal(jax.random.PRNGKey(4), (256, OBS))
    actor = _scaled_actor(name, ls, obs)
    out = _net_out(name, actor, obs)
    mu = np.asarray(out[0] if _stochastic(name) else out, np.float64)
    g = np.mean(np.abs(mu), -1)
    assert 0.1 < np.mean(g > 1.0) < 0.95  # both regimes occur
    c, m = np.asarray(ASYM.center, np.float64), np.asarray(ASYM.half, np.float64)
    mu_n = _normalize_np(mu) if getattr(cfg, "normalize_output", False) else mu
    if not _stochastic(name) and cfg.squash == "none":
        want = np.clip(mu_n, np.asarray(ASYM.low), np.asarray(ASYM.high))
    else:
        want = c + m * np.tanh(mu_n)
    got = np.asarray(act(ls._replace(actor=actor), obs))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    if getattr(cfg, "normalize_output", False):
        # the normalisation matters on the rows with G > 1
        unnormalized = c + m * np.tanh(mu)
        assert np.all(np.abs(got - unnormalized).max(-1)[g > 1.2] > 1e-3)


@pytest.mark.parametrize("name", ALGOS)
def test_explore_noise_scale(name):
    """With a constant network output, the exploration noise is N(0, sigma) in units of M (SAC: N(0, 1))."""
    cfg, _, ls, _ = _built(name)
    explore, _ = _policy_fns(name)
    c, m = np.asarray(ASYM.center), np.asarray(ASYM.half)
    n = 4000
    if _stochastic(name):
        bias = np.zeros(2 * ACT)  # mu = 0, log_std = 0
    elif cfg.squash == "none":
        bias = c  # p = centre of the box, so clipping starts at |eps| > 1 (3.4 sigma)
    else:
        bias = np.zeros(ACT)
    ls_c = ls._replace(actor=_last_layer(ls.actor, 0.0, bias))
    obs = jax.random.normal(jax.random.PRNGKey(5), (n, OBS))
    a, _ = explore(ls_c, obs, jax.random.PRNGKey(6))
    x = (np.asarray(a, np.float64) - c) / m  # in [-1, 1]
    if _stochastic(name) or cfg.squash == "tanh":
        eps = np.arctanh(np.clip(x, -1 + 1e-7, 1 - 1e-7))
    else:
        eps = x[np.all(np.abs(x) < 1 - 1e-6, axis=-1)]  # drop the (rare) clipped rows
    sigma = 1.0 if _stochastic(name) else cfg.explore_sigma
    # 8000 draws: SE of the std is sigma/sqrt(2*8000) = 0.8% of sigma; tolerance 5%
    assert eps.size > 0.99 * n * ACT
    assert abs(eps.std() / sigma - 1.0) < 0.05, (eps.std(), sigma)
    assert abs(eps.mean()) < 0.05 * sigma
    # independent across dims and rows
    assert abs(np.corrcoef(eps.reshape(-1, ACT).T)[0, 1]) < 0.06


def test_sop_explore_is_m_tanh_of_normalized_mu_plus_noise():
    cfg, _, ls, _ = _built("sop")
    explore, _ = _policy_fns("sop")
    obs = jax.random.normal(jax.random.PRNGKey(7), (4000, OBS))
    actor = _scaled_actor("sop", ls, obs)
    a, raw = explore(ls._replace(actor=actor), obs, jax.random.PRNGKey(8))
    # explore reports the raw network output (before normalisation)
    np.testing.assert_allclose(np.asarray(raw), np.asarray(_net_out("sop", actor, obs)), rtol=1e-5, atol=1e-5)
    assert np.mean(np.mean(np.abs(np.asarray(raw)), -1) > 1.0) > 0.1
    c, m = np.asarray(ASYM.center, np.float64), np.asarray(ASYM.half, np.float64)
    u = np.arctanh(np.clip((np.asarray(a, np.float64) - c) / m, -1 + 1e-7, 1 - 1e-7))
    eps = u - _normalize_np(raw)  # a = c + M tanh(normalized mu + eps)
    assert abs(eps.std() / cfg.explore_sigma - 1.0) < 0.05
    assert abs(eps.mean()) < 0.02
    # noise added to the UNnormalised output would leave a residual of order |mu| - |mu|/G here
    assert np.abs(eps).max() < 6 * cfg.explore_sigma


@pytest.mark.parametrize("name", ALGOS)
def test_update_moves_params_and_metrics_finite(name):
    _, _, ls, _ = _built(name)
    (new, metrics, td_abs), (new_c, metrics_c, td_abs_c) = _stepped(name)
    for part in ("critic", "actor"):
        for old, upd in zip(
            jax.tree.leaves(getattr(ls, part)), jax.tree.leaves(getattr(new, part)), strict=True
        ):
            assert not np.array_equal(np.asarray(old), np.asarray(upd)), part  # every leaf moved
    expected_keys = {"critic_loss", "q_mean", "target_mean", "actor_loss", "alpha"}
    if _stochastic(name):
        expected_keys |= {"alpha_loss", "entropy"}
    assert expected_keys <= set(metrics) and set(metrics) == set(metrics_c)
    for m in (metrics, metrics_c):
        for k, v in m.items():
            assert np.shape(v) == () and np.isfinite(float(v)), k
    assert td_abs.shape == (B,) and np.all(np.asarray(td_abs) >= 0) and np.isfinite(np.asarray(td_abs)).all()
    # the critic step does not depend on whether the actor step follows
    _assert_tree_close(new.critic, new_c.critic, atol=0)
    np.testing.assert_array_equal(np.asarray(td_abs), np.asarray(td_abs_c))
    assert float(metrics["critic_loss"]) == float(metrics_c["critic_loss"])
    np.testing.assert_allclose(float(metrics["alpha"]), 0.5 if _stochastic(name) else 0.0, rtol=1e-6)


@pytest.mark.parametrize("name", ALGOS)
def test_critic_only_step_freezes_actor_and_targets(name):
    """TD3's delayed update: without the actor step, the actor, the targets and log_alpha stay put."""
    _, _, ls, _ = _built(name)
    _, (new, metrics, _) = _stepped(name)
    assert not _leaves_equal(new.critic, ls.critic)
    assert not _leaves_equal(new.critic_opt, ls.critic_opt)
    for part in ("actor", "actor_target", "critic_target", "actor_opt", "extra"):
        assert _leaves_equal(getattr(new, part), getattr(ls, part)), part
    assert float(metrics["actor_loss"]) == 0.0  # placeholder metrics on skipped actor steps


@pytest.mark.parametrize("name", ALGOS)
def test_polyak_targets_on_actor_step(name):
    cfg, _, ls, _ = _built(name)
    (new, _, _), _ = _stepped(name)
    tau = cfg.tau
    assert tau == 0.25
    # target <- (1 - tau) target + tau online, toward the networks AFTER this step's updates
    want = jax.tree.map(lambda t, o: (1 - tau) * t + tau * o, ls.critic_target, new.critic)
    _assert_tree_close(new.critic_target, want)
    if cfg.target_policy:
        want = jax.tree.map(lambda t, o: (1 - tau) * t + tau * o, ls.actor_target, new.actor)
        _assert_tree_close(new.actor_target, want)
        assert not _leaves_equal(new.actor_target, ls.actor_target)
    else:
        assert new.actor_target is None


def _log_prob_np(u, mu, log_std):
    u, mu, log_std = (np.asarray(x, np.float64) for x in (u, mu, log_std))
    gauss = -0.5 * ((u - mu) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    return np.sum(gauss - np.log(1.0 - np.tanh(u) ** 2), axis=-1)


def _v_next(name, ls, next_obs, key, actor=None, critic=None, noise_clip=None):
    """min_i Q'_i(s', a') - alpha logp(a'|s'), recomputed here from the algorithm's definition.

    Mirrors the update's key use: ``key_target, key_actor = split(key)``; the next action's noise
    is ``normal(key_target, [B, A])`` (scaled by sigma, or by exp(log_std) for SAC).
    """
    cfg = _built(name)[0]
    target_actor = ls.actor_target if cfg.target_policy else ls.actor
    actor = target_actor if actor is None else actor
    critic = ls.critic_target if critic is None else critic
    z = np.asarray(jax.random.normal(jax.random.split(key)[0], (B, ACT)), np.float64)
    out = _net_out(name, actor, next_obs)
    entropy = 0.0
    if _stochastic(name):
        mu = np.asarray(out[0], np.float64)
        log_std = np.clip(np.asarray(out[1], np.float64), -20.0, 2.0)
        u = mu + np.exp(log_std) * z
        a_next = np.tanh(u)  # M = 1
        entropy = np.exp(float(ls.extra.log_alpha)) * _log_prob_np(u, mu, log_std)
    else:
        mu = np.asarray(out, np.float64)
        mu = _normalize_np(mu) if cfg.normalize_output else mu
        clip = cfg.target_noise_clip if noise_clip is None else noise_clip
        eps = np.clip(cfg.target_sigma * z, -clip, clip)
        if cfg.squash == "tanh":
            a_next = np.tanh(mu + eps)
        elif cfg.squash == "tanh_net":
            a_next = np.clip(np.tanh(mu) + eps, -1.0, 1.0)
        else:
            a_next = np.clip(mu + eps, -1.0, 1.0)
    net = CriticEnsemble(tuple(cfg.hidden_sizes), cfg.num_critics)
    q = np.asarray(net.apply(critic, next_obs, jnp.asarray(a_next, jnp.float32)), np.float64)
    assert q.shape == (B, cfg.num_critics)
    return q.min(-1) - entropy


def _key_with_clipped_target_noise(cfg):
    """KEY if the target noise is unclipped; else, of 200 keys, the one whose target-smoothing noise
    exceeds TD3's clip the most over the batch (so that the clip visibly changes the target)."""
    if not np.isfinite(getattr(cfg, "target_noise_clip", np.inf)):  # (sac: no target noise)
        return KEY
    keys = [jax.random.fold_in(KEY, i) for i in range(200)]
    z = np.stack([np.asarray(jax.random.normal(jax.random.split(k)[0], (B, ACT))) for k in keys])
    excess = np.maximum(np.abs(cfg.target_sigma * z) - cfg.target_noise_clip, 0.0).sum(axis=(1, 2))
    return keys[int(np.argmax(excess))]


@pytest.mark.parametrize("name", ALGOS)
def test_critic_target_truncation_vs_termination(name):
    """Same batch, only discount differs: d = 0 (terminated) gives y = r; d = 1 (time-limit truncation)
    adds gamma (min_i Q_i'(s', a') - alpha logp'); a mixed batch gates row by row."""
    cfg, _, ls, update = _built(name)
    gamma = cfg.gamma
    mixed = (np.arange(B) % 3 != 0).astype(np.float32)
    s1, s0, sm = _sample(1.0), _sample(0.0), _sample(mixed)
    r = np.asarray(s1.batch.reward, np.float64)
    key = _key_with_clipped_target_noise(cfg)
    y1 = float(update(ls, s1, key, jnp.asarray(False))[1]["target_mean"])
    y0 = float(update(ls, s0, key, jnp.asarray(False))[1]["target_mean"])
    ym = float(update(ls, sm, key, jnp.asarray(False))[1]["target_mean"])
    np.testing.assert_allclose(y0, r.mean(), rtol=1e-5, atol=1e-6)  # no bootstrap after termination
    v = _v_next(name, ls, s1.batch.next_obs, key)
    np.testing.assert_allclose(y1 - y0, gamma * v.mean(), rtol=2e-5, atol=2e-6)
    np.testing.assert_allclose(ym, np.mean(r + gamma * mixed * v), rtol=2e-5, atol=2e-6)
    # the check can tell the networks apart: the online critic would give another target, and so
    # would the other actor (SOP/SAC: the current actor, never a target actor; DDPG/TD3: the target actor)
    v_online_critic = _v_next(name, ls, s1.batch.next_obs, key, critic=ls.critic)
    assert abs(gamma * v_online_critic.mean() - (y1 - y0)) > 1e-3
    if cfg.target_policy:
        v_online_actor = _v_next(name, ls, s1.batch.next_obs, key, actor=ls.actor)
        assert abs(gamma * v_online_actor.mean() - (y1 - y0)) > 1e-4
    if np.isfinite(getattr(cfg, "target_noise_clip", np.inf)):  # TD3's smoothing clip in effect on this key
        v_unclipped = _v_next(name, ls, s1.batch.next_obs, key, noise_clip=np.inf)
        assert abs(gamma * v_unclipped.mean() - (y1 - y0)) > 1e-4


def test_sop_target_uses_current_actor():
    cfg, _, ls, update = _built("sop")
    assert ls.actor_target is None and not cfg.target_policy
    s = _sample(1.0)
    y = float(update(ls, s, KEY, jnp.asarray(False))[1]["target_mean"])
    # a different current actor changes the target: it is the live actor that forms a'
    other = ls._replace(actor=_last_layer(ls.actor, 30.0))
    y_other = float(update(other, s, KEY, jnp.asarray(False))[1]["target_mean"])
    r = np.asarray(s.batch.reward, np.float64)
    np.testing.assert_allclose(
        y_other, np.mean(r + cfg.gamma * _v_next("sop", other, s.batch.next_obs, KEY)), 1e-4
    )
    assert abs(y_other - y) > 1e-4


def _actor_loss(name, actor, critic, obs, key, log_alpha):
    """The actor objective written out here: -mean Q(s, pi(s)) (SAC: mean(alpha logp - min Q))."""
    cfg = _built(name)[0]
    q_net = CriticEnsemble(tuple(cfg.hidden_sizes), cfg.num_critics)
    out = _net_out(name, actor, obs)
    if _stochastic(name):
        mu, log_std = out[0], jnp.clip(out[1], -20.0, 2.0)
        # the update draws the actor's noise from key_actor = split(key)[1]
        u = mu + jnp.exp(log_std) * jax.random.normal(jax.random.split(key)[1], mu.shape)
        gauss = -0.5 * ((u - mu) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
        log_cosh = jnp.logaddexp(u, -u) - jnp.log(2.0)
        logp = jnp.sum(gauss + 2.0 * log_cosh, -1)  # -log(1 - tanh(u)^2) = 2 log cosh(u)
        return jnp.mean(jnp.exp(log_alpha) * logp - jnp.min(q_net.apply(critic, obs, jnp.tanh(u)), -1))
    mu = out / jnp.maximum(jnp.mean(jnp.abs(out), -1, keepdims=True), 1.0) if cfg.normalize_output else out
    if cfg.actor_loss_noise:  # SAC without entropy: Q at the noisy action, noise from key_actor
        eps = cfg.explore_sigma * jax.random.normal(jax.random.split(key)[1], mu.shape)
        if cfg.squash == "tanh":
            action = jnp.tanh(mu + eps)
        elif cfg.squash == "tanh_net":
            action = jnp.clip(jnp.tanh(mu) + eps, -1.0, 1.0)
        else:
            action = jnp.clip(mu + eps, -1.0, 1.0)
    elif cfg.squash == "none":
        action = inverting_identity(mu, SPACE.low, SPACE.high) if cfg.inverting_gradients else mu
    else:
        action = jnp.tanh(mu)  # M = 1: the deterministic action without noise
    q = q_net.apply(critic, obs, action)
    q = {"first": q[:, 0], "min": jnp.min(q, -1), "mean": jnp.mean(q, -1)}[cfg.actor_q]
    return -jnp.mean(q)


def _adam_first_step(params, grads, lr):
    return jax.tree.map(lambda p, g: p - lr * g / (jnp.abs(g) + 1e-8), params, grads)


def _assert_actor_step(name, ls, sample):
    """One actor step equals Adam's first step (-lr sign(g)) on the gradient of _actor_loss, evaluated
    with the critics as updated in the same step (the critic step runs first)."""
    cfg, _, _, update = _built(name)
    new = update(ls, sample, KEY, jnp.asarray(True))[0]
    log_alpha = ls.extra.log_alpha if ls.extra is not None else None
    grads = jax.grad(_actor_loss, argnums=1)(name, ls.actor, new.critic, sample.batch.obs, KEY, log_alpha)
    want = _adam_first_step(ls.actor, grads, cfg.actor_lr)
    checked = 0
    for got, exp, g in zip(*map(jax.tree.leaves, (new.actor, want, grads)), strict=True):
        sure = np.abs(np.asarray(g)) > 1e-5  # where the sign of g is unambiguous in float32
        np.testing.assert_allclose(np.asarray(got)[sure], np.asarray(exp)[sure], atol=1e-6)
        checked += sure.sum()
    assert checked > 0.5 * sum(x.size for x in jax.tree.leaves(grads))
    return new, grads


@pytest.mark.parametrize("name", ALGOS)
def test_actor_step_ascends_q(name):
    _assert_actor_step(name, _built(name)[2], _sample(1.0))


def test_sop_ig_actor_step_uses_inverting_gradients():
    """SOP_IG with outputs far outside [-1, 1]: eq. 3.2 flips the gradient there, so the actor step
    differs from plain gradient ascent on Q_1; it matches the IG-transformed gradient."""
    cfg, _, ls, _ = _built("sop-ig")
    sample = _sample(1.0)
    obs = sample.batch.obs
    actor = _last_layer(_scaled_actor("sop-ig", ls, obs), 3.0)
    assert np.mean(np.abs(np.asarray(_net_out("sop-ig", actor, obs))) > 1.0) > 0.3
    new, grads = _assert_actor_step("sop-ig", ls._replace(actor=actor), sample)
    q_net = CriticEnsemble(tuple(cfg.hidden_sizes), cfg.num_critics)
    plain = jax.grad(lambda a: -jnp.mean(q_net.apply(new.critic, obs, _net_out("sop-ig", a, obs))[:, 0]))(
        actor
    )
    flipped = [
        np.sign(np.asarray(g)) != np.sign(np.asarray(p))
        for g, p in zip(*map(jax.tree.leaves, (grads, plain)))
    ]
    assert sum(int(f.sum()) for f in flipped) > 0


def test_sac_temperature_step():
    cfg, _, ls, _ = _built("sac")
    (new, metrics, _), _ = _stepped("sac")
    target_entropy = -float(ACT)  # nan in the preset means -dim(A)
    entropy = float(metrics["entropy"])
    # a fresh tanh-Gaussian policy (std ~ 1) has entropy well above -dim(A)
    assert entropy > target_entropy
    # alpha loss -log_alpha (logp + H_target), with mean logp = -entropy
    np.testing.assert_allclose(
        float(metrics["alpha_loss"]), -np.log(0.5) * (-entropy + target_entropy), rtol=1e-5
    )
    # gradient -(mean logp + H_target) = entropy - H_target > 0: Adam's first step is -lr * sign(grad)
    np.testing.assert_allclose(float(new.extra.log_alpha), np.log(0.5) - cfg.alpha_lr, rtol=1e-5)
    assert float(new.extra.log_alpha) < float(ls.extra.log_alpha)


def test_python_bool_branch_matches_traced_branch():
    _, algo, ls, update = _built("sop")
    sample = _sample(1.0)
    eager_branch = jax.jit(functools.partial(algo.update, do_actor=True))(ls, sample, KEY)
    traced_branch = _stepped("sop")[0]
    _assert_tree_close(eager_branch[0], traced_branch[0])
    for k in traced_branch[1]:
        np.testing.assert_allclose(float(eager_branch[1][k]), float(traced_branch[1][k]), rtol=1e-6)


def test_sample_weights_scale_the_critic_loss():
    _, _, ls, update = _built("sop")
    s = _sample(1.0)
    base = float(update(ls, s, KEY, jnp.asarray(False))[1]["critic_loss"])
    doubled = float(
        update(ls, s._replace(weights=2.0 * s.weights), KEY, jnp.asarray(False))[1]["critic_loss"]
    )
    np.testing.assert_allclose(doubled, 2.0 * base, rtol=1e-5)


def test_critic_weight_decay_enters_adam_as_pytorch_does():
    """``algo.critic_weight_decay`` (BCQ's DDPG: Adam(weight_decay=1e-2)): the L2 gradient wd * p is
    added before Adam, so with wd dominating the loss gradient, Adam's first step is -lr sign(p) on
    every kernel entry (AdamW-style decoupled decay would step -lr (sign(g) + wd p) instead)."""
    bcq_sets = sets_for("ddpg-bcq", ("algo.hidden_sizes=[16,16]",))  # its critic takes the action at layer 2
    cfg = config.resolve("point", "ddpg-bcq", sets=[*bcq_sets, "algo.critic_weight_decay=1000"]).algo
    algo = algos.make(cfg, SPACE)
    ls = algo.init(jax.random.PRNGKey(0), jnp.zeros(OBS), jnp.zeros(ACT))
    new, _, _ = jax.jit(algo.update)(ls, _sample(1.0), KEY, jnp.asarray(False))
    kernels = [
        (np.asarray(a), np.asarray(b))
        for (path, a), b in zip(
            jax.tree_util.tree_leaves_with_path(ls.critic), jax.tree.leaves(new.critic), strict=True
        )
        if "kernel" in jax.tree_util.keystr(path)
    ]
    assert kernels
    for old, upd in kernels:
        np.testing.assert_allclose(upd - old, -cfg.critic_lr * np.sign(old), atol=1e-4)
    # Without it the step follows the loss gradient's sign instead.
    plain = algos.make(config.resolve("point", "ddpg-bcq", sets=bcq_sets).algo, SPACE)
    new0, _, _ = jax.jit(plain.update)(ls, _sample(1.0), KEY, jnp.asarray(False))
    old, upd = np.asarray(jax.tree.leaves(ls.critic)[1]), np.asarray(jax.tree.leaves(new0.critic)[1])
    assert not np.allclose(upd - old, -cfg.critic_lr * np.sign(old), atol=1e-4)


def test_critic_action_layer_feeds_the_action_to_the_second_layer():
    """``algo.critic_action_layer=1`` (the BCQ/TD3 authors' DDPG critic): Q = W3 relu(W2 [relu(W1 s); a]),
    checked against that formula written out; 0 keeps the action at the input with the observation."""
    s, a = jax.random.normal(KEY, (5, OBS)), jax.random.uniform(KEY, (5, ACT), minval=-1)
    late = CriticEnsemble((8, 6), num_critics=2, action_layer=1)
    p = late.init(jax.random.PRNGKey(1), s, a)["params"]["VmapMLP_0"]
    assert p["Dense_0"]["kernel"].shape == (2, OBS, 8)
    assert p["Dense_1"]["kernel"].shape == (2, 8 + ACT, 6)
    q = late.apply({"params": {"VmapMLP_0": p}}, s, a)
    for i in range(2):
        layer = [(p[f"Dense_{j}"]["kernel"][i], p[f"Dense_{j}"]["bias"][i]) for j in range(3)]
        h = jax.nn.relu(s @ layer[0][0] + layer[0][1])
        h = jax.nn.relu(jnp.concatenate([h, a], -1) @ layer[1][0] + layer[1][1])
        np.testing.assert_allclose(q[:, i], (h @ layer[2][0] + layer[2][1])[:, 0], rtol=1e-5, atol=1e-6)
    early = CriticEnsemble((8, 6), num_critics=2).init(jax.random.PRNGKey(1), s, a)["params"]["VmapMLP_0"]
    assert early["Dense_0"]["kernel"].shape == (2, OBS + ACT, 8)
    # The ddpg-bcq preset uses it; a layer the critic does not have is refused.
    bcq = config.resolve("point", "ddpg-bcq", sets=sets_for("ddpg-bcq", ("algo.hidden_sizes=[16,16]",)))
    assert bcq.algo.critic_action_layer == 1
    ls = algos.make(bcq.algo, SPACE).init(jax.random.PRNGKey(0), jnp.zeros(OBS), jnp.zeros(ACT))
    first = jax.tree.leaves(ls.critic["params"]["VmapMLP_0"]["Dense_0"])
    assert any(leaf.shape[-2:] == (OBS, bcq.algo.hidden_sizes[0]) for leaf in first)
    with pytest.raises(ValueError, match="late_layer=2: valid 0..1"):  # never a silently dropped action
        CriticEnsemble((8, 6), num_critics=2, action_layer=2).init(jax.random.PRNGKey(1), s, a)
    with pytest.raises(config.ConfigError, match="valid: 0..1"):
        config.resolve("point", "ddpg", sets=["algo.hidden_sizes=[16,16]", "algo.critic_action_layer=2"])


def test_sop_normalisation_cap_beta_is_the_authors_2019_variant():
    """algo.normalize_beta: mu <- mu / max(G / beta, 1) (the authors' 2019 code, beta = 1.2); the
    default 1 is the thesis' mu / max(G, 1), bit for bit."""
    thesis = config.resolve("point", "sop", sets=sets_for("sop")).algo
    assert thesis.normalize_beta == 1.0
    cfg = config.resolve("point", "sop", sets=sets_for("sop", ("algo.normalize_beta=1.2",))).algo
    _, _, ls, _ = _built("sop")
    obs = jax.random.normal(jax.random.PRNGKey(4), (256, OBS))
    actor = _scaled_actor("sop", ls, obs)
    mu = np.asarray(_net_out("sop", actor, obs), np.float64)
    g = np.mean(np.abs(mu), -1, keepdims=True)
    c, m = np.asarray(ASYM.center, np.float64), np.asarray(ASYM.half, np.float64)
    got = np.asarray(jax.jit(algos.make(cfg, ASYM).act)(ls._replace(actor=actor), obs))
    np.testing.assert_allclose(got, c + m * np.tanh(mu / np.maximum(g / 1.2, 1.0)), rtol=1e-5, atol=1e-5)
    old = np.asarray(jax.jit(algos.make(thesis, ASYM).act)(ls._replace(actor=actor), obs))
    np.testing.assert_allclose(old, c + m * np.tanh(_normalize_np(mu)), rtol=1e-5, atol=1e-5)
    assert np.all(np.abs(got - old).max(-1)[g[:, 0] > 1.05] > 1e-4)  # the cap changes those rows
    x = jnp.array([[3.0, -0.5], [0.2, 0.1]])
    np.testing.assert_array_equal(
        losses.normalize_output(x, 1.0), x / jnp.maximum(jnp.mean(jnp.abs(x), -1, keepdims=True), 1.0)
    )
