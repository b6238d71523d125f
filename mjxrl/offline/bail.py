"""BAIL and Progressive BAIL (thesis 5.2, Algorithms 5 and 6), with the ablations of Figures 5.4 and 5.5.

BAIL (``bail``): (1) fit an upper envelope V(s) of the Monte-Carlo returns G_i (eq. 5.17-augmented;
``returns = "oracle"``: with the dataset's oracle continuation returns of section 5.3.3) with the
penalty loss of eq. 5.13 on an 80% training split, early-stopped on the 20% validation split
(section 5.3.4, C = 4); (2) select the top p% of ALL data points by ``G_i / V(s_i)`` (BAIL-ratio,
eq. 5.15) or ``G_i - V(s_i)`` (BAIL-difference, eq. 5.16); (3) behaviour-clone the selected actions.
The phases follow the UNBATCHED update index ``step``: updates ``[0, switch)`` train the envelope
(``switch = envelope_epochs * updates_per_epoch``, the thesis' 50 epochs), the last of them also
selects (so the first policy update already samples selected rows), the rest imitate.

Progressive BAIL (``pbail``): every update trains the envelope on a mini-batch of the training split,
validates on schedule, selects the top p% OF THAT MINI-BATCH by ``G / V_phi`` and takes a weighted
imitation step on it (Algorithm 6).

Ablations (config variants): ``selection = "return"`` keeps the top p% by G_i with no envelope
(Figure 5.4); ``envelope_loss = "l2"`` fits V by plain regression (K = 1) instead (Figure 5.5).

All shapes are fixed: the split, selection and sampling pool are masks / index orders over the D rows;
the early stop is a flag that masks the envelope's updates; phi' (best validation) lives in the state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..config import _f
from .base import Dataset, OfflineAlgorithm, OfflineSpec
from .bc import (
    WEIGHT_INITS,
    NetState,
    Trainable,
    apply_in_blocks,
    imitation_step,
    policy_action,
    policy_net,
    uniform_indices,
    value_net,
)
from .config import updates_per_epoch
from .returns import ReturnsConfig, mc_returns

SELECTIONS = ("ratio", "difference", "return")


@dataclass(frozen=True)
class BAILBaseConfig(ReturnsConfig):
    """Fields shared by BAIL and Progressive BAIL (thesis Table 5.3 and the BAIL authors' code)."""

    hidden_sizes: tuple = _f((400, 300), "policy hidden units per layer (Table 5.3: 400x300)")
    envelope_hidden_sizes: tuple = _f((128, 128), "upper-envelope hidden units per layer (Table 5.3)")
    lr: float = _f(1e-3, "Adam learning rate of the policy (Table 5.3)", minimum=0.0)
    envelope_lr: float = _f(3e-3, "Adam learning rate of the upper envelope (Table 5.3)", minimum=0.0)
    envelope_weight_decay: float = _f(
        0.02, "upper-envelope L2 weight decay, PyTorch-Adam style (BAIL authors' code: 0.02)", minimum=0.0
    )
    penalty_k: float = _f(1000.0, "penalty coefficient K of eq. 5.13 (Table 5.3)", minimum=1.0)
    envelope_loss: str = _f(
        "penalty",
        "upper envelope by the penalty loss (eq. 5.13) or plain L2 regression (Figure 5.5 ablation)",
        choices=("penalty", "l2"),
    )
    selection: str = _f(
        "ratio",
        "ratio: G > x V (eq. 5.15); difference: G >= V - x (eq. 5.16); return: top G, no envelope (Fig. 5.4)",
        choices=SELECTIONS,
    )
    project_small_values: bool = _f(
        True, "ratio selection: V < 1 is mapped to exp(V - 1) (BAIL authors' code; keeps V > 0)"
    )
    val_fraction: float = _f(
        0.2, "validation share of the envelope data (Table 5.3: 0.2)", minimum=0.0, maximum=0.9
    )
    patience: int = _f(
        4, "C of section 5.3.4: stop after C consecutive validation increases (0 = never stop)", minimum=0
    )
    batch_size: int = _f(1000, "mini-batch size (BAIL authors' code)", minimum=1)
    weight_init: str = _f(
        "torch_default", "dense-layer weight init (authors' code: PyTorch)", choices=WEIGHT_INITS
    )


@dataclass(frozen=True)
class BAILConfig(BAILBaseConfig):
    """BAIL (Algorithm 5): envelope epochs, then imitation of the selected data."""

    select_fraction: float = _f(
        0.30,
        "p: share of the data selected (Table 5.3 and authors' code: 30%; 5.2.2 text: 25%)",
        minimum=0.0,
        maximum=1.0,
    )
    envelope_epochs: float = _f(
        50.0, "epochs of envelope training before imitation (section 5.3.2: 50)", minimum=0.0
    )


@dataclass(frozen=True)
class PBAILConfig(BAILBaseConfig):
    """Progressive BAIL (Algorithm 6): envelope and imitation in every update."""

    select_fraction: float = _f(
        0.25, "p: share of each mini-batch selected (Table 5.3: 25%)", minimum=0.0, maximum=1.0
    )


class BAILState(NamedTuple):
    """One seed's BAIL / PBAIL learner (leaves [D] are per data row)."""

    envelope: NetState  # phi, trained by eq. 5.13
    best_envelope: Any  # phi': parameters of the lowest validation loss so far (section 5.3.4)
    policy: NetState  # theta
    returns: jax.Array  # [D] float32 G_i
    val_mask: jax.Array  # [D] bool: validation split B_v
    pool: jax.Array  # [D] int32 row order; mini-batches draw from its first pool_size entries
    pool_size: jax.Array  # int32: training rows (envelope phase / PBAIL) or selected rows (BAIL imitation)
    selected: jax.Array  # [D] bool: BAIL's selected set U (all False for PBAIL)
    border: jax.Array  # float32: the selection threshold x (ratio) / -x (difference) / G (return)
    best_val: jax.Array  # float32: L_phi'
    val_loss: jax.Array  # float32: latest validation loss L_phi
    bad_count: jax.Array  # int32: consecutive validations with L_phi >= L_phi'
    stopped: jax.Array  # bool: envelope frozen at phi' (early stop)


def penalty_loss(v: jax.Array, g: jax.Array, k: float, weights: jax.Array | None = None) -> jax.Array:
    """Eq. 5.13 without the L2 term: mean of ``(V - G)^2 (1[V >= G] + K 1[V < G])``.

    v, g: [N]; weights: [N] (e.g. the validation mask) or None. Mean over the (weighted) rows, as the
    authors' code; eq. 5.13's sum differs by the constant N. K = 1 is plain L2 regression.
    """
    sq = jnp.square(v - g) * jnp.where(v >= g, 1.0, k)
    if weights is None:
        return jnp.mean(sq)
    w = weights.astype(sq.dtype)
    return jnp.sum(w * sq) / jnp.maximum(jnp.sum(w), 1.0)


def selection_score(v: jax.Array, g: jax.Array, how: str, project: bool = True) -> jax.Array:
    """Per-row score whose top p% is selected: ``G / V`` (eq. 5.15), ``G - V`` (eq. 5.16) or ``G``.

    v, g: [N]. With ``project`` the ratio uses ``exp(V - 1)`` where V < 1 (BAIL authors' code), so
    the denominator stays positive and the ratio keeps its order for small or negative envelopes.
    """
    if how == "ratio":
        denom = jnp.where(v < 1.0, jnp.exp(v - 1.0), v) if project else v
        return g / denom
    if how == "difference":
        return g - v
    if how == "return":
        return g
    raise ValueError(f"unknown selection {how!r}; valid: {', '.join(SELECTIONS)}")


def top_k(score: jax.Array, k: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The ``k`` (static) highest scores: (mask [N] bool, order [N] int32 best first, border = k-th score)."""
    order = jnp.argsort(-score).astype(jnp.int32)
    mask = jnp.zeros(score.shape, bool).at[order[:k]].set(True)
    return mask, order, score[order[k - 1]]


def _tree_where(cond: jax.Array, a: Any, b: Any) -> Any:
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


def _num_val(cfg: BAILBaseConfig, rows: int) -> int:
    return min(int(cfg.val_fraction * rows), rows - 1)


def _num_selected(fraction: float, rows: int) -> int:
    return min(max(int(fraction * rows), 1), rows)


def _validation_interval(cfg: BAILBaseConfig, rows: int, batch_size: int) -> int:
    """Updates per pass over the training split: the envelope is validated "after every epoch"."""
    return max(1, round((rows - _num_val(cfg, rows)) / batch_size))


class BAILParts(NamedTuple):
    """What BAIL and Progressive BAIL share (closures over one config)."""

    policy: Trainable
    envelope: Trainable
    init: Callable
    envelope_step: Callable
    validate: Callable
    select_all: Callable
    act: Callable
    sample_indices: Callable


def make_parts(cfg: BAILBaseConfig, obs_size: int, action_size: int) -> BAILParts:
    """Networks, init, envelope step, validation (early stop) and selection of both BAIL variants."""
    policy = policy_net(cfg.hidden_sizes, action_size, cfg.lr, 0.0, cfg.weight_init)
    envelope = value_net(
        cfg.envelope_hidden_sizes, cfg.envelope_lr, cfg.envelope_weight_decay, cfg.weight_init
    )
    k_loss = cfg.penalty_k if cfg.envelope_loss == "penalty" else 1.0

    def values(params: Any, obs: jax.Array) -> jax.Array:
        """V(s) for obs [N, obs_dim] -> [N] (in blocks for the whole dataset)."""
        return apply_in_blocks(lambda x: envelope.apply(params, x)[:, 0], obs)

    def init(key: jax.Array, dataset: Dataset) -> BAILState:
        key_split, key_env, key_pi = jax.random.split(key, 3)
        rows = dataset.size
        returns = mc_returns(dataset, cfg)
        num_val = _num_val(cfg, rows)
        # Random 80/20 split; the highest return always trains (the authors' code does the same),
        # so the envelope must lie above it.
        u = jax.random.uniform(key_split, (rows,)).at[jnp.argmax(returns)].set(2.0)
        order = jnp.argsort(u).astype(jnp.int32)
        val_mask = jnp.zeros(rows, bool).at[order[:num_val]].set(True)
        pool = jnp.concatenate([order[num_val:], order[:num_val]])  # training rows first
        example = jnp.zeros((1, obs_size))
        env_state = envelope.init(key_env, example)
        return BAILState(
            envelope=env_state,
            best_envelope=env_state.params,
            policy=policy.init(key_pi, example),
            returns=returns,
            val_mask=val_mask,
            pool=pool,
            pool_size=jnp.int32(rows - num_val),
            selected=jnp.zeros(rows, bool),
            border=jnp.float32(jnp.nan),
            best_val=jnp.float32(jnp.inf),
            val_loss=jnp.float32(jnp.nan),
            bad_count=jnp.int32(0),
            stopped=jnp.bool_(False),
        )

    def envelope_step(state: BAILState, dataset: Dataset, indices: jax.Array) -> tuple[BAILState, jax.Array]:
        """One Adam step of eq. 5.13 on the rows ``indices`` (training split); a no-op once stopped."""
        obs, g = dataset.obs[indices], state.returns[indices]
        new, loss = envelope.step(
            state.envelope, lambda p: penalty_loss(envelope.apply(p, obs)[:, 0], g, k_loss)
        )
        return state._replace(envelope=_tree_where(state.stopped, state.envelope, new)), loss

    def validate(state: BAILState, dataset: Dataset) -> BAILState:
        """Section 5.3.4: keep phi' at the lowest validation loss; after C rises, phi <- phi' and stop."""
        params = state.envelope.params
        loss = penalty_loss(values(params, dataset.obs), state.returns, k_loss, state.val_mask)
        improved = (loss < state.best_val) | (_num_val(cfg, dataset.size) == 0)
        best = _tree_where(improved, params, state.best_envelope)
        bad = jnp.where(improved, 0, state.bad_count + 1)
        stop_now = (cfg.patience > 0) & (bad >= cfg.patience) & ~state.stopped
        env = state.envelope._replace(params=_tree_where(stop_now, best, params))
        return state._replace(
            envelope=env,
            best_envelope=best,
            best_val=jnp.where(improved, loss, state.best_val),
            val_loss=loss,
            bad_count=bad.astype(jnp.int32),
            stopped=state.stopped | stop_now,
        )

    def select_all(state: BAILState, dataset: Dataset) -> BAILState:
        """Algorithm 5's selection of p% of ALL rows with phi' (or by G alone); the pool becomes U."""
        k = _num_selected(cfg.select_fraction, dataset.size)
        if cfg.selection == "return":
            score = state.returns
        else:
            params = state.best_envelope if cfg.patience > 0 else state.envelope.params
            v = values(params, dataset.obs)
            score = selection_score(v, state.returns, cfg.selection, cfg.project_small_values)
        mask, order, border = top_k(score, k)
        return state._replace(selected=mask, pool=order, pool_size=jnp.int32(k), border=border)

    def act(state: BAILState, obs: jax.Array) -> jax.Array:
        return policy_action(policy, state.policy.params, obs)

    def sample_indices(state: BAILState, key: jax.Array, batch_size: int) -> jax.Array:
        return state.pool[uniform_indices(key, state.pool_size, batch_size)]

    return BAILParts(policy, envelope, init, envelope_step, validate, select_all, act, sample_indices)


def _envelope_metrics(state: BAILState) -> dict[str, jax.Array]:
    return {
        "val_loss": state.val_loss,
        "envelope_stopped": state.stopped.astype(jnp.float32),
        "pool_fraction": state.pool_size / state.pool.shape[0],  # share of rows mini-batches draw from
    }


def make_bail(cfg: BAILConfig, obs_size: int, action_size: int) -> OfflineAlgorithm:
    """BAIL (Algorithm 5): ``envelope_epochs`` of envelope training, one selection, then imitation."""
    parts = make_parts(cfg, obs_size, action_size)
    nan = jnp.float32(jnp.nan)

    def init(key: jax.Array, dataset: Dataset) -> BAILState:
        state = parts.init(key, dataset)
        return parts.select_all(state, dataset) if cfg.selection == "return" else state

    def policy_start(rows: int, batch: int) -> int:
        return max(1, round(cfg.envelope_epochs * updates_per_epoch(rows, batch)))

    def update(state: BAILState, dataset: Dataset, indices: jax.Array, key: jax.Array, step: jax.Array):
        rows, batch = dataset.size, indices.shape[0]
        switch = policy_start(rows, batch)
        val_every = _validation_interval(cfg, rows, batch)

        def envelope_phase(s: BAILState):
            if cfg.selection == "return":  # Figure 5.4: no envelope; the selection was made in init
                return s, {"envelope_loss": nan, "policy_loss": nan}
            s, loss = parts.envelope_step(s, dataset, indices)
            last = step == switch - 1
            s = jax.lax.cond(
                ((step + 1) % val_every == 0) | last, lambda x: parts.validate(x, dataset), lambda x: x, s
            )
            s = jax.lax.cond(last, lambda x: parts.select_all(x, dataset), lambda x: x, s)
            return s, {"envelope_loss": loss, "policy_loss": nan}

        def policy_phase(s: BAILState):
            pol, loss = imitation_step(parts.policy, s.policy, dataset.obs[indices], dataset.action[indices])
            return s._replace(policy=pol), {"envelope_loss": nan, "policy_loss": loss}

        state, metrics = jax.lax.cond(step < switch, envelope_phase, policy_phase, state)
        metrics.update(
            _envelope_metrics(state),
            selected_fraction=jnp.mean(state.selected.astype(jnp.float32)),
            policy_phase_flag=(step >= switch).astype(jnp.float32),
        )
        return state, metrics

    return OfflineAlgorithm(init, update, parts.act, parts.sample_indices, policy_start)


def make_pbail(cfg: PBAILConfig, obs_size: int, action_size: int) -> OfflineAlgorithm:
    """Progressive BAIL (Algorithm 6): envelope step, validation, in-batch selection, imitation step."""
    parts = make_parts(cfg, obs_size, action_size)

    def update(state: BAILState, dataset: Dataset, indices: jax.Array, key: jax.Array, step: jax.Array):
        rows, batch = dataset.size, indices.shape[0]
        val_every = _validation_interval(cfg, rows, batch)
        obs, g = dataset.obs[indices], state.returns[indices]
        if cfg.selection == "return":
            env_loss = jnp.float32(jnp.nan)
            score = g
        else:
            state, env_loss = parts.envelope_step(state, dataset, indices)
            state = jax.lax.cond(
                (step + 1) % val_every == 0, lambda x: parts.validate(x, dataset), lambda x: x, state
            )
            v = parts.envelope.apply(state.envelope.params, obs)[:, 0]  # V_phi after this step (Algorithm 6)
            score = selection_score(v, g, cfg.selection, cfg.project_small_values)
        mask, _, border = top_k(score, _num_selected(cfg.select_fraction, batch))
        pol, pi_loss = imitation_step(
            parts.policy, state.policy, obs, dataset.action[indices], mask.astype(jnp.float32)
        )
        state = state._replace(policy=pol, border=border)
        metrics = {"envelope_loss": env_loss, "policy_loss": pi_loss, **_envelope_metrics(state)}
        metrics["selected_fraction"] = jnp.mean(mask.astype(jnp.float32))
        return state, metrics

    return OfflineAlgorithm(parts.init, update, parts.act, parts.sample_indices)


BAIL = OfflineSpec(BAILConfig, make_bail)
PBAIL = OfflineSpec(PBAILConfig, make_pbail)
