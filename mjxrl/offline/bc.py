"""Behaviour cloning (BC) and MARWIL, and the imitation step BAIL shares with them.

- ``imitation_loss``: the one (weighted) behaviour-cloning loss of this package: BAIL's policy phase
  (Algorithm 5, last line: ``sum_U (pi(s) - a)^2``), plain BC (weights 1) and MARWIL (weights
  ``exp(beta A / c)``) all call it.
- ``BC``: MSE to the dataset's actions over uniformly drawn mini-batches (thesis 5.3, the BC column).
- ``MARWIL``: exponentially advantage-weighted imitation (Wang et al. 2018, "Exponentially Weighted
  Imitation Learning for Batched Historical Data", NeurIPS): ``max E[exp(beta A(s,a) / c) log pi(a|s)]``
  with ``A = G - V(s)``, G the (eq. 5.17-augmented, thesis 5.3.4) Monte-Carlo return, V a learned
  value baseline, and c the square root of a moving average of ``A^2``.

Policies are deterministic ``tanh(mu(s))`` networks (400x300 ReLU, thesis 5.3.4); see docs/algorithms/bc.md.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from .. import optim
from ..config import _f
from ..networks import MLP, Actor
from .base import Dataset, OfflineAlgorithm, OfflineSpec
from .returns import ReturnsConfig, mc_returns

WEIGHT_INITS = ("torch_default", "xavier_uniform")


class NetState(NamedTuple):
    """Parameters of one network and its optimiser state."""

    params: Any
    opt: Any


class Trainable(NamedTuple):
    """A network and its optimiser (static pieces; the state is a ``NetState``)."""

    module: nn.Module
    tx: optax.GradientTransformation

    def init(self, key: jax.Array, example: jax.Array) -> NetState:
        params = self.module.init(key, example)
        return NetState(params, self.tx.init(params))

    def apply(self, params: Any, x: jax.Array) -> jax.Array:
        return self.module.apply(params, x)

    def step(self, state: NetState, loss_fn: Callable[[Any], jax.Array]) -> tuple[NetState, jax.Array]:
        """One gradient step on ``loss_fn(params) -> scalar``; returns (new state, loss)."""
        loss, grads = jax.value_and_grad(loss_fn)(state.params)
        return NetState(*optim.step(self.tx, state.params, state.opt, grads)), loss


def policy_net(hidden_sizes: Sequence[int], action_size: int, lr: float, weight_decay: float, init: str):
    """The deterministic imitation policy (pre-tanh outputs; ``policy_action`` squashes); ``weight_decay``
    is PyTorch Adam's coupled L2 (``optim.adam``)."""
    return Trainable(Actor(tuple(hidden_sizes), action_size, 1, init), optim.adam(lr, weight_decay))


def value_net(hidden_sizes: Sequence[int], lr: float, weight_decay: float, init: str) -> Trainable:
    """A state-value network V(s) -> [..., 1] (BAIL's upper envelope, MARWIL's baseline)."""
    return Trainable(MLP(tuple(hidden_sizes), 1, init), optim.adam(lr, weight_decay))


def policy_action(policy: Trainable, params: Any, obs: jax.Array) -> jax.Array:
    """``tanh(mu(s))``: actions in [-1, 1] for obs [..., obs_dim]."""
    return jnp.tanh(policy.apply(params, obs))


def imitation_loss(
    policy: Trainable, params: Any, obs: jax.Array, action: jax.Array, weights: jax.Array | None = None
) -> jax.Array:
    """Weighted behaviour-cloning loss ``sum_b w_b |pi(s_b) - a_b|^2 / (A sum_b w_b)`` (Alg. 5, last line).

    obs: [B, obs_dim]; action: [B, A] dataset actions in [-1, 1]; weights: [B] >= 0 or None (all 1,
    plain MSE). BAIL passes its selection mask, MARWIL ``exp(beta A / c)``. Self-normalised by the
    weights' sum, so a mask averages over the selected rows only.
    """
    err = jnp.mean(jnp.square(policy_action(policy, params, obs) - action), axis=-1)  # [B]
    if weights is None:
        return jnp.mean(err)
    w = jax.lax.stop_gradient(weights)
    return jnp.sum(w * err) / jnp.maximum(jnp.sum(w), 1e-12)


