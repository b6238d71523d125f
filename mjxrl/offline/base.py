"""The contract every offline learner implements, and the dataset record it learns from.

An offline learner is, like the online ones, a NamedTuple of pure functions over an explicit state
pytree (design guide section 3). The offline loop vmaps ``init`` and ``update`` over seeds and scans
``update`` over mini-batches; nothing here loops in Python or reads the host.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..types import Transition


class Dataset(NamedTuple):
    """A fixed batch of transitions in stream order (leaves [D, ...], D transitions).

    Episode boundaries are explicit: ``terminated`` (a true end: no bootstrap, MC return stops) and
    ``truncated`` (a time-limit or data-collection cut: the MC return must be augmented, eq. 5.17)
    are kept apart. ``next_obs`` is the TRUE next observation, also at an episode's last step.
    ``timestep`` counts steps since the episode's start (0 at its first step), which eq. 5.17 and the
    oracle need.

    ``continuation`` (optional; None for most datasets) carries the oracle of section 5.3.3: on every
    row of an episode that ends ``truncated``, the discounted return ``sum_k gamma^k r_{T+1+k}`` that
    the generating policy earned when the env was continued from that episode's last state
    (``mjxrl dataset generate --kind execution|training --oracle-horizon 2000``; ``gamma`` is in the
    dataset's metadata, ``meta["oracle"]["gamma"]``). One value per episode, repeated on its rows so
    that every leaf stays [D, ...]; 0 on terminated episodes (unused there).
    """

    obs: jax.Array  # [D, obs_dim] float32
    action: jax.Array  # [D, act_dim] float32, in [-1, 1]
    reward: jax.Array  # [D] float32
    next_obs: jax.Array  # [D, obs_dim] float32
    terminated: jax.Array  # [D] bool
    truncated: jax.Array  # [D] bool; the last transition of the stream is truncated unless terminated
    timestep: jax.Array  # [D] int32
    continuation: jax.Array | None = None  # [D] float32: the episode's oracle continuation return

    @property
    def size(self) -> int:
        return self.reward.shape[0]


def gather_batch(dataset: Dataset, indices: jax.Array) -> Transition:
    """Rows ``indices: [B] int32`` of ``dataset`` as a Transition with ``discount = 1 - terminated``.

    Truncated (time-limit) ends keep discount 1: they bootstrap (design guide section 6).
    """
    return Transition(
        obs=dataset.obs[indices],
        action=dataset.action[indices],
        reward=dataset.reward[indices],
        next_obs=dataset.next_obs[indices],
        discount=1.0 - dataset.terminated[indices].astype(jnp.float32),
    )


class OfflineAlgorithm(NamedTuple):
    """``init / update / act`` of one offline learner; ``phases`` name its update stages.

    - ``init(key, dataset) -> state``: networks, optimiser states and any per-dataset arrays the learner
      precomputes on the device (BAIL's MC returns and selection mask live here).
    - ``update(state, dataset, indices, key, step) -> (state, metrics)``: one gradient step on the
      mini-batch ``indices: [B] int32`` rows of ``dataset``; ``step`` is the UNBATCHED int32 index of
      this update in the run, so phase switches (BAIL's envelope then policy) are driven by it and never
      by a batched predicate (a batched ``lax.cond`` runs both branches).
    - ``act(state, obs: [..., obs_dim]) -> action [..., act_dim]``: the deterministic evaluation
      policy, actions in [-1, 1].
    - ``sample_indices(state, key, batch_size) -> [B] int32``: which rows the next update uses; uniform
      over the dataset for most learners, over the selected rows for BAIL's imitation phase.
    - ``policy_start(dataset_size, batch_size) -> int``: the first update that trains the policy (BAIL:
      the end of its envelope phase; 0 for the rest). The loop evaluates only from there on: before
      it the policy is its initialisation.
    """

    init: Callable[[jax.Array, Dataset], Any]
    update: Callable[[Any, Dataset, jax.Array, jax.Array, jax.Array], tuple[Any, dict[str, jax.Array]]]
    act: Callable[[Any, jax.Array], jax.Array]
    sample_indices: Callable[[Any, jax.Array, int], jax.Array]
    policy_start: Callable[[int, int], int] = lambda dataset_size, batch_size: 0


class OfflineSpec(NamedTuple):
    """What the registry holds per learner: its frozen config dataclass and its factory.

    ``make(cfg, obs_size, action_size) -> OfflineAlgorithm``; ``cfg`` is an instance of ``config_cls``
    (every field with ``metadata["help"]``, like mjxrl.config's dataclasses, so ``--help`` can list it).
    """

    config_cls: type
    make: Callable[[Any, int, int], OfflineAlgorithm]
