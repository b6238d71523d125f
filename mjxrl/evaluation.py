"""Policy evaluation in the raw task, shared by online training (``trainer.make_evaluate``) and offline
learning (``offline.loop``): episodes side by side in one batch, up to the time limit, with the
optional Q-bias diagnostic of the REDQ code.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .loop import UnsafeStateError
from .losses import normalised_q_bias


class PhysicsOverflowError(UnsafeStateError):
    """MuJoCo Warp dropped contacts or constraint rows (``env.physics.naconmax``/``njmax`` too small)."""


class QBias(NamedTuple):
    """The Q-bias diagnostic of an evaluation (thesis section 4.4.3; docs/algorithms/aqe.md).

    ``episodes`` episodes of ``policy_sample(learner, obs [B, O], key) -> (action [B, A], alpha log
    pi [B])`` run beside the deterministic ones; ``q_value(learner, obs [B, O], action [B, A]) -> [B]``
    is the learner's estimate, compared over each episode's first ``cutoff`` steps with the
    discounted (``gamma``) return with entropy.
    """

    episodes: int
    cutoff: int
    gamma: float
    policy_sample: Callable[[Any, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
    q_value: Callable[[Any, jax.Array, jax.Array], jax.Array]


def make_episode_evaluation(
    env: Any,
    horizon: int,
    episodes: int,
    act: Callable[[Any, jax.Array], jax.Array],
    qbias: QBias | None = None,
) -> Callable[[Any, jax.Array], dict[str, jax.Array]]:
    """Per-entry evaluation ``(learner, key) -> dict`` of ``act(learner, obs [B, O]) -> action [B, A]``
    (the deterministic policy, actions in the env's bounds) in the raw task ``env``.

    Runs ``episodes`` episodes of ``act`` and ``qbias.episodes`` episodes of ``qbias.policy_sample``
    side by side in one batch, up to ``horizon`` steps; a terminated or non-finite episode stops
    accumulating, and the rollout ends once every episode has (a while loop). Returns ``returns`` /
    ``lengths`` [E] of the deterministic episodes; with ``qbias`` (None: no such keys) also the
    normalised bias of the REDQ code ("as defined by the REDQ authors", thesis section 4.4.3), from the
    first ``qbias.cutoff`` steps of each Q-bias episode: at each visited (s_t, a_t), ``(Q(s_t, a_t) -
    G_t) / max(|G_t|, 10)`` with ``qbias.q_value`` and the discounted return with entropy ``G_t = r_t +
    gamma (G_{t+1} - alpha log pi(a_{t+1}|s_{t+1}))`` (no bootstrap at the episode's end);
    ``q_bias_mean`` and ``q_bias_std`` are its mean and (population) std over those pairs, nan when
    ``qbias.episodes`` is 0. On MuJoCo Warp also ``physics_overflow`` (``pop_eval_overflow``).
    """
    bias_episodes = qbias.episodes if qbias is not None else 0
    warp = getattr(env, "impl", "jax") == "warp"

    def evaluate(learner, key):
        keys = jax.random.split(key, episodes)
        if bias_episodes:
            keys = jnp.concatenate([keys, jax.random.split(jax.random.fold_in(key, 1), bias_episodes)])
        # One batch of resets (not two concatenated: warp's Data holds buffers shared by its worlds).
        state = jax.vmap(env.reset)(keys)

        def step(state, alive, k):
            action = act(learner, state.obs[:episodes])
            rec = {}  # this step's per-episode records
            if bias_episodes:  # q and alpha log pi of the Q-bias episodes, [B] each
                obs = state.obs[episodes:]
                sampled, rec["entropy"] = qbias.policy_sample(learner, obs, k)
                rec["q"] = qbias.q_value(learner, obs, sampled)
                action = jnp.concatenate([action, sampled])
            nxt = jax.vmap(env.step)(state, action)
            finite = jnp.isfinite(nxt.reward) & jnp.all(jnp.isfinite(nxt.obs), axis=-1)
            rec.update(reward=jnp.where(alive & finite, nxt.reward, 0.0), alive=alive)
            if warp:  # MuJoCo Warp dropped contacts/rows in some episode still running
                rec["overflow"] = jnp.any(alive & (nxt.metrics["physics_overflow"] > 0))
            return nxt, alive & finite & (nxt.done == 0), rec

        # A while loop, not a scan over the time limit: it stops once every episode has ended (the
        # records past that stay 0 / not alive, exactly what the remaining steps would record).
        alive0 = jnp.ones(episodes + bias_episodes, bool)
        keys = jax.random.split(jax.random.fold_in(key, 2), horizon)
        records = {
            "reward": jnp.zeros((horizon, alive0.size)),
            "alive": jnp.zeros((horizon, alive0.size), bool),
        }
        if bias_episodes:
            records.update(q=jnp.zeros((horizon, bias_episodes)), entropy=jnp.zeros((horizon, bias_episodes)))
        if warp:
            records["overflow"] = jnp.zeros(horizon, bool)

        def cond(carry):
            t, _, alive, _ = carry
            return (t < horizon) & jnp.any(alive)

        def body(carry):
            t, state, alive, records = carry
            state, alive_next, rec = step(state, alive, keys[t])
            records = jax.tree.map(lambda buf, x: buf.at[t].set(x), records, rec)
            return t + 1, state, alive_next, records

        carry = (jnp.int32(0), state, alive0, records)
        if warp:
            # Under vmap over entries the loop's predicate is batched, which would batch every carry
            # leaf, warp's shared contact buffers too; a scan over the time limit records the same.
            _, _, _, records = jax.lax.scan(lambda c, _: (body(c), None), carry, None, length=horizon)[0]
        else:
            _, _, _, records = jax.lax.while_loop(cond, body, carry)
        rewards, alive = records["reward"], records["alive"]  # each [T, E + B]
        out = {
            "returns": jnp.sum(rewards[:, :episodes], axis=0),
            "lengths": jnp.sum(alive[:, :episodes], axis=0, dtype=jnp.int32),
        }
        if warp:  # popped by the host loop's check (``pop_eval_overflow``), never written to eval.csv
            out["physics_overflow"] = jnp.any(records["overflow"]).astype(jnp.float32)
        if qbias is None:
            return out
        if not bias_episodes:
            nan = jnp.full((), jnp.nan, jnp.float32)
            return {**out, "q_bias_mean": nan, "q_bias_std": nan}
        bias_mean, bias_std = normalised_q_bias(
            records["q"],
            rewards[:, episodes:],
            records["entropy"],
            alive[:, episodes:],
            qbias.gamma,
            qbias.cutoff,
        )
        return {**out, "q_bias_mean": bias_mean, "q_bias_std": bias_std}

    return evaluate


def pop_eval_overflow(result: dict, env: Any, names: list[str], at: int | str) -> Exception | None:
    """Remove an evaluation's ``physics_overflow`` flags [E] (warp only) from ``result``; the error to
    raise where any entry overflowed (its returns came from physics with dropped contacts), else None."""
    flags = result.pop("physics_overflow", None)
    over = np.flatnonzero(np.asarray(flags if flags is not None else 0.0).reshape(-1) > 0)
    if not over.size:
        return None
    naconmax, njmax = env.warp_sizes
    return PhysicsOverflowError(
        f"MuJoCo Warp's contact or constraint buffers overflowed in the evaluation at {at} for "
        f"{', '.join(names[int(e)] for e in over)} (contacts or constraint rows were dropped); the run "
        f"stopped before recording it. Raise env.physics.naconmax (now {naconmax:,}, all worlds of one "
        f"call) or env.physics.njmax (now {njmax:,} per world), or use env.physics.impl=jax."
    )
