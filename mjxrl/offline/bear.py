"""BEAR: Bootstrapping Error Accumulation Reduction (Kumar, Fu, Tucker & Levine 2019), a chapter-5 baseline.

"Stabilizing Off-Policy Q-Learning via Bootstrapping Error Reduction" (NeurIPS 2019,
arXiv:1906.00949), as the thesis runs it (section 5.3.2): the authors' code (``aviralkumar2907/BEAR``)
with version "0", the Laplacian kernel, ``use_ensemble_variance = False`` and the recommended
settings (``mmd_sigma = 10``, ``num_samples_match = 5``, ``lagrange_thresh = 10``, ``mode = auto``).
Per update, in the authors' order:

1. the behaviour VAE (BCQ's, imported from ``bcq``) takes one ELBO step;
2. the critic ensemble regresses onto ``r + gamma d max_i [0.75 min_j Q'_j + 0.25 max_j Q'_j](s', a_i)``
   over 10 actions a_i of the TARGET actor;
3. the tanh-Gaussian actor minimises ``-min_j mean_i Q_j(s, a_i) + alpha MMD(VAE, pi)`` with alpha =
   exp(log_lagrange); during the warm start only ``alpha MMD``;
4. log_lagrange ascends ``alpha (MMD - eps)`` (dual gradient step) and is clipped to [-5, 10];
5. critic and actor targets move by Polyak averaging.

Evaluation: the argmax-Q_1 of 10 actions sampled from the actor (the authors' ``select_action``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .. import losses, optim
from ..config import _f
from ..losses import argmax_action, mmd, soft_clipped_target
from ..networks import Actor
from ..types import Transition
from .base import Dataset, OfflineAlgorithm, OfflineSpec
from .bc import uniform_indices
from .bcq import (
    MAX_ACTION,
    VAEActorCritic,
    VAECriticConfig,
    init_learner,
    learner_update,
    make_learner,
    repeat_obs,
)


@dataclass(frozen=True)
class BEARConfig(VAECriticConfig):
    """BEAR hyper-parameters: the authors' recommended settings, thesis section 5.3.2's version "0"."""

    actor_hidden_sizes: tuple = _f((400, 300), "hidden units of the tanh-Gaussian actor")
    policy_q: str = _f(
        "min",
        "ensemble reduction in the actor loss: the authors' version 0 (min), 1 (max) or 2 (mean)",
        choices=("min", "max", "mean"),
    )
    num_mmd_samples: int = _f(5, "actions per state from the VAE and from the actor for the MMD", minimum=1)
    mmd_kernel: str = _f(
        "laplacian", "MMD kernel: exp(-|x-y|_1 / 2s) or exp(-|x-y|^2 / 2s)", choices=("laplacian", "gaussian")
    )
    mmd_sigma: float = _f(
        10.0, "kernel bandwidth s (authors' recommendation for the Laplacian: 10)", minimum=0.0
    )
    actor_noise_clip: float = _f(
        0.5, "actor samples for the MMD/Q term use N(0, 1) noise clipped to this (authors: 0.5)", minimum=0.0
    )
    lagrange_mode: str = _f(
        "auto",
        "auto: learn the MMD multiplier by dual gradient ascent; fixed: use fixed_mmd_coef",
        choices=("auto", "fixed"),
    )
    fixed_mmd_coef: float = _f(
        100.0, "MMD coefficient when lagrange_mode = fixed (authors: 100)", minimum=0.0
    )
    mmd_threshold: float = _f(0.05, "MMD constraint epsilon of the Lagrange step (authors: 0.05)")
    lagrange_lr: float = _f(1e-3, "Adam learning rate of log_lagrange", minimum=0.0)
    log_lagrange_init: float = _f(
        math.nan,
        "initial log_lagrange (nan = a N(0, 1) draw per seed, as the authors' torch.randn)",
        nonfinite=("nan",),
    )
    log_lagrange_min: float = _f(-5.0, "lower clip of log_lagrange after each step (authors: -5)")
    log_lagrange_max: float = _f(10.0, "upper clip of log_lagrange (authors' lagrange_thresh: 10)")
    warmstart_steps: int = _f(
        100_000,
        "first updates in which the actor minimises only the MMD term (authors: 20 of their 'epochs' "
        "of eval_freq updates; eval_freq = 5000 = the thesis' 0.5-epoch evaluation interval)",
        minimum=0,
    )


def tanh_gaussian_samples(
    actor_net: Actor, params: Any, obs: jax.Array, noise: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Reparameterised actions of the tanh-Gaussian actor (authors' ``RegularActor``).

    obs [..., O], noise [..., n, A] (N(0, 1), clipped or not by the caller) -> (action
    ``MAX_ACTION * tanh(u)`` [..., n, A], raw u = mu + std * noise [..., n, A], std [..., A]).
    The log-std is not clamped, as in the authors' code.
    """
    mu, log_std = actor_net.apply(params, obs)
    std = jnp.exp(log_std)
    raw = mu[..., None, :] + std[..., None, :] * noise
    return MAX_ACTION * jnp.tanh(raw), raw, std