def imitation_step(
    policy: Trainable,
    state: NetState,
    obs: jax.Array,
    action: jax.Array,
    weights: jax.Array | None = None,
) -> tuple[NetState, jax.Array]:
    """One Adam step of ``imitation_loss``; returns (policy state, loss)."""
    return policy.step(state, lambda p: imitation_loss(policy, p, obs, action, weights))


def uniform_indices(key: jax.Array, size: int | jax.Array, batch_size: int) -> jax.Array:
    """[B] int32 rows drawn uniformly (with replacement) from the first ``size`` rows."""
    return jax.random.randint(key, (batch_size,), 0, size, dtype=jnp.int32)


def apply_in_blocks(fn: Callable[[jax.Array], jax.Array], x: jax.Array, block: int = 16384) -> jax.Array:
    """``fn`` (rows [N, ...] -> [N, ...]) over x: [D, ...] in blocks of ``block`` rows (``lax.map``).

    Bounds the memory of whole-dataset passes (D = 1e6); x is zero-padded to whole blocks.
    """
    rows = x.shape[0]
    if rows <= block:
        return fn(x)
    blocks = -(-rows // block)
    padded = jnp.concatenate([x, jnp.zeros((blocks * block - rows, *x.shape[1:]), x.dtype)])
    out = jax.lax.map(fn, padded.reshape(blocks, block, *x.shape[1:]))
    return out.reshape(blocks * block, *out.shape[2:])[:rows]


@dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning (thesis 5.3: same policy network and learning rate as BAIL)."""

    hidden_sizes: tuple = _f((400, 300), "policy hidden units per layer (thesis 5.3.4: 400x300)")
    lr: float = _f(1e-3, "Adam learning rate of the policy (thesis 5.3.4)", minimum=0.0)
    weight_decay: float = _f(0.0, "policy L2 weight decay (PyTorch Adam style)", minimum=0.0)
    batch_size: int = _f(1000, "mini-batch size (BAIL authors' code)", minimum=1)
    weight_init: str = _f("torch_default", "dense-layer weight init", choices=WEIGHT_INITS)


class BCState(NamedTuple):
    policy: NetState
    rows: jax.Array  # scalar int32: dataset size D (mini-batches are uniform over it)


def make_bc(cfg: BCConfig, obs_size: int, action_size: int) -> OfflineAlgorithm:
    """BC: MSE between ``tanh(mu(s))`` and the dataset action, mini-batches uniform over the data."""
    policy = policy_net(cfg.hidden_sizes, action_size, cfg.lr, cfg.weight_decay, cfg.weight_init)

    def init(key: jax.Array, dataset: Dataset) -> BCState:
        return BCState(policy.init(key, jnp.zeros((1, obs_size))), jnp.int32(dataset.size))

    def update(state: BCState, dataset: Dataset, indices: jax.Array, key: jax.Array, step: jax.Array):
        pol, loss = imitation_step(policy, state.policy, dataset.obs[indices], dataset.action[indices])
        return state._replace(policy=pol), {"policy_loss": loss}

    def act(state: BCState, obs: jax.Array) -> jax.Array:
        return policy_action(policy, state.policy.params, obs)

    def sample_indices(state: BCState, key: jax.Array, batch_size: int) -> jax.Array:
        return uniform_indices(key, state.rows, batch_size)

    return OfflineAlgorithm(init, update, act, sample_indices)


@dataclass(frozen=True)
class MARWILConfig(ReturnsConfig):
    """MARWIL (Wang et al. 2018) with BAIL's network sizes and returns (thesis 5.3.4)."""

    hidden_sizes: tuple = _f((400, 300), "policy hidden units per layer (thesis 5.3.4: 400x300)")
    value_hidden_sizes: tuple = _f((128, 128), "value-baseline hidden units (BAIL's envelope size)")
    lr: float = _f(1e-3, "Adam learning rate of the policy (thesis 5.3.4)", minimum=0.0)
    value_lr: float = _f(1e-3, "Adam learning rate of the value baseline", minimum=0.0)
    beta: float = _f(1.0, "inverse temperature of exp(beta A / c); 0 = BC (RLlib's MARWIL: 1)", minimum=0.0)
    adv_norm_start: float = _f(100.0, "initial moving average of A^2 (c^2; RLlib's MARWIL: 100)", minimum=0.0)
    adv_norm_rate: float = _f(
        1e-8, "update rate of the moving average of A^2 per mini-batch (RLlib's MARWIL: 1e-8)", minimum=0.0
    )
    vf_coeff: float = _f(1.0, "weight of the value loss 0.5 (G - V)^2 (RLlib: 1)", minimum=0.0)
    batch_size: int = _f(1000, "mini-batch size (BAIL authors' code)", minimum=1)
    weight_init: str = _f("torch_default", "dense-layer weight init", choices=WEIGHT_INITS)


class MARWILState(NamedTuple):
    policy: NetState
    value: NetState
    returns: jax.Array  # [D] float32 MC returns (eq. 5.17-augmented by default)
    adv_sq_avg: jax.Array  # scalar: moving average of A^2 (c^2)


def marwil_weights(advantage: jax.Array, adv_sq_avg: jax.Array, beta: float) -> jax.Array:
    """MARWIL's imitation weights ``exp(beta A / c)``, c = sqrt(moving average of A^2); [B] -> [B].

    Computed as ``exp(beta A / c - max_b(beta A / c))``: the batch maximum cancels in the
    self-normalised ``imitation_loss`` and keeps the exponent <= 0 (no float overflow).
    """
    z = beta * advantage / (jnp.sqrt(adv_sq_avg) + 1e-8)
    return jnp.exp(z - jnp.max(z))


def make_marwil(cfg: MARWILConfig, obs_size: int, action_size: int) -> OfflineAlgorithm:
    """MARWIL: value baseline on MC returns + exponentially advantage-weighted imitation, each update."""
    policy = policy_net(cfg.hidden_sizes, action_size, cfg.lr, 0.0, cfg.weight_init)
    value = value_net(cfg.value_hidden_sizes, cfg.value_lr, 0.0, cfg.weight_init)

    def init(key: jax.Array, dataset: Dataset) -> MARWILState:
        key_pi, key_v = jax.random.split(key)
        example = jnp.zeros((1, obs_size))
        returns = mc_returns(dataset, cfg)
        return MARWILState(
            policy.init(key_pi, example), value.init(key_v, example), returns, jnp.float32(cfg.adv_norm_start)
        )

    def update(state: MARWILState, dataset: Dataset, indices: jax.Array, key: jax.Array, step: jax.Array):
        obs, g = dataset.obs[indices], state.returns[indices]
        v = value.apply(state.value.params, obs)[:, 0]
        adv = jax.lax.stop_gradient(g - v)
        adv_sq_avg = state.adv_sq_avg + cfg.adv_norm_rate * (jnp.mean(jnp.square(adv)) - state.adv_sq_avg)
        weights = marwil_weights(adv, adv_sq_avg, cfg.beta)
        pol, pi_loss = imitation_step(policy, state.policy, obs, dataset.action[indices], weights)
        val, v_loss = value.step(
            state.value,
            lambda p: cfg.vf_coeff * 0.5 * jnp.mean(jnp.square(g - value.apply(p, obs)[:, 0])),
        )
        metrics = {
            "policy_loss": pi_loss,
            "value_loss": v_loss,
            "adv_scale": jnp.sqrt(adv_sq_avg),
            "weight_max_over_mean": 1.0 / jnp.mean(weights),
        }
        return MARWILState(pol, val, state.returns, adv_sq_avg), metrics

    def act(state: MARWILState, obs: jax.Array) -> jax.Array:
        return policy_action(policy, state.policy.params, obs)

    def sample_indices(state: MARWILState, key: jax.Array, batch_size: int) -> jax.Array:
        return uniform_indices(key, state.returns.shape[0], batch_size)

    return OfflineAlgorithm(init, update, act, sample_indices)


BC = OfflineSpec(BCConfig, make_bc)
MARWIL = OfflineSpec(MARWILConfig, make_marwil)
