"""The ONE shared actor-critic update every online learner runs.

A learner contributes an ``ActorSpec`` (how its actor explores, acts, forms the critic target's
next action with its entropy term, scores itself, and any state of its own, such as SAC's
temperature) and, optionally, a ``CriticSpec`` (its critic's init, apply, target reduction and
loss; the default is ``ensemble_critic``: N critics x h heads with a registered target reduction).
This module owns everything else: the learner state, Adam optimisers, the critic step, the
(optionally delayed) actor step and Polyak target updates.

Target reductions are a registry (``REDUCTIONS``; ``register_reduction`` adds one from any module):
how the N*h target estimates become the TD target, the critic loss that goes with it, and the
checks it needs of the config.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from .. import losses, optim
from ..networks import CriticEnsemble
from ..schema import ConfigError, _f
from ..types import Sample
from .base import LearnerConfig


class Reduction(NamedTuple):
    """A target reduction ``algo.target_reduction`` names.

    reduce(q_next [B, N*h], key, cfg) -> target values [B] (or target atoms [B, K], TQC)
    loss(q [B, N*h], y, weights [B], cfg) -> (loss, |TD error| [B]); default: each critic's MSE
    check(cfg) -> None, or raises ConfigError naming the fields that do not fit this reduction
    """

    reduce: Callable
    loss: Callable | None = None
    check: Callable | None = None
    help: str = ""


REDUCTIONS: dict[str, Reduction] = {}


def register_reduction(name: str, reduction: Reduction) -> None:
    """Make ``algo.target_reduction = name`` valid for every actor-critic learner."""
    REDUCTIONS[name] = reduction


def _estimates(cfg: Any) -> int:
    return cfg.num_critics * cfg.critic_heads


def _check_keep_k(cfg: Any) -> None:
    if cfg.keep_k > _estimates(cfg):
        raise ConfigError(
            f"algo.keep_k={cfg.keep_k:g} exceeds the N*h = {cfg.num_critics}*{cfg.critic_heads} = "
            f"{_estimates(cfg)} target estimates; valid: 1 <= keep_k <= N*h"
        )


def _check_redq(cfg: Any) -> None:
    if cfg.redq_m > cfg.num_critics:
        raise ConfigError(f"algo.redq_m={cfg.redq_m} exceeds algo.num_critics={cfg.num_critics}; valid: 1..N")


def _check_remove_minmax(cfg: Any) -> None:
    if _estimates(cfg) < 3:
        raise ConfigError(
            f"algo.target_reduction='remove_minmax' needs N*h >= 3 estimates (got {_estimates(cfg)})"
        )


def _check_tqc(cfg: Any) -> None:
    if cfg.critic_heads < 2:
        raise ConfigError("algo.target_reduction='tqc' needs algo.critic_heads >= 2 (the atoms per critic)")
    if cfg.tqc_drop >= cfg.critic_heads:
        raise ConfigError(
            f"algo.tqc_drop={cfg.tqc_drop} must be < algo.critic_heads={cfg.critic_heads} (atoms per critic)"
        )


def _redq(q_next: jax.Array, key: jax.Array, cfg: Any) -> jax.Array:
    mask = losses.random_subset_mask(jax.random.fold_in(key, 1), cfg.num_critics, cfg.redq_m)
    return losses.subset_min(q_next, mask, cfg.critic_heads)


def _tqc(q_next: jax.Array, key: jax.Array, cfg: Any) -> jax.Array:
    kept = cfg.num_critics * (cfg.critic_heads - cfg.tqc_drop)
    return jnp.sort(q_next, axis=-1)[:, :kept]


def _tqc_loss(q: jax.Array, y: jax.Array, weights: jax.Array, cfg: Any):
    atoms = q.reshape(q.shape[0], cfg.num_critics, cfg.critic_heads)
    return losses.quantile_huber_loss(atoms, y, weights)


for _name, _reduction in {
    "min": Reduction(lambda q, key, cfg: jnp.min(q, axis=-1), help="clipped double Q (eq. 2.10)"),
    "keep_k": Reduction(
        lambda q, key, cfg: losses.keep_lowest_mean(q, cfg.keep_k),
        check=_check_keep_k,
        help="AQE: mean of the K lowest (Alg. 3 lines 9-10)",
    ),
    "median": Reduction(lambda q, key, cfg: losses.median(q), help="AQE variant: the median"),
    "remove_minmax": Reduction(
        lambda q, key, cfg: losses.remove_min_max_mean(q),
        check=_check_remove_minmax,
        help="AQE variant: the mean without the lowest and highest",
    ),
    "redq": Reduction(_redq, check=_check_redq, help="REDQ: min over a fresh random M of N members"),
    "tqc": Reduction(_tqc, _tqc_loss, _check_tqc, help="TQC: pool, sort, drop the top d*N atoms"),
}.items():
    register_reduction(_name, _reduction)


@dataclass(frozen=True)
class ActorCriticConfig(LearnerConfig):
    """What every learner on the shared actor-critic update has (thesis Table 3.1 defaults)."""

    actor_lr: float = _f(3e-4, "Adam learning rate of the actor", minimum=0.0, vmappable=True)
    critic_lr: float = _f(3e-4, "Adam learning rate of the critics", minimum=0.0, vmappable=True)
    tau: float = _f(
        0.005,
        "Polyak step of target networks (1 - rho in the thesis)",
        minimum=0.0,
        maximum=1.0,
        vmappable=True,
    )
    num_critics: int = _f(2, "Q networks N (an ensemble axis; SAC/TD3: 2, AQE/REDQ: 10, TQC: 5)", minimum=1)
    critic_heads: int = _f(
        1, "heads h per critic sharing its hidden layers (AQE: 2; TQC: atoms, 25)", minimum=1
    )
    critic_hidden_sizes: tuple = _f(
        (), "critic hidden units per layer (empty = algo.hidden_sizes; TQC: 512x3)"
    )
    critic_action_layer: int = _f(
        0,
        "critic hidden layer whose input gets the action: 0 = the input layer, with the observation; "
        "1 = the second layer, after the observation's first layer (the DDPG of the BCQ/TD3 authors)",
        minimum=0,
    )
    target_reduction: str = _f(
        "min",
        "how the N*h target estimates become the target: min (clipped double Q), keep_k (AQE: mean of "
        "the K lowest), median, remove_minmax, redq (min over a random M of N), tqc (drop the top "
        "atoms), or one a module registered (actor_critic.register_reduction)",
        choices=lambda: tuple(REDUCTIONS),
    )
    keep_k: float = _f(
        16.0,
        "AQE: K, the number of lowest of the N*h estimates averaged (Table 4.10); a whole number",
        minimum=1.0,
        vmappable=True,
        integral=True,  # a float only so that a sweep can vmap it; 2.5 would silently act as 3
    )
    redq_m: int = _f(2, "REDQ: M, the random subset size per update", minimum=1, vmappable=True)
    tqc_drop: int = _f(
        2, "TQC: atoms d dropped per critic from the top of the pooled target (Table 4.10)", minimum=0
    )
    target_update: str = _f(
        "actor_step",
        "when targets move: on actor-update steps (TD3's rule) or after every critic update (AQE/REDQ)",
        choices=("actor_step", "every_update"),
    )
    policy_delay: int = _f(1, "actor (and target) update every this many critic updates (TD3: 2)", minimum=1)
    target_policy: bool = _f(False, "use a Polyak-averaged target actor in the critic target (DDPG/TD3)")
    actor_q: str = _f("min", "critic reduction the actor maximises", choices=("first", "min", "mean"))
    weight_init: str = _f(
        "xavier_uniform",
        "dense-layer weights: xavier_uniform (thesis authors' SOP/SAC code) or torch_default (TD3 authors')",
        choices=("xavier_uniform", "torch_default"),
    )
    grad_clip_norm: float = _f(0.0, "clip every gradient to this global norm (0 = no clipping)", minimum=0.0)
    critic_weight_decay: float = _f(
        0.0,
        "L2 penalty added to the critics' gradients before Adam, as PyTorch's Adam(weight_decay=...) "
        "(BCQ's DDPG: 1e-2)",
        minimum=0.0,
    )

    def check(self) -> None:
        super().check()
        critic_layers = len(self.critic_hidden_sizes or self.hidden_sizes)
        if self.critic_action_layer >= critic_layers:
            raise ConfigError(
                f"algo.critic_action_layer={self.critic_action_layer} but the critic has {critic_layers} "
                f"hidden layers; valid: 0..{critic_layers - 1}"
            )
        reduction = REDUCTIONS[self.target_reduction]
        if reduction.check is not None:
            reduction.check(self)


class LearnerState(NamedTuple):
    """Parameters and optimiser states of one seed's learner (``None`` where a learner has no such part)."""

    actor: Any
    actor_target: Any  # None unless algo.target_policy
    critic: Any  # leaves [num_critics, ...]
    critic_target: Any  # None for a critic without target network (CriticSpec.uses_target)
    actor_opt: Any
    critic_opt: Any
    extra: Any  # the learner's own state (SAC: its temperature, sac.Temperature), else None
    obs_norm: Any = None  # running observation statistics (env.normalize_obs: normalizer.RunningStats)


