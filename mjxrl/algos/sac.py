"""SAC with adaptive temperature (Haarnoja et al. 2018b): a tanh-Gaussian actor.

Target: ``r + gamma d (min_i Q_i'(s', a') - alpha log pi(a'|s'))`` with a' ~ pi(.|s') from the
current actor; actor loss ``E[alpha log pi(a|s) - Q(s, a)]``; temperature loss with target
entropy -dim(A). See docs/algorithms/sac.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .. import losses, optim
from ..networks import Actor
from ..schema import _f
from . import actor_critic
from ._action import ActionSpace
from .actor_critic import ActorCriticConfig, ActorSpec
from .base import Learner

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # as in the SpinningUp code the thesis' SAC builds on


@dataclass(frozen=True)
class SACConfig(ActorCriticConfig):
    """SAC's actor and temperature on the shared update (presets: sac, aqe, redq, tqc, ...)."""

    learner = "sac"

    alpha_lr: float = _f(3e-4, "Adam learning rate of log(alpha) (SAC)", minimum=0.0, vmappable=True)
    init_alpha: float = _f(1.0, "SAC: initial temperature alpha", minimum=0.0, vmappable=True)
    target_entropy: float = _f(
        float("nan"), "SAC: entropy target (nan = -dim(A))", vmappable=True, nonfinite=("nan",)
    )


class Temperature(NamedTuple):
    """SAC's adaptive temperature (``LearnerState.extra``): log(alpha) and its Adam state."""

    log_alpha: Any  # scalar
    alpha_opt: Any


def make_spec(cfg: SACConfig, space: ActionSpace) -> ActorSpec:
    """ActorSpec of SAC's stochastic tanh-Gaussian policy, with its adaptive temperature
    (Haarnoja et al. 2018b, eq. 18; target entropy -dim(A) unless ``algo.target_entropy``)."""
    net = Actor(tuple(cfg.hidden_sizes), int(space.low.shape[0]), out_per_dim=2, weight_init=cfg.weight_init)

    def dist(params, obs):
        mu, log_std = net.apply(params, obs)
        return mu, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def sample(params, obs, key):
        mu, log_std = dist(params, obs)
        u = mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape)
        return space.squash(u), losses.tanh_gaussian_log_prob(u, mu, log_std), mu

    def explore(params, obs, key):
        action, _, mu = sample(params, obs, key)
        return action, mu

    def act(params, obs):
        return space.squash(dist(params, obs)[0])

    def next_action(params, next_obs, key):
        action, logp, _ = sample(params, next_obs, key)
        return jax.lax.stop_gradient(action), jax.lax.stop_gradient(logp)

    def actor_loss(params, q_fn, obs, key, alpha):
        action, logp, _ = sample(params, obs, key)
        return jnp.mean(alpha * logp - q_fn(action)), logp

    alpha_tx = optim.adam(cfg.alpha_lr)
    target_entropy = cfg.target_entropy  # nan = -dim(A); a jnp.where so that it may be swept (traced)
    target_entropy = jnp.where(jnp.isnan(target_entropy), -float(space.low.shape[0]), target_entropy)

    def init_extra() -> Temperature:
        log_alpha = jnp.asarray(jnp.log(cfg.init_alpha), jnp.float32)
        return Temperature(log_alpha, alpha_tx.init(log_alpha))

    def update_extra(t: Temperature, logp: jax.Array):
        a_loss, a_grad = jax.value_and_grad(losses.alpha_loss)(t.log_alpha, logp, target_entropy)
        t = Temperature(*optim.step(alpha_tx, t.log_alpha, t.alpha_opt, a_grad))
        return t, {"alpha_loss": a_loss, "entropy": -jnp.mean(logp)}

    return ActorSpec(
        init=lambda key, obs: net.init(key, obs),
        explore=explore,
        act=act,
        next_action=next_action,
        actor_loss=actor_loss,
        entropy=True,
        init_extra=init_extra,
        alpha=lambda t: jnp.exp(t.log_alpha),
        update_extra=update_extra,
        extra_metrics=("alpha_loss", "entropy"),
    )


def make(cfg: SACConfig, space: ActionSpace) -> actor_critic.Algorithm:
    """SAC's learner (its ensemble critic and reduction as ``cfg`` says)."""
    return actor_critic.make(make_spec(cfg, space), cfg, int(space.low.shape[0]))


LEARNER = Learner("sac", SACConfig, make, "tanh-Gaussian actor with adaptive temperature")
