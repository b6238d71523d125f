"""Discounted Monte-Carlo returns of every transition of a ``Dataset``, on the device (thesis 5.2.1, 5.2.3).

Plain returns (section 5.2.1): ``G_i = sum_{t=i}^{T} gamma^{t-i} r_t``, T the last step of i's episode,
one reverse ``lax.scan`` over the stream that restarts at every episode end (``terminated`` or
``truncated``).

Augmented returns (eq. 5.17): an episode that ends by a time limit or a data-collection cut
(``truncated``, not ``terminated``) would have continued, so its finite-horizon returns are too short
near its end. For data point i of such an episode E with last next-state s' (the TRUE next observation
after its last step, ``next_obs[T]``), let s_j be the state closest to s' (Euclidean) among the first
``max(horizon - 1 - t_i, min_window)`` data points of E (t_i = ``timestep[i]``, 0 at the episode's start;
thesis: ``max{1000 - i, 200}`` for the 1-based index i, horizon T = 1000 of Table 5.3). Then

    G_i = sum_{t=i}^{T} gamma^{t-i} r_t  +  gamma^{T-i+1} sum_{t=j}^{T} gamma^{t-j} r_t     (eq. 5.17)

i.e. the episode is continued from s' as if it were at s_j. Every step of a cut episode is augmented
(the added term is ~gamma^1000 for its first steps); terminated episodes are not (a true end).

Oracle returns (section 5.3.3): instead of the heuristic, the data-generation code continues each cut
episode in the env (to 2000 steps in the thesis) and supplies the discounted return of that
continuation; ``oracle_returns`` adds it in place of the second sum of eq. 5.17. Datasets made with
``mjxrl dataset generate --kind execution|training --oracle-horizon H`` carry it per row
(``Dataset.continuation``) with its discount in ``meta["oracle"]["gamma"]``; ``returns = "oracle"``
uses it (``check_returns`` refuses, naming the dataset, when it is missing or was discounted with
another gamma).

Everything has fixed shapes: episode structure is carried by scans and index arrays over the D rows.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..config import ConfigError, _f
from .base import Dataset

RETURN_KINDS = ("augmented", "plain", "oracle")

#: Time limit T of eq. 5.17 when neither the config nor the dataset's metadata gives one (Table 5.3).
DEFAULT_HORIZON = 1000


@dataclass(frozen=True)
class ReturnsConfig:
    """How a learner's Monte-Carlo returns are computed (fields shared by BAIL, PBAIL and MARWIL)."""

    gamma: float = _f(0.99, "discount of the Monte-Carlo returns (Table 5.3)", minimum=0.0, maximum=1.0)
    returns: str = _f(
        "augmented",
        "Monte-Carlo returns: augmented (eq. 5.17 for cut episodes), plain (no augmentation) or oracle "
        "(section 5.3.3: the dataset's continuation returns; datasets made with --oracle-horizon)",
        choices=RETURN_KINDS,
    )
    horizon: int = _f(
        0,
        "eq. 5.17: time limit T (0 = the dataset's episode_length metadata, else 1000); the closest "
        "state is searched in the first max(T-1-t, w) points of the episode",
        minimum=0,
    )
    aug_min_window: int = _f(200, "eq. 5.17: smallest search window w (the thesis' 200)", minimum=1)


def episode_ends(dataset: Dataset) -> jax.Array:
    """[D] bool: the row ends an episode (terminated or truncated; the stream's last row always does)."""
    end = dataset.terminated | dataset.truncated
    return end.at[-1].set(True)


def discounted_returns(reward: jax.Array, end: jax.Array, gamma: float) -> jax.Array:
    """Plain MC returns (section 5.2.1): reverse scan ``G_i = r_i + gamma (1 - end_i) G_{i+1}``.

    reward: [D] float32; end: [D] bool (episode ends). Returns G: [D] float32.
    """

    def body(g_next, x):
        r, e = x
        g = r + gamma * jnp.where(e, 0.0, g_next)
        return g, g

    _, g = jax.lax.scan(body, jnp.zeros((), jnp.float32), (reward.astype(jnp.float32), end), reverse=True)
    return g