class ActorSpec(NamedTuple):
    """What a learner's actor contributes. All functions are pure; ``key`` is always an argument.

    init(key, obs_example) -> actor params
    explore(actor_params, obs [n, O], key) -> (action [n, A], mu [n, A] raw network output)
    act(actor_params, obs [n, O]) -> deterministic action [n, A]
    next_action(actor_params, next_obs [B, O], key) -> (a' [B, A], log_prob [B] or None)
    actor_loss(actor_params, q_fn, obs [B, O], key, alpha) -> (loss, log_prob [B] or None)
        where q_fn(action [B, A]) -> reduced online Q [B]
    entropy: True for SAC-style entropy terms (alpha log pi in the target and the actor loss)
    init_extra() -> the learner's own state (``LearnerState.extra``)
    alpha(extra) -> the entropy weight alpha (scalar)
    update_extra(extra, log_prob [B]) -> (extra, metrics): after each actor step (SAC's temperature)
    extra_metrics: the names of ``update_extra``'s metrics
    """

    init: Callable
    explore: Callable
    act: Callable
    next_action: Callable
    actor_loss: Callable
    entropy: bool
    init_extra: Callable[[], Any] = lambda: None
    alpha: Callable[[Any], jax.Array] = lambda extra: jnp.zeros(())
    update_extra: Callable | None = None
    extra_metrics: tuple = ()


