"""Observation normalisation (``env.normalize_obs``; off in every thesis preset).

Running mean and variance of every observation the run collects (all ``num_envs`` envs, warm-up
included), kept in the learner state (``LearnerState.obs_norm``), so they are vmapped with the seed,
checkpointed with the learner and read by evaluation, ``mjxrl.load_policy`` and ``mjxrl export``
exactly as training used them. The learner sees ``clip((obs - mean) / sqrt(var + 1e-8), -c, c)``
(``c = env.normalize_obs_clip``; SB3's ``VecNormalize`` rule): at collection, in evaluation, and in
every update, where the stored raw observations of a sampled batch (``obs`` and ``next_obs``) are
normalised with the current statistics (as Brax's trainers do), so the replay buffer holds raw
observations. The statistics are updated before the collection step acts, with that step's
observations (Chan et al.'s parallel update of count, mean and sum of squared deviations).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

EPS = 1e-8


class RunningStats(NamedTuple):
    """Running statistics of observations: ``count`` (scalar), ``mean`` and ``m2`` [O] (sum of
    squared deviations from the mean), float32."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array

    @property
    def var(self) -> jax.Array:
        return self.m2 / jnp.maximum(self.count, 1.0)

    @property
    def std(self) -> jax.Array:
        """The divisor of ``normalize``: sqrt(var + 1e-8)."""
        return jnp.sqrt(self.var + EPS)


def init(obs_example: jax.Array) -> RunningStats:
    """Empty statistics for observations shaped like ``obs_example`` [O] (normalise to obs itself)."""
    zeros = jnp.zeros(obs_example.shape[-1:], jnp.float32)
    return RunningStats(jnp.zeros((), jnp.float32), zeros, zeros)


def update(stats: RunningStats, obs: jax.Array) -> RunningStats:
    """``stats`` with the batch ``obs`` [n, O] added (non-finite rows are left out)."""
    obs = obs.reshape(-1, obs.shape[-1]).astype(jnp.float32)
    ok = jnp.all(jnp.isfinite(obs), axis=-1)
    n = jnp.sum(ok, dtype=jnp.float32)
    safe = jnp.where(ok[:, None], obs, 0.0)
    batch_mean = jnp.sum(safe, axis=0) / jnp.maximum(n, 1.0)
    batch_m2 = jnp.sum(jnp.where(ok[:, None], (obs - batch_mean) ** 2, 0.0), axis=0)
    total = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * n / jnp.maximum(total, 1.0)
    m2 = stats.m2 + batch_m2 + delta**2 * stats.count * n / jnp.maximum(total, 1.0)
    return RunningStats(total, mean, m2)


def normalize(stats: RunningStats, obs: jax.Array, clip: float) -> jax.Array:
    """``clip((obs - mean) / sqrt(var + 1e-8), -clip, clip)`` (``clip`` <= 0: no clipping)."""
    x = (obs - stats.mean) / stats.std
    return jnp.clip(x, -clip, clip) if clip > 0 else x


def wrap(algo: Any, clip: float) -> Any:
    """``algo`` (an ``actor_critic.Algorithm``) acting and learning on normalised observations, with
    the statistics in ``LearnerState.obs_norm`` and ``observe(learner, obs)`` updating them."""

    def norm(ls, obs):
        return normalize(ls.obs_norm, obs, clip)

    def init_(key, obs_example, action_example):
        return algo.init(key, obs_example, action_example)._replace(obs_norm=init(obs_example))

    def update_(ls, sample, key, do_actor=True):
        batch = sample.batch._replace(
            obs=norm(ls, sample.batch.obs), next_obs=norm(ls, sample.batch.next_obs)
        )
        return algo.update(ls, sample._replace(batch=batch), key, do_actor)

    return algo._replace(
        init=init_,
        explore=lambda ls, obs, key: algo.explore(ls, norm(ls, obs), key),
        act=lambda ls, obs: algo.act(ls, norm(ls, obs)),
        update=update_,
        q_value=lambda ls, obs, action: algo.q_value(ls, norm(ls, obs), action),
        policy_sample=lambda ls, obs, key: algo.policy_sample(ls, norm(ls, obs), key),
        observe=lambda ls, obs: ls._replace(obs_norm=update(ls.obs_norm, obs)),
    )
