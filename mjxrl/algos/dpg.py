"""The deterministic-actor family: DDPG, TD3, TD3+, SOP, SOP_IG and SAC without entropy.

They differ only in a few knobs of ``DPGConfig`` (each algo's preset in ``configs/algo``):

- ``squash``: where the noise enters and how actions are bounded
  ``tanh``:     a = M tanh(mu + eps)                 (SOP, Alg. 1 line 5; SAC without entropy)
  ``tanh_net``: a = clip(M tanh(mu) + M eps)         (DDPG, TD3, TD3+: tanh is the last layer)
  ``none``:     a = clip(p + M eps), inverting grads  (SOP_IG, section 3.3.2, eq. 3.2)
- ``normalize_output``: SOP's mu <- mu / G if G = mean|mu| > 1 (section 3.3.1), before squashing
  (``normalize_beta``: mu <- mu / max(G / beta, 1), the authors' 2019 code's cap beta)
- ``target_policy`` / ``target_sigma`` / ``target_noise_clip``: the critic target's next action
- ``actor_loss_noise``: the actor maximises Q at the noisy action (SAC without entropy)
- ``policy_delay``, ``num_critics``, ``actor_q``: handled by the shared update

See docs/algorithms/<algo>.md for each algorithm's equations and settings.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from .. import losses
from ..networks import Actor
from ..schema import ConfigError, _f
from . import actor_critic
from ._action import ActionSpace
from .actor_critic import ActorCriticConfig, ActorSpec
from .base import Learner


@dataclass(frozen=True)
class DPGConfig(ActorCriticConfig):
    """The deterministic actor's knobs (presets: ddpg, td3, td3plus, sop, sop-ig, sac-noentropy)."""

    learner = "dpg"

    squash: str = _f(
        "tanh",
        "deterministic actors: 'tanh' = M tanh(mu + eps) (SOP); 'tanh_net' = clip(M tanh(mu) + M eps) "
        "(DDPG/TD3); 'none' = clip(p + M eps) with inverting gradients (SOP_IG)",
        choices=("tanh", "tanh_net", "none"),
    )
    explore_sigma: float = _f(
        0.29,
        "std of the exploration noise eps (pre-tanh units for squash=tanh, else times M)",
        minimum=0.0,
        vmappable=True,
    )
    target_sigma: float = _f(
        0.29, "std of the target-policy smoothing noise (0 = none)", minimum=0.0, vmappable=True
    )
    target_noise_clip: float = _f(
        float("inf"),
        "clip of the target smoothing noise (TD3: 0.5; inf = no clip)",
        minimum=0.0,
        vmappable=True,
        nonfinite=("inf",),
    )
    normalize_output: bool = _f(False, "SOP output normalisation: mu <- mu / G when G = mean|mu| > 1")
    normalize_beta: float = _f(
        1.0,
        "SOP normalisation cap beta: mu <- mu / max(G / beta, 1), G = mean|mu| (1 = the thesis, "
        "section 3.3.1; 1.2 with explore_sigma = target_sigma = 0.3 = the authors' 2019 code, "
        "docs/algorithms/sop.md)",
        minimum=1e-6,
    )
    inverting_gradients: bool = _f(False, "SOP_IG: bound the actor by inverting gradients (eq. 3.2)")
    actor_loss_noise: bool = _f(
        False, "actor loss on the noisy action M tanh(mu + eps) instead of M tanh(mu) (SAC without entropy)"
    )

    def check(self) -> None:
        super().check()
        if self.inverting_gradients and self.squash != "none":
            raise ConfigError("algo.inverting_gradients=true needs algo.squash='none' (SOP_IG has no tanh)")


@jax.custom_vjp
def _inverting_identity(p, low, high):
    return p


def _ig_fwd(p, low, high):
    return p, (p, low, high)


def _ig_bwd(res, g):
    p, low, high = res
    return losses.inverting_gradients(g, p, low, high), jnp.zeros_like(low), jnp.zeros_like(high)


_inverting_identity.defvjp(_ig_fwd, _ig_bwd)


def inverting_identity(p: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Identity in the forward pass; its backward pass applies inverting gradients (eq. 3.2) to dL/dp."""
    return _inverting_identity(p, jnp.broadcast_to(low, p.shape), jnp.broadcast_to(high, p.shape))


def make_spec(cfg: DPGConfig, space: ActionSpace) -> ActorSpec:
    """ActorSpec of a deterministic actor configured by ``cfg`` (see the module docstring)."""
    net = Actor(tuple(cfg.hidden_sizes), int(space.low.shape[0]), out_per_dim=1, weight_init=cfg.weight_init)

    def mu_of(params, obs):
        mu = net.apply(params, obs)
        return losses.normalize_output(mu, cfg.normalize_beta) if cfg.normalize_output else mu

    def noisy(mu, noise):
        """Action from the (normalised) network output ``mu`` plus pre-scaled noise ``noise``."""
        if cfg.squash == "tanh":
            return space.squash(mu + noise)
        if cfg.squash == "tanh_net":
            return space.clip(space.squash(mu) + space.half * noise)
        return space.clip(mu + space.half * noise)

    def explore(params, obs, key):
        raw = net.apply(params, obs)
        mu = losses.normalize_output(raw, cfg.normalize_beta) if cfg.normalize_output else raw
        noise = losses.gaussian_noise(key, mu.shape, cfg.explore_sigma)
        return noisy(mu, noise), raw

    def act(params, obs):
        return noisy(mu_of(params, obs), 0.0)

    def next_action(params, next_obs, key):
        mu = mu_of(params, next_obs)
        noise = losses.gaussian_noise(key, mu.shape, cfg.target_sigma, cfg.target_noise_clip)
        return jax.lax.stop_gradient(noisy(mu, noise)), None

    def actor_loss(params, q_fn, obs, key, alpha):
        del alpha
        mu = mu_of(params, obs)
        if cfg.actor_loss_noise:
            # SAC with temperature 0: the reparameterised noisy action, as SAC's actor loss uses.
            action = noisy(mu, losses.gaussian_noise(key, mu.shape, cfg.explore_sigma))
        elif cfg.squash == "none":
            # SOP_IG: no tanh and no clip; IG keeps p inside the bounds through its gradient.
            action = inverting_identity(mu, space.low, space.high) if cfg.inverting_gradients else mu
        else:
            action = space.squash(mu)
        return -jnp.mean(q_fn(action)), None

    return ActorSpec(
        init=lambda key, obs: net.init(key, obs),
        explore=explore,
        act=act,
        next_action=next_action,
        actor_loss=actor_loss,
        entropy=False,
    )


def make(cfg: DPGConfig, space: ActionSpace) -> actor_critic.Algorithm:
    """The deterministic-actor learner ``cfg`` describes."""
    return actor_critic.make(make_spec(cfg, space), cfg, int(space.low.shape[0]))


LEARNER = Learner(
    "dpg", DPGConfig, make, "deterministic actor (DDPG, TD3, TD3+, SOP, SOP_IG, SAC w/o entropy)"
)