class CriticSpec(NamedTuple):
    """A learner's critic: ``init(key, obs, action) -> params``; ``apply(params, obs [B, O],
    action [B, A]) -> estimates [B, N*h]``; ``reduce(q_next [B, N*h], key) -> target``;
    ``loss(q, y, weights) -> (loss, |TD error| [B])``; ``uses_target``: whether the target uses a
    Polyak-averaged copy (False: the online critic, as CrossQ)."""

    init: Callable
    apply: Callable
    reduce: Callable
    loss: Callable
    uses_target: bool = True


def ensemble_critic(cfg: ActorCriticConfig) -> CriticSpec:
    """The default critic: N critics x h heads (``networks.CriticEnsemble``) with the registered
    reduction ``cfg.target_reduction`` and its loss."""
    critic_hidden = tuple(cfg.critic_hidden_sizes) or tuple(cfg.hidden_sizes)
    net = CriticEnsemble(
        critic_hidden, cfg.num_critics, cfg.weight_init, cfg.critic_heads, cfg.critic_action_layer
    )
    reduction = REDUCTIONS[cfg.target_reduction]
    loss = reduction.loss or (lambda q, y, weights, cfg: losses.critic_loss(q, y, weights))
    return CriticSpec(
        init=net.init,
        apply=net.apply,
        reduce=lambda q_next, key: reduction.reduce(q_next, key, cfg),
        loss=lambda q, y, weights: loss(q, y, weights, cfg),
    )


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
    # (learner, obs [n, O]) -> learner: sees every collected observation first (None: nothing to do;
    # env.normalize_obs: the running statistics, mjxrl.normalizer)
    observe: Callable | None = None


