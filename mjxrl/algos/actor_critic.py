"""The ONE shared actor-critic update every online learner runs.

An algorithm is an ``ActorSpec``: how its actor explores, acts, forms the critic target's next
action (with its entropy term) and scores itself. This module owns everything else: the learner
state, critic ensemble, Adam optimisers, the critic step, the (optionally delayed) actor step,
the SAC temperature step and Polyak target updates.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from .. import losses
from ..config import AlgoConfig
from ..networks import CriticEnsemble
from ..types import Sample


class LearnerState(NamedTuple):
    """Parameters and optimiser states of one seed's learner (``None`` where an algo has no such part)."""

    actor: Any
    actor_target: Any  # None unless algo.target_policy
    critic: Any  # leaves [num_critics, ...]
    critic_target: Any
    actor_opt: Any
    critic_opt: Any
    log_alpha: Any  # scalar for SAC, None otherwise
    alpha_opt: Any


class ActorSpec(NamedTuple):
    """What an algorithm contributes. All functions are pure; ``key`` is always an argument.

    init(key, obs_example) -> actor params
    explore(actor_params, obs [n, O], key) -> (action [n, A], mu [n, A] raw network output)
    act(actor_params, obs [n, O]) -> deterministic action [n, A]
    next_action(actor_params, next_obs [B, O], key) -> (a' [B, A], log_prob [B] or None)
    actor_loss(actor_params, q_fn, obs [B, O], key, alpha) -> (loss, log_prob [B] or None)
        where q_fn(action [B, A]) -> reduced online Q [B]
    """

    init: Callable
    explore: Callable
    act: Callable
    next_action: Callable
    actor_loss: Callable
    entropy: bool  # True: SAC-style entropy terms and an adaptive temperature


class Algorithm(NamedTuple):
    """A learner as pure functions over ``LearnerState``."""

    init: Callable[[jax.Array, jax.Array, jax.Array], LearnerState]
    explore: Callable
    act: Callable
    update: Callable
    policy_delay: int
    actor_metrics: frozenset  # metric names produced only on actor-update steps
    q_value: Callable  # (learner, obs [n, O], action [n, A]) -> Q estimate [n] (Q-bias diagnostics)
    # (learner, obs [n, O], key) -> (action [n, A], alpha log pi(a|s) [n]): the Q-bias episodes' policy
    policy_sample: Callable


def make_target_reduction(cfg: AlgoConfig) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """``(q_next [B, N*h], key) -> target values [B]`` (TQC: kept atoms ``[B, N*(h-d)]``), per cfg.

    min: clipped double Q (eq. 2.10); keep_k: AQE (Alg. 3 lines 9-10); median / remove_minmax: AQE's
    variants; redq: min over a fresh random M of N members; tqc: pool, sort, drop the top d*N atoms.
    """
    how = cfg.target_reduction

    def reduce(q_next: jax.Array, key: jax.Array) -> jax.Array:
        if how == "min":
            return jnp.min(q_next, axis=-1)
        if how == "keep_k":
            return losses.keep_lowest_mean(q_next, cfg.keep_k)
        if how == "median":
            return losses.median(q_next)
        if how == "remove_minmax":
            return losses.remove_min_max_mean(q_next)
        if how == "redq":
            mask = losses.random_subset_mask(jax.random.fold_in(key, 1), cfg.num_critics, cfg.redq_m)
            return losses.subset_min(q_next, mask, cfg.critic_heads)
        if how == "tqc":
            kept = cfg.num_critics * (cfg.critic_heads - cfg.tqc_drop)
            return jnp.sort(q_next, axis=-1)[:, :kept]
        raise ValueError(f"unknown algo.target_reduction {how!r}")

    return reduce