class Episodes(NamedTuple):
    """Per row (each [D] int32): its episode's first row, last row, and the episode's number."""

    start: jax.Array
    end: jax.Array
    episode_id: jax.Array


def episodes(dataset: Dataset) -> Episodes:
    """Per row: index of its episode's first and last row, and the episode's number in stream order."""
    end = episode_ends(dataset)
    rows = jnp.arange(end.shape[0], dtype=jnp.int32)

    def last_row(nxt, x):
        i, e = x
        here = jnp.where(e, i, nxt)
        return here, here

    _, end_row = jax.lax.scan(last_row, rows[-1], (rows, end), reverse=True)
    first = jnp.concatenate([jnp.ones(1, bool), end[:-1]])  # a row after an end starts an episode

    def first_row(prev, x):
        i, f = x
        here = jnp.where(f, i, prev)
        return here, here

    _, start_row = jax.lax.scan(first_row, rows[0], (rows, first))
    episode_id = (jnp.cumsum(end) - end).astype(jnp.int32)
    return Episodes(start_row, end_row, episode_id)


def num_episodes(dataset: Dataset) -> int:
    """Number of episodes in the stream (host int; the length ``oracle_returns`` expects)."""
    return int(np.asarray(episode_ends(dataset)).sum())


def _cut(dataset: Dataset, ep: Episodes) -> jax.Array:
    """[D] bool: the row's episode ends by truncation (a time limit or a cut), not by termination."""
    return ~dataset.terminated[ep.end]


def augmented_returns(
    dataset: Dataset, gamma: float, horizon: int = 1000, min_window: int = 200
) -> jax.Array:
    """MC returns with the augmentation heuristic of eq. 5.17 for truncated episodes; G: [D] float32.

    The closest-state index j of row i is a prefix argmin of ``|obs_k - s'|`` over i's episode,
    read at the end of i's search window, so the whole computation is two scans and gathers.
    """
    end = episode_ends(dataset)
    g = discounted_returns(dataset.reward, end, gamma)
    ep = episodes(dataset)
    rows = jnp.arange(g.shape[0], dtype=jnp.int32)
    anchor = dataset.next_obs[ep.end]  # [D, obs_dim]: s' of each row's episode
    dist = jnp.linalg.norm(dataset.obs - anchor, axis=-1)  # [D]

    def prefix_argmin(carry, x):
        best_d, best_j = carry
        d, j, first = x
        better = first | (d < best_d)
        carry = (jnp.where(better, d, best_d), jnp.where(better, j, best_j))
        return carry, carry[1]

    first = rows == ep.start
    _, closest = jax.lax.scan(prefix_argmin, (jnp.inf, jnp.int32(0)), (dist, rows, first))
    length = ep.end - ep.start + 1
    window = jnp.maximum(horizon - 1 - dataset.timestep.astype(jnp.int32), min_window)
    window = jnp.clip(window, 1, length)
    j = closest[ep.start + window - 1]
    steps_left = (ep.end - rows + 1).astype(jnp.float32)  # T - i + 1
    augmented = g + jnp.power(gamma, steps_left) * g[j]
    return jnp.where(_cut(dataset, ep), augmented, g)


def _with_tail(dataset: Dataset, ep: Episodes, tail: jax.Array, gamma: float) -> jax.Array:
    """``G_i + gamma^{T-i+1} tail_i`` on rows of truncated episodes, plain ``G_i`` elsewhere."""
    g = discounted_returns(dataset.reward, episode_ends(dataset), gamma)
    rows = jnp.arange(g.shape[0], dtype=jnp.int32)
    steps_left = (ep.end - rows + 1).astype(jnp.float32)
    return jnp.where(_cut(dataset, ep), g + jnp.power(gamma, steps_left) * tail, g)