def reduce_ensemble(q: jax.Array, how: str) -> jax.Array:
    """The authors' ``version``: q [..., N] -> [...] by min ("0"), max ("1") or mean ("2")."""
    return jnp.max(q, axis=-1) if how == "max" else losses.reduce_q(q, how)


class BEARState(NamedTuple):
    """One seed's BEAR learner: BCQ's VAE/actor/critic state plus the MMD multiplier (leaves unbatched)."""

    ac: VAEActorCritic  # actor: the tanh-Gaussian policy, (mu, log_std) heads
    log_lagrange: jax.Array  # scalar float32, log of the MMD multiplier alpha
    lagrange_opt: Any


def make(cfg: BEARConfig, obs_size: int, action_size: int) -> OfflineAlgorithm:
    """BEAR as an OfflineAlgorithm over ``BEARState``."""
    del obs_size  # shapes come from the dataset at init
    learner = make_learner(cfg, action_size)
    vae, critic_net = learner.vae, learner.critic_net
    actor_net = Actor(tuple(cfg.actor_hidden_sizes), action_size, out_per_dim=2, weight_init=cfg.weight_init)
    lagrange_tx = optim.adam(cfg.lagrange_lr)
    auto = cfg.lagrange_mode == "auto"

    def init(key: jax.Array, dataset: Dataset) -> BEARState:
        key_ac, key_lagrange = jax.random.split(key)
        ac = init_learner(learner, lambda k, obs, action: actor_net.init(k, obs), key_ac, dataset)
        if math.isnan(cfg.log_lagrange_init):
            log_lagrange = jax.random.normal(key_lagrange, ())
        else:
            log_lagrange = jnp.asarray(cfg.log_lagrange_init, jnp.float32)
        return BEARState(ac, log_lagrange, lagrange_tx.init(log_lagrange))

    def critic_target(ac: VAEActorCritic, vae_params: Any, batch: Transition, key: jax.Array) -> jax.Array:
        """y [B]: soft clipped double Q over n actions of the target actor at s' (BEAR Alg. 1)."""
        del vae_params  # BEAR's target actions come from the target actor, not the VAE
        n = cfg.num_target_actions
        noise = jax.random.normal(key, (*batch.reward.shape, n, action_size))  # unclipped, as authors
        next_action, _, _ = tanh_gaussian_samples(actor_net, ac.actor_target, batch.next_obs, noise)
        q_next = critic_net.apply(ac.critic_target, repeat_obs(batch.next_obs, n), next_action)
        v_next = soft_clipped_target(q_next, cfg.soft_clip_lambda)  # [B]
        return losses.td_target(batch.reward, batch.discount, v_next, cfg.gamma)

    def actor_step(alpha: jax.Array, q_weight: jax.Array, ac: VAEActorCritic, vae_params, critic, obs, key):
        """Constrained policy improvement (BEAR Alg. 1 / sec. 5) with MMD multiplier ``alpha``.

        loss = mean_B(-q_weight * reduce_j mean_i Q_j(s, a_i) + alpha * MMD(VAE raw, actor raw)), where
        q_weight is 0 during the warm start. The MMD is on pre-tanh actions, as the authors ("to prevent
        gradient dying out due to saturation"). aux = (MMD [B], Q-hat [B]) without gradient.
        """
        n = cfg.num_mmd_samples
        key_vae, key_noise = jax.random.split(key)
        _, vae_raw = vae.sample(vae_params, obs, key_vae, n)  # [B, n, A]
        vae_raw = jax.lax.stop_gradient(vae_raw)
        noise = jnp.clip(
            jax.random.normal(key_noise, (*obs.shape[:-1], n, action_size)),
            -cfg.actor_noise_clip,
            cfg.actor_noise_clip,
        )

        def loss_fn(actor):
            action, raw, std = tanh_gaussian_samples(actor_net, actor, obs, noise)
            mmd_b = mmd(vae_raw, raw, cfg.mmd_sigma, cfg.mmd_kernel)  # [B]
            q = critic_net.apply(critic, repeat_obs(obs, n), action)  # [B, n, N]
            q_pi = reduce_ensemble(jnp.mean(q, axis=-2), cfg.policy_q)  # [B]
            return jnp.mean(-q_weight * q_pi + alpha * mmd_b), (mmd_b, q_pi, std)

        (loss, (mmd_b, q_pi, std)), grads = jax.value_and_grad(loss_fn, has_aux=True)(ac.actor)
        actor, actor_opt = optim.step(learner.actor_tx, ac.actor, ac.actor_opt, grads)
        metrics = {
            "actor_loss": loss,
            "mmd": jnp.mean(mmd_b),
            "q_pi": jnp.mean(q_pi),
            "actor_std": jnp.mean(std),
        }
        return actor, actor_opt, metrics, jax.lax.stop_gradient((mmd_b, q_pi))

    def lagrange_step(state: BEARState, mmd_b: jax.Array, q_pi: jax.Array):
        """Dual ascent on alpha = exp(log_lagrange): minimise -mean(-Q + alpha (MMD - eps)), then clip.

        mmd_b, q_pi: [B] from the actor step (before its update, as the authors' shared graph).
        """

        def neg_lagrangian(log_lagrange):
            return -jnp.mean(-q_pi + jnp.exp(log_lagrange) * (mmd_b - cfg.mmd_threshold))

        loss, grad = jax.value_and_grad(neg_lagrangian)(state.log_lagrange)
        log_lagrange, lagrange_opt = optim.step(lagrange_tx, state.log_lagrange, state.lagrange_opt, grad)
        log_lagrange = jnp.clip(log_lagrange, cfg.log_lagrange_min, cfg.log_lagrange_max)
        return state._replace(log_lagrange=log_lagrange, lagrange_opt=lagrange_opt), loss

    def mmd_coef(state: BEARState) -> jax.Array:
        return jnp.exp(state.log_lagrange) if auto else jnp.asarray(cfg.fixed_mmd_coef, jnp.float32)

    def update(state: BEARState, dataset: Dataset, indices: jax.Array, key: jax.Array, step: jax.Array):
        """One BEAR iteration on rows ``indices: [B]``; ``step`` (unbatched int32) drives the warm start."""
        warm = jnp.asarray(step < cfg.warmstart_steps, jnp.float32)
        policy_step = functools.partial(actor_step, mmd_coef(state), 1.0 - warm)
        ac, metrics, (mmd_b, q_pi) = learner_update(
            learner, critic_target, policy_step, state.ac, dataset, indices, key
        )
        state, lagrange_loss = lagrange_step(state, mmd_b, q_pi) if auto else (state, jnp.zeros(()))
        state = state._replace(ac=ac)
        return state, {
            **metrics,
            "lagrange": mmd_coef(state),
            "lagrange_loss": lagrange_loss,
            "warmstart": warm,
        }

    def act(state: BEARState, obs: jax.Array) -> jax.Array:
        """obs [..., O] -> argmax-Q_1 of n actor samples [..., A] (the authors' ``select_action``).

        The n noise vectors are one fixed N(0, 1) draw (``cfg.eval_seed``) shared by every state, so
        the policy is a deterministic function of the observation.
        """
        n = cfg.num_eval_actions
        noise = jax.random.normal(jax.random.PRNGKey(cfg.eval_seed), (n, action_size))
        noise = jnp.broadcast_to(noise, (*obs.shape[:-1], n, action_size))
        candidates, _, _ = tanh_gaussian_samples(actor_net, state.ac.actor, obs, noise)
        q1 = losses.reduce_q(critic_net.apply(state.ac.critic, repeat_obs(obs, n), candidates), "first")
        return argmax_action(q1, candidates)

    def sample_indices(state: BEARState, key: jax.Array, batch_size: int) -> jax.Array:
        return uniform_indices(key, state.ac.num_rows, batch_size)

    return OfflineAlgorithm(init, update, act, sample_indices)


BEAR = OfflineSpec(BEARConfig, make)
