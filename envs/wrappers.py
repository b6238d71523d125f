"""Training wrapper: time limit, auto-reset that keeps the true final observation, NaN guard.

Transitions for the replay buffer are ``(obs, action, reward, info["final_obs"], 1 - terminated)``:
a time-limit truncation bootstraps from the true final observation, a termination does not, and a
step whose physics became non-finite is flagged ``nonfinite`` so it never enters the buffer.

Auto-reset under ``vmap`` cannot branch per env, so every step computes a candidate reset and selects
it where the episode ended. For a task whose reset is expensive (``reset_stages > 0``: cheetah-run's
200 settling physics steps) that would multiply the cost of every step, so the wrapper instead keeps
the NEXT episode's start in ``info["pending"]`` and advances it one stage per env step while the
current episode runs; an episode that ends before its successor is ready finishes the remaining
stages then (a ``while_loop`` that runs only while some env needs it). Every start is the task's own
``reset(k)`` for a fresh key ``k`` (split off ``info["key"]`` when the previous episode started), so
the initial-state distribution is unchanged; the key stream differs from the plain auto-reset's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .base import State, tree_where

#: Keys the wrapper keeps in ``State.info`` (all per env, scalar).
INFO_KEYS = (
    "key",  # PRNG key for the next auto-reset
    "steps",  # env steps since the last reset (int32)
    "final_obs",  # true observation after the last step (before any auto-reset)
    "terminated",  # 1.0 when the last step ended the episode by the task's termination rule
    "truncated",  # 1.0 when the last step hit the time limit without terminating
    "nonfinite",  # 1.0 when the last step produced NaN/Inf physics (state was reset, step discarded)
    "episode_return",  # undiscounted return of the running episode
    "completed_return",  # return of the episode that just ended (valid where done)
    "completed_length",  # length of the episode that just ended (valid where done)
    "pending",  # staged-reset tasks only: the next episode's start, partly computed (a pytree)
    "pending_left",  # staged-reset tasks only: stages still to compute on ``pending`` (int32)
)


def _is_finite(state: State) -> jax.Array:
    leaves = [state.obs, state.reward]
    data = state.pipeline_state
    for name in ("qpos", "qvel"):
        if hasattr(data, name):
            leaves.append(getattr(data, name))
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


class TrainingEnv:
    """Wraps a raw task with an episode limit, auto-reset and a NaN guard (one env; vmap outside)."""

    def __init__(self, env, episode_length: int, staged_reset: bool = True):
        if episode_length < 1:
            raise ValueError(f"episode_length={episode_length} must be >= 1")
        self.env = env
        self.episode_length = int(episode_length)
        #: Stages of the task's reset spread over the previous episode (0: plain auto-reset).
        self.reset_stages = int(getattr(env, "reset_stages", 0) or 0) if staged_reset else 0
        if self.reset_stages and getattr(env, "impl", "jax") == "warp":
            # Finishing a start early is a while loop per env; under vmap its batched predicate would
            # batch warp's shared contact buffers (see trainer.make_evaluate).
            raise ValueError(
                f"{type(env).__name__}: its staged reset ({self.reset_stages} settling steps spread over "
                "the previous episode) is not supported on env.physics.impl=warp yet; use env.physics.impl=jax"
            )

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key: jax.Array) -> State:
        """Reset one env; ``key`` seeds this and every later auto-reset."""
        key, key_reset = jax.random.split(key)
        state = self.env.reset(key_reset)
        zero = jnp.zeros((), jnp.float32)
        info = dict(state.info)
        info.update(
            key=key,
            steps=jnp.zeros((), jnp.int32),
            final_obs=state.obs,
            terminated=zero,
            truncated=zero,
            nonfinite=zero,
            episode_return=zero,
            completed_return=zero,
            completed_length=jnp.zeros((), jnp.int32),
        )
        if self.reset_stages:
            # The key the plain auto-reset would draw at this episode's end, drawn now.
            info["key"], key_next = jax.random.split(key)
            info["pending"] = self.env.begin_reset(key_next)
            info["pending_left"] = jnp.asarray(self.reset_stages, jnp.int32)
        return state.replace(done=zero, info=info)

    def _staged_fresh(self, info: dict, done: jax.Array) -> tuple[State, dict]:
        """The next start (finished where ``done``) and the advanced pending state of a staged reset."""
        pending, left = info["pending"], info["pending_left"]
        stepped = self.env.advance_reset(pending)
        pending = tree_where(left > 0, stepped, pending)
        left = jnp.maximum(left - 1, 0)

        def more(carry):
            return carry[1] > 0

        def stage(carry):
            p, n = carry
            return self.env.advance_reset(p), n - 1

        ready, _ = jax.lax.while_loop(more, stage, (pending, jnp.where(done, left, 0)))
        key, key_next = jax.random.split(info["key"])
        begun = self.env.begin_reset(key_next)
        stages = jnp.asarray(self.reset_stages, jnp.int32)
        extra = {
            "key": jnp.where(done, key, info["key"]),
            "pending": tree_where(done, begun, pending),
            "pending_left": jnp.where(done, stages, left),
        }
        return self.env.finish_reset(ready), extra

    def step(self, state: State, action: jax.Array) -> State:
        """One env step; where the episode ends, the returned state is already a fresh reset."""
        info = state.info
        inner = state.replace(info={k: v for k, v in info.items() if k not in INFO_KEYS})
        nxt = self.env.step(inner, action)
        steps = info["steps"] + 1
        nonfinite = ~_is_finite(nxt)
        terminated = (nxt.done > 0) & ~nonfinite
        truncated = (steps >= self.episode_length) & ~terminated & ~nonfinite
        done = terminated | truncated | nonfinite
        reward = jnp.where(nonfinite, 0.0, nxt.reward)
        final_obs = jnp.where(nonfinite, jnp.zeros_like(nxt.obs), nxt.obs)
        episode_return = info["episode_return"] + reward

        if self.reset_stages:
            fresh, extra = self._staged_fresh(info, done)
        else:
            key, key_reset = jax.random.split(info["key"])
            fresh, extra = self.env.reset(key_reset), {"key": key}
        merged = tree_where(done, fresh, nxt)
        new_info = dict(merged.info)
        new_info.update(
            **extra,
            steps=jnp.where(done, 0, steps).astype(jnp.int32),
            final_obs=final_obs,
            terminated=terminated.astype(jnp.float32),
            truncated=truncated.astype(jnp.float32),
            nonfinite=nonfinite.astype(jnp.float32),
            episode_return=jnp.where(done, 0.0, episode_return),
            completed_return=jnp.where(done, episode_return, info["completed_return"]),
            completed_length=jnp.where(done, steps, info["completed_length"]).astype(jnp.int32),
        )
        metrics = {k: jnp.where(nonfinite, 0.0, v) for k, v in nxt.metrics.items()}
        return merged.replace(reward=reward, done=done.astype(jnp.float32), metrics=metrics, info=new_info)