def oracle_returns(dataset: Dataset, continuation: jax.Array, gamma: float) -> jax.Array:
    """MC returns of section 5.3.3's oracle: the env continued each cut episode; G: [D] float32.

    continuation: [E] float32, E = ``num_episodes(dataset)``, in stream order: for each truncated
    episode, the discounted return ``sum_{t=T+1}^{T_max} gamma^{t-T-1} r_t`` of the env continued from
    its last state ``next_obs[T]`` with the behaviour policy (thesis: to 2000 steps); ignored for
    terminated episodes. Row i gets ``G_i + gamma^{T-i+1} continuation[episode(i)]``.
    """
    ep = episodes(dataset)
    return _with_tail(dataset, ep, jnp.asarray(continuation, jnp.float32)[ep.episode_id], gamma)


def dataset_oracle_returns(dataset: Dataset, gamma: float) -> jax.Array:
    """``oracle_returns`` with the dataset's own per-row ``continuation`` (its episode's last row's value).

    ``gamma`` must be the discount the continuation was computed with (``meta["oracle"]["gamma"]``;
    ``check_returns`` checks it on the host).
    """
    if dataset.continuation is None:
        raise ConfigError(
            "algo.returns=oracle needs a dataset with continuation returns (Dataset.continuation); "
            "generate one with `mjxrl dataset generate --kind execution|training ... --oracle-horizon 2000`"
        )
    ep = episodes(dataset)
    return _with_tail(dataset, ep, jnp.asarray(dataset.continuation, jnp.float32)[ep.end], gamma)


def mc_returns(dataset: Dataset, cfg: ReturnsConfig) -> jax.Array:
    """The returns a learner config asks for (``cfg.returns``): G: [D] float32."""
    if cfg.returns == "plain":
        return discounted_returns(dataset.reward, episode_ends(dataset), cfg.gamma)
    if cfg.returns == "oracle":
        return dataset_oracle_returns(dataset, cfg.gamma)
    return augmented_returns(dataset, cfg.gamma, cfg.horizon or DEFAULT_HORIZON, cfg.aug_min_window)


def check_returns(cfg: Any, dataset: Dataset, meta: dict[str, Any], name: str) -> None:
    """Host check before compiling: ``returns = "oracle"`` needs the dataset ``name``'s continuation
    returns, discounted with the learner's ``gamma``. ConfigError naming the dataset and the fix."""
    if getattr(cfg, "returns", None) != "oracle":
        return
    make = (
        "generate the dataset with `mjxrl dataset generate --kind execution|training ... "
        f"--oracle-horizon 2000 --oracle-gamma {cfg.gamma:g}` (see docs/datasets.md), or use "
        "algo.returns=augmented (eq. 5.17)"
    )
    if dataset.continuation is None:
        raise ConfigError(
            f"algo.returns=oracle: dataset {name} has no oracle continuation returns (it was not "
            f"generated with --oracle-horizon); {make}"
        )
    oracle = meta.get("oracle") if isinstance(meta.get("oracle"), dict) else {}
    gamma = oracle.get("gamma")
    if not isinstance(gamma, (int, float)):
        raise ConfigError(
            f"algo.returns=oracle: dataset {name} has continuation returns but its metadata does not "
            f"record their discount (meta['oracle']['gamma']); {make}"
        )
    gamma = float(gamma)
    if not np.isclose(gamma, cfg.gamma, rtol=0, atol=1e-9):
        raise ConfigError(
            f"algo.returns=oracle: dataset {name}'s continuation returns are discounted with gamma="
            f"{gamma:g}, the learner's algo.gamma={cfg.gamma:g}; set --set algo.gamma={gamma:g} or {make}"
        )


def with_dataset_horizon(cfg: Any, time_limit: int | None) -> Any:
    """``cfg`` with ``horizon = 0`` replaced by the dataset's time limit (its env's episode length).

    Falls back to ``DEFAULT_HORIZON`` (the MuJoCo tasks' 1000 of Table 5.3); configs without a
    ``horizon`` field, or with one set, are returned unchanged.
    """
    if getattr(cfg, "horizon", None) != 0:
        return cfg
    return dataclasses.replace(cfg, horizon=int(time_limit or DEFAULT_HORIZON))
