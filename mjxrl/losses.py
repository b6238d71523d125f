"""Pure math of the off-policy learners: targets, losses, normalisation, gradient transforms.

Equation numbers refer to shared/reference/thesis.txt (the spec) unless another paper is named.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_LOG2 = 0.6931471805599453


def bellman_target(
    reward: jax.Array, discount: jax.Array, q_next: jax.Array, gamma: float, entropy: jax.Array | float = 0.0
) -> jax.Array:
    """Clipped double-Q target (eq. 2.10/2.11; Alg. 1 line 8): ``r + gamma d (min_i Q_i' - entropy)``.

    reward, discount: [B]; q_next: [B, N] target-critic estimates at (s', a'); entropy: [B] or scalar
    (``alpha * log pi(a'|s')`` for SAC, 0 otherwise). Returns y: [B], without gradient.
    """
    return td_target(reward, discount, jnp.min(q_next, axis=-1), gamma, entropy)


def td_target(
    reward: jax.Array, discount: jax.Array, v_next: jax.Array, gamma: float, entropy: jax.Array | float = 0.0
) -> jax.Array:
    """``r + gamma d (v_next - entropy)`` without gradient, for v_next [B] or target atoms [B, A].

    reward, discount, entropy: [B] (or scalars); they broadcast over the atoms of a [B, A] v_next.
    """
    if v_next.ndim == 2:
        reward, discount = reward[:, None], discount[:, None]
        entropy = entropy[:, None] if jnp.ndim(entropy) == 1 else entropy
    return jax.lax.stop_gradient(reward + gamma * discount * (v_next - entropy))


def keep_lowest_mean(q: jax.Array, keep: jax.Array | float) -> jax.Array:
    """AQE's target reduction (Alg. 3 lines 9-10): mean of the ``keep`` lowest of q: [B, M] -> [B].

    ``keep`` may be a traced (vmapped) value: it enters only through a mask over the sorted
    estimates, so the program's shapes do not depend on it.
    """
    sorted_q = jnp.sort(q, axis=-1)
    mask = (jnp.arange(q.shape[-1]) < keep).astype(q.dtype)
    return jnp.sum(sorted_q * mask, axis=-1) / jnp.sum(mask)


def normalised_q_bias(
    q: jax.Array, reward: jax.Array, entropy: jax.Array, alive: jax.Array, gamma: float, cutoff: int
) -> tuple[jax.Array, jax.Array]:
    """Mean and (population) std of the REDQ code's normalised Q bias over evaluation episodes.

    Time-major [T, B] arrays of B episodes: ``q`` the learner's estimate at the visited (s_t, a_t),
    ``reward`` r_t, ``entropy`` alpha log pi(a_t|s_t) (0 for deterministic policies), ``alive``
    whether step t belongs to the episode (a prefix of each column). The discounted return with
    entropy ``G_t = r_t + gamma (G_{t+1} - entropy_{t+1})`` ends without bootstrap at the episode's
    last step; the bias at t is ``(q_t - G_t) / max(|G_t|, 10)``, over the steps t < ``cutoff``.
    """
    entropy = jnp.where(alive, entropy, 0.0)
    reward = jnp.where(alive, reward, 0.0)

    def back(carry, x):
        g_next, entropy_next = carry
        r, ent = x
        g = r + gamma * (g_next - entropy_next)
        return (g, ent), g

    zeros = jnp.zeros(reward.shape[1], reward.dtype)
    _, mc = jax.lax.scan(back, (zeros, zeros), (reward, entropy), reverse=True)
    used = alive & (jnp.arange(reward.shape[0]) < cutoff)[:, None]
    count = jnp.maximum(jnp.sum(used), 1)
    # where, not a 0/1 weight: past an episode's end q may be anything, nan included
    bias = jnp.where(used, (q - mc) / jnp.maximum(jnp.abs(mc), 10.0), 0.0)
    mean = jnp.sum(bias) / count
    return mean, jnp.sqrt(jnp.sum(jnp.where(used, jnp.square(bias - mean), 0.0)) / count)


def median(q: jax.Array) -> jax.Array:
    """Median over the last axis of q: [B, M] (mean of the two middle values for even M)."""
    return jnp.median(q, axis=-1)


def remove_min_max_mean(q: jax.Array) -> jax.Array:
    """Mean of q: [B, M] without its single lowest and highest value (AQE's RemoveMinMax variant)."""
    sorted_q = jnp.sort(q, axis=-1)
    return jnp.mean(sorted_q[..., 1:-1], axis=-1)


def random_subset_mask(key: jax.Array, num_members: int, subset: int) -> jax.Array:
    """A bool mask of exactly ``subset`` of ``num_members`` members, uniformly at random (REDQ's M of N)."""
    ranks = jnp.argsort(jax.random.uniform(key, (num_members,)))
    return ranks < subset


def subset_min(q: jax.Array, member_mask: jax.Array, heads: int) -> jax.Array:
    """REDQ's target reduction: min over the heads of the members in ``member_mask`` of q: [B, N*h]."""
    mask = jnp.repeat(member_mask, heads)
    return jnp.min(jnp.where(mask, q, jnp.inf), axis=-1)


def quantile_huber_loss(
    quantiles: jax.Array, target: jax.Array, weights: jax.Array | None = None, kappa: float = 1.0
) -> tuple[jax.Array, jax.Array]:
    """TQC's critic loss (Kuznetsov et al. 2020, eq. 10): quantile Huber over all critics' atoms.

    quantiles: [B, N, A] online atoms of N critics at tau_m = (2m + 1) / (2A); target: [B, T] the
    kept target atoms (no gradient). Per critic: mean over target atoms and the batch, sum over its
    A quantiles; summed over critics. Returns (loss, td_abs [B]) with td_abs = |mean target - mean atom|.
    """
    num_atoms = quantiles.shape[-1]
    tau = (jnp.arange(num_atoms) + 0.5) / num_atoms  # [A]
    u = target[:, None, None, :] - quantiles[..., None]  # [B, N, A, T]
    abs_u = jnp.abs(u)
    huber = jnp.where(abs_u <= kappa, 0.5 * jnp.square(u), kappa * (abs_u - 0.5 * kappa))
    rho = jnp.abs(tau[None, None, :, None] - (u < 0).astype(u.dtype)) * huber / kappa
    per_sample = jnp.sum(jnp.mean(rho, axis=-1), axis=(-2, -1))  # sum over N and A, mean over T
    w = jnp.ones(per_sample.shape) if weights is None else weights
    td_abs = jnp.abs(jnp.mean(target, axis=-1) - jnp.mean(quantiles, axis=(-2, -1)))
    return jnp.mean(w * per_sample), jax.lax.stop_gradient(td_abs)


def critic_loss(q: jax.Array, y: jax.Array, weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Sum over critics of each critic's (importance-weighted) mean squared TD error (Alg. 1 line 9).

    q: [B, N] online estimates at (s, a); y: [B] targets; weights: [B] or None.
    Returns (loss scalar, td_abs [B]) where td_abs is eq. 3.3's mean |y - Q_l| over the N critics.
    """
    err = q - y[:, None]
    w = jnp.ones_like(y) if weights is None else weights
    loss = jnp.sum(jnp.mean(w[:, None] * jnp.square(err), axis=0))
    return loss, jax.lax.stop_gradient(jnp.mean(jnp.abs(err), axis=-1))


def reduce_q(q: jax.Array, how: str) -> jax.Array:
    """Reduce critic estimates q: [B, N] -> [B] for the actor loss: first | min | mean."""
    if how == "first":
        return q[..., 0]
    if how == "min":
        return jnp.min(q, axis=-1)
    if how == "mean":
        return jnp.mean(q, axis=-1)
    raise ValueError(f"unknown critic reduction {how!r}; valid: first, min, mean")


def normalize_output(mu: jax.Array, beta: float = 1.0) -> jax.Array:
    """SOP output normalisation (section 3.3.1): G = mean_k |mu_k|; mu <- mu / G if G > 1.

    mu: [..., K]. The mean is over the action dimensions only. ``beta`` caps the mean magnitude at
    beta instead of 1: mu <- mu / max(G / beta, 1), the authors' 2019 code (SOP_core_auto.py:
    ``Gs = mean|mu| / beta``, ``mod1``: ``mu / where(Gs >= 1, Gs, 1)``). beta = 1 is the thesis, and
    exactly the same numbers (G / 1.0 == G).
    """
    g = jnp.mean(jnp.abs(mu), axis=-1, keepdims=True)
    if beta != 1.0:
        g = g / beta
    return mu / jnp.maximum(g, 1.0)


def inverting_gradients(grad_p: jax.Array, p: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Inverting gradients (eq. 3.2, Hausknecht & Stone 2015) applied to dLoss/dp.

    grad_p: [..., K] gradient of the loss being MINIMISED w.r.t. the actor output p: [..., K].
    "Suggests increasing p" means -grad_p > 0. Then the step is scaled by (p_max - p) / (p_max - p_min),
    otherwise by (p - p_min) / (p_max - p_min); outside the bounds the factor is negative (inverted).
    """
    width = high - low
    scale = jnp.where(grad_p < 0, (high - p) / width, (p - low) / width)
    return grad_p * scale


def tanh_gaussian_log_prob(u: jax.Array, mu: jax.Array, log_std: jax.Array) -> jax.Array:
    """log pi(tanh(u)) for u ~ N(mu, exp(log_std)^2), summed over the last axis (SAC, Haarnoja 2018 app. C).

    Uses the numerically stable log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)). The constant
    -sum log M of the action scaling is omitted, as in the thesis authors' code (docs/algorithms/sac.md).
    """
    std = jnp.exp(log_std)
    gauss = -0.5 * jnp.square((u - mu) / std) - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    correction = 2.0 * (_LOG2 - u - jax.nn.softplus(-2.0 * u))
    return jnp.sum(gauss - correction, axis=-1)


def alpha_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float) -> jax.Array:
    """SAC temperature loss (Haarnoja et al. 2018b, eq. 18): -E[log_alpha (log pi + H_target)].

    log_prob: [B] log-probabilities of fresh actions (no gradient flows into them).
    """
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


def gaussian_noise(
    key: jax.Array, shape: tuple, sigma: float | jax.Array, clip: float = jnp.inf
) -> jax.Array:
    """sigma * N(0, 1), clipped to [-clip, clip] (TD3's target policy smoothing, eq. 2.11)."""
    return jnp.clip(sigma * jax.random.normal(key, shape), -clip, clip)


def polyak(target, online, tau: float):
    """Target-network update ``target <- (1 - tau) target + tau online`` (Alg. 1 line 11, rho = 1 - tau)."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def soft_clipped_target(q_next: jax.Array, lmbda: float | jax.Array) -> jax.Array:
    """BCQ's soft clipped double-Q value of s' (Fujimoto et al. 2019 sec. 4, Alg. 1; BEAR Alg. 1 too).

    q_next: [B, n, N] target-critic estimates at n sampled next actions. Per action the ensemble
    reduces to ``lmbda * min_j Q'_j + (1 - lmbda) * max_j Q'_j``; the value is the max over the n
    actions. Returns [B] (no gradient: compose with ``td_target``).
    """
    mixed = lmbda * jnp.min(q_next, axis=-1) + (1.0 - lmbda) * jnp.max(q_next, axis=-1)  # [B, n]
    return jax.lax.stop_gradient(jnp.max(mixed, axis=-1))


def argmax_action(q: jax.Array, actions: jax.Array) -> jax.Array:
    """The candidate with the highest value: q [..., n], actions [..., n, A] -> [..., A]."""
    best = jnp.argmax(q, axis=-1)[..., None, None]
    return jnp.take_along_axis(actions, best, axis=-2)[..., 0, :]


#: MMD^2 is floored by this before the square root, as BEAR's authors' code (finite gradient at 0).
MMD_EPS = 1e-6


def mmd(x: jax.Array, y: jax.Array, sigma: float, kernel: str = "laplacian") -> jax.Array:
    """Sampled MMD of two sample sets per row (BEAR, Kumar et al. 2019 sec. 5; authors' ``mmd_loss_*``).

    x: [..., n, A], y: [..., m, A] -> [...]:
    ``sqrt(mean k(x, x') + mean k(y, y') - 2 mean k(x, y) + 1e-6)`` (V-statistics: the diagonal
    terms stay in), with ``k = exp(-|x - y|_1 / (2 sigma))`` (laplacian) or ``exp(-|x - y|_2^2 /
    (2 sigma))`` (gaussian, the authors' form: sigma, not sigma^2).
    """

    def mean_kernel(a: jax.Array, b: jax.Array) -> jax.Array:
        diff = a[..., :, None, :] - b[..., None, :, :]  # [..., n, m, A]
        dist = jnp.sum(jnp.abs(diff), -1) if kernel == "laplacian" else jnp.sum(jnp.square(diff), -1)
        return jnp.mean(jnp.exp(-dist / (2.0 * sigma)), axis=(-2, -1))

    return jnp.sqrt(mean_kernel(x, x) + mean_kernel(y, y) - 2.0 * mean_kernel(x, y) + MMD_EPS)