def make(spec: ActorSpec, cfg: AlgoConfig, action_size: int) -> Algorithm:
    """Assemble an ``Algorithm`` from an ``ActorSpec`` and the learner config."""
    reduce_target = make_target_reduction(cfg)
    critic_hidden = tuple(cfg.critic_hidden_sizes) or tuple(cfg.hidden_sizes)
    critic_net = CriticEnsemble(
        critic_hidden, cfg.num_critics, cfg.weight_init, cfg.critic_heads, cfg.critic_action_layer
    )

    def adam(lr: float, weight_decay: float = 0.0) -> optax.GradientTransformation:
        parts = [optax.clip_by_global_norm(cfg.grad_clip_norm)] if cfg.grad_clip_norm > 0 else []
        if weight_decay > 0:  # PyTorch's Adam(weight_decay): the L2 gradient enters Adam's moments
            parts.append(optax.add_decayed_weights(weight_decay))
        return optax.chain(*parts, optax.adam(lr)) if parts else optax.adam(lr)

    critic_tx = adam(cfg.critic_lr, cfg.critic_weight_decay)
    actor_tx = adam(cfg.actor_lr)
    alpha_tx = optax.adam(cfg.alpha_lr)
    target_entropy = cfg.target_entropy  # nan = -dim(A); a jnp.where so that it may be swept (traced)
    target_entropy = jnp.where(jnp.isnan(target_entropy), -float(action_size), target_entropy)

    def init(key: jax.Array, obs_example: jax.Array, action_example: jax.Array) -> LearnerState:
        key_actor, key_critic = jax.random.split(key)
        actor = spec.init(key_actor, obs_example)
        critic = critic_net.init(key_critic, obs_example, action_example)
        log_alpha = jnp.asarray(jnp.log(cfg.init_alpha), jnp.float32) if spec.entropy else None
        return LearnerState(
            actor=actor,
            actor_target=actor if cfg.target_policy else None,
            critic=critic,
            critic_target=critic,
            actor_opt=actor_tx.init(actor),
            critic_opt=critic_tx.init(critic),
            log_alpha=log_alpha,
            alpha_opt=alpha_tx.init(log_alpha) if spec.entropy else None,
        )

    def alpha_of(ls: LearnerState) -> jax.Array:
        return jnp.exp(ls.log_alpha) if spec.entropy else jnp.zeros(())

    def critic_step(ls: LearnerState, sample: Sample, key: jax.Array):
        b = sample.batch
        target_actor = ls.actor_target if cfg.target_policy else ls.actor
        next_action, next_logp = spec.next_action(target_actor, b.next_obs, key)
        q_next = critic_net.apply(ls.critic_target, b.next_obs, next_action)
        entropy = alpha_of(ls) * next_logp if spec.entropy else 0.0
        y = losses.td_target(b.reward, b.discount, reduce_target(q_next, key), cfg.gamma, entropy)

        def loss_fn(critic):
            q = critic_net.apply(critic, b.obs, b.action)
            if cfg.target_reduction == "tqc":
                atoms = q.reshape(q.shape[0], cfg.num_critics, cfg.critic_heads)
                loss, td_abs = losses.quantile_huber_loss(atoms, y, sample.weights)
            else:
                loss, td_abs = losses.critic_loss(q, y, sample.weights)
            return loss, (q, td_abs)

        (loss, (q, td_abs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(ls.critic)
        updates, critic_opt = critic_tx.update(grads, ls.critic_opt, ls.critic)
        ls = ls._replace(critic=optax.apply_updates(ls.critic, updates), critic_opt=critic_opt)
        if cfg.target_update == "every_update":  # Alg. 3 line 14: inside the G critic updates
            ls = ls._replace(critic_target=losses.polyak(ls.critic_target, ls.critic, cfg.tau))
        metrics = {"critic_loss": loss, "q_mean": jnp.mean(q), "target_mean": jnp.mean(y)}
        return ls, metrics, td_abs

    def actor_step(ls: LearnerState, obs: jax.Array, key: jax.Array):
        alpha = alpha_of(ls)

        def loss_fn(actor):
            def q_fn(action):
                return losses.reduce_q(critic_net.apply(ls.critic, obs, action), cfg.actor_q)

            return spec.actor_loss(actor, q_fn, obs, key, alpha)

        (loss, logp), grads = jax.value_and_grad(loss_fn, has_aux=True)(ls.actor)
        updates, actor_opt = actor_tx.update(grads, ls.actor_opt, ls.actor)
        ls = ls._replace(actor=optax.apply_updates(ls.actor, updates), actor_opt=actor_opt)
        metrics = {"actor_loss": loss, "alpha": alpha}
        if spec.entropy:
            a_loss, a_grad = jax.value_and_grad(losses.alpha_loss)(ls.log_alpha, logp, target_entropy)
            a_upd, alpha_opt = alpha_tx.update(a_grad, ls.alpha_opt, ls.log_alpha)
            ls = ls._replace(log_alpha=optax.apply_updates(ls.log_alpha, a_upd), alpha_opt=alpha_opt)
            metrics.update(alpha_loss=a_loss, entropy=-jnp.mean(logp))
        # Targets move on actor-update steps (TD3's delayed rule; every step when policy_delay = 1),
        # unless they already moved after every critic update (target_update = every_update).
        if cfg.target_update == "actor_step":
            ls = ls._replace(critic_target=losses.polyak(ls.critic_target, ls.critic, cfg.tau))
        if cfg.target_policy:
            ls = ls._replace(actor_target=losses.polyak(ls.actor_target, ls.actor, cfg.tau))
        return ls, metrics

    def update(ls: LearnerState, sample: Sample, key: jax.Array, do_actor: bool | jax.Array = True):
        """One gradient step on ``sample``: critics, then (if ``do_actor``) actor, temperature, targets.

        ``do_actor`` must be a Python bool or an UNBATCHED traced bool (from scan indices), so that
        under vmap over seeds the delayed branch stays a real branch (docs/design.md).
        Returns (learner, metrics dict of scalars, td_abs [B]). Actor-step metrics are zero on
        steps without an actor update; ``metrics["actor_steps"]`` (1 or 0) says which.
        """
        key_target, key_actor = jax.random.split(key)
        ls, metrics, td_abs = critic_step(ls, sample, key_target)
        if do_actor is True:
            ls, actor_metrics = actor_step(ls, sample.batch.obs, key_actor)
            actor_metrics = {**actor_metrics, "actor_steps": jnp.ones(())}
        else:
            shapes = jax.eval_shape(actor_step, ls, sample.batch.obs, key_actor)[1]
            ls, actor_metrics = jax.lax.cond(
                do_actor,
                lambda s: actor_step(s, sample.batch.obs, key_actor),
                lambda s: (s, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)),
                ls,
            )
            actor_metrics = {**actor_metrics, "actor_steps": jnp.asarray(do_actor, jnp.float32)}
        return ls, {**metrics, **actor_metrics}, td_abs

    def explore(ls: LearnerState, obs: jax.Array, key: jax.Array):
        return spec.explore(ls.actor, obs, key)

    def act(ls: LearnerState, obs: jax.Array) -> jax.Array:
        return spec.act(ls.actor, obs)

    def q_value(ls: LearnerState, obs: jax.Array, action: jax.Array) -> jax.Array:
        """The learner's Q estimate [n] at (obs, action) for the Q-bias diagnostics: the mean of all
        critic estimates (every member and head; TQC: every atom), as the REDQ code's
        ``get_ave_q_prediction_for_bias_evaluation``, whatever reduction the actor maximises."""
        return jnp.mean(critic_net.apply(ls.critic, obs, action), axis=-1)

    def policy_sample(ls: LearnerState, obs: jax.Array, key: jax.Array):
        """The Q-bias episodes' action and entropy term (REDQ code): a sample a ~ pi(.|s) and
        ``alpha log pi(a|s)`` for the entropy learners; the deterministic action and 0 otherwise."""
        if spec.entropy:
            action, logp = spec.next_action(ls.actor, obs, key)
            return action, alpha_of(ls) * logp
        return spec.act(ls.actor, obs), jnp.zeros(obs.shape[:-1])

    actor_metrics = frozenset({"actor_loss", "alpha", *(("alpha_loss", "entropy") if spec.entropy else ())})
    return Algorithm(init, explore, act, update, cfg.policy_delay, actor_metrics, q_value, policy_sample)
