"""Networks: MLP, vmapped critic ensembles, actors (flax.linen).

Weight initialisers (``algo.weight_init``): ``xavier_uniform`` as the thesis authors' SOP/SAC code
(``weights_init_``), or ``torch_default`` (PyTorch's fan-in uniform, as the TD3 authors' code).
Biases start at zero in both (PyTorch's default draws them uniformly; see docs/design.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

KERNEL_INITS = {
    "xavier_uniform": nn.initializers.xavier_uniform(),
    "torch_default": nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform"),
}


class MLP(nn.Module):
    """ReLU MLP with a linear output layer.

    ``late`` (optional) is concatenated to the input of hidden layer ``late_layer`` (0: to ``x``
    itself): the critic of the DDPG/TD3 authors' DDPG feeds the action to its second layer.
    """

    hidden_sizes: Sequence[int]
    out_size: int
    weight_init: str = "xavier_uniform"
    late_layer: int = 0

    @nn.compact
    def __call__(self, x: jax.Array, late: jax.Array | None = None) -> jax.Array:
        init = KERNEL_INITS[self.weight_init]
        if late is not None and not 0 <= self.late_layer < len(self.hidden_sizes):
            raise ValueError(f"late_layer={self.late_layer}: valid 0..{len(self.hidden_sizes) - 1}")
        for i, h in enumerate(self.hidden_sizes):
            if late is not None and i == self.late_layer:
                x = jnp.concatenate([x, late], axis=-1)
            x = nn.relu(nn.Dense(h, kernel_init=init)(x))
        return nn.Dense(self.out_size, kernel_init=init)(x)


class CriticEnsemble(nn.Module):
    """``num_critics`` independent Q(s, a) networks as ONE vmapped parameter axis, ``heads`` heads each.

    The h heads of a member share its hidden layers and have their own output unit (AQE's
    multi-head critics; TQC's atoms). Returns ``q: [..., num_critics * heads]``, member-major
    (member i's heads are columns i*h ... i*h + h - 1). The program does not grow with N or h.
    ``action_layer``: the hidden layer whose input gets the action (0: the input layer, with obs).
    """

    hidden_sizes: Sequence[int]
    num_critics: int
    weight_init: str = "xavier_uniform"
    heads: int = 1
    action_layer: int = 0

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=-2,
            axis_size=self.num_critics,
        )
        mlp = ensemble(self.hidden_sizes, self.heads, self.weight_init, self.action_layer)
        q = mlp(obs, action)  # [..., N, h]
        return q.reshape(*q.shape[:-2], self.num_critics * self.heads)


class Actor(nn.Module):
    """Policy MLP: ``out_per_dim`` numbers per action dimension (1: mu, 2: mu and log_std)."""

    hidden_sizes: Sequence[int]
    action_size: int
    out_per_dim: int = 1
    weight_init: str = "xavier_uniform"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array | tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden_sizes, self.action_size * self.out_per_dim, self.weight_init)(obs)
        if self.out_per_dim == 1:
            return out
        return out[..., : self.action_size], out[..., self.action_size :]