def regress_critic(
    apply: Callable,
    loss: Callable,
    tx: optax.GradientTransformation,
    critic: Any,
    critic_opt: Any,
    obs: jax.Array,
    action: jax.Array,
    y: jax.Array,
    weights: jax.Array | None = None,
):
    """One optimiser step of the critic onto fixed targets ``y`` (the critic update every learner
    shares: online actor-critic, BCQ, BEAR).

    ``apply(critic, obs [B, O], action [B, A]) -> q [B, N*h]``; ``loss(q, y, weights) -> (loss,
    |TD error| [B])``. Returns (critic, critic_opt, metrics: critic_loss, q_mean, target_mean, and
    |TD error| [B]).
    """

    def loss_fn(params):
        q = apply(params, obs, action)
        value, td_abs = loss(q, y, weights)
        return value, (q, td_abs)

    (value, (q, td_abs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(critic)
    critic, critic_opt = optim.step(tx, critic, critic_opt, grads)
    metrics = {"critic_loss": value, "q_mean": jnp.mean(q), "target_mean": jnp.mean(y)}
    return critic, critic_opt, metrics, td_abs


def make(
    spec: ActorSpec, cfg: ActorCriticConfig, action_size: int, critic: CriticSpec | None = None
) -> Algorithm:
    """Assemble an ``Algorithm`` from an ``ActorSpec``, a ``CriticSpec`` (default
    ``ensemble_critic(cfg)``) and the learner config."""
    del action_size  # (the specs know their action space)
    critic = critic or ensemble_critic(cfg)
    critic_tx = optim.adam(cfg.critic_lr, cfg.critic_weight_decay, cfg.grad_clip_norm)
    actor_tx = optim.adam(cfg.actor_lr, clip_norm=cfg.grad_clip_norm)

    def init(key: jax.Array, obs_example: jax.Array, action_example: jax.Array) -> LearnerState:
        key_actor, key_critic = jax.random.split(key)
        actor = spec.init(key_actor, obs_example)
        critic_params = critic.init(key_critic, obs_example, action_example)
        return LearnerState(
            actor=actor,
            actor_target=actor if cfg.target_policy else None,
            critic=critic_params,
            critic_target=critic_params if critic.uses_target else None,
            actor_opt=actor_tx.init(actor),
            critic_opt=critic_tx.init(critic_params),
            extra=spec.init_extra(),
        )

    def critic_step(ls: LearnerState, sample: Sample, key: jax.Array):
        b = sample.batch
        target_actor = ls.actor_target if cfg.target_policy else ls.actor
        next_action, next_logp = spec.next_action(target_actor, b.next_obs, key)
        target_params = ls.critic_target if critic.uses_target else jax.lax.stop_gradient(ls.critic)
        q_next = critic.apply(target_params, b.next_obs, next_action)
        entropy = spec.alpha(ls.extra) * next_logp if spec.entropy else 0.0
        y = losses.td_target(b.reward, b.discount, critic.reduce(q_next, key), cfg.gamma, entropy)

        critic_params, critic_opt, metrics, td_abs = regress_critic(
            critic.apply, critic.loss, critic_tx, ls.critic, ls.critic_opt, b.obs, b.action, y, sample.weights
        )
        ls = ls._replace(critic=critic_params, critic_opt=critic_opt)
        if cfg.target_update == "every_update" and critic.uses_target:  # Alg. 3 line 14
            ls = ls._replace(critic_target=losses.polyak(ls.critic_target, ls.critic, cfg.tau))
        return ls, metrics, td_abs

    def actor_step(ls: LearnerState, obs: jax.Array, key: jax.Array):
        alpha = spec.alpha(ls.extra)

        def loss_fn(actor):
            def q_fn(action):
                return losses.reduce_q(critic.apply(ls.critic, obs, action), cfg.actor_q)

            return spec.actor_loss(actor, q_fn, obs, key, alpha)

        (loss, logp), grads = jax.value_and_grad(loss_fn, has_aux=True)(ls.actor)
        actor, actor_opt = optim.step(actor_tx, ls.actor, ls.actor_opt, grads)
        ls = ls._replace(actor=actor, actor_opt=actor_opt)
        metrics = {"actor_loss": loss, "alpha": alpha}
        if spec.update_extra is not None:
            extra, extra_metrics = spec.update_extra(ls.extra, logp)
            ls = ls._replace(extra=extra)
            metrics.update(extra_metrics)
        # Targets move on actor-update steps (TD3's delayed rule; every step when policy_delay = 1),
        # unless they already moved after every critic update (target_update = every_update).
        if cfg.target_update == "actor_step" and critic.uses_target:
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
        return jnp.mean(critic.apply(ls.critic, obs, action), axis=-1)

    def policy_sample(ls: LearnerState, obs: jax.Array, key: jax.Array):
        """The Q-bias episodes' action and entropy term (REDQ code): a sample a ~ pi(.|s) and
        ``alpha log pi(a|s)`` for the entropy learners; the deterministic action and 0 otherwise."""
        if spec.entropy:
            action, logp = spec.next_action(ls.actor, obs, key)
            return action, spec.alpha(ls.extra) * logp
        return spec.act(ls.actor, obs), jnp.zeros(obs.shape[:-1])

    actor_metrics = frozenset({"actor_loss", "alpha", *spec.extra_metrics})
    return Algorithm(init, explore, act, update, cfg.policy_delay, actor_metrics, q_value, policy_sample)
