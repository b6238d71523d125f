"""The one Adam builder of every learner (online actor-critic, offline BC/BAIL/MARWIL, BCQ, BEAR)."""

from __future__ import annotations

from typing import Any

import optax


def adam(lr: Any, weight_decay: float = 0.0, clip_norm: float = 0.0) -> optax.GradientTransformation:
    """Adam at learning rate ``lr`` (a float, or a traced scalar in a sweep: the optimiser state holds
    no learning rate, so its shape does not depend on it).

    ``weight_decay > 0``: PyTorch Adam's coupled L2 (``weight_decay * param`` is added to the gradient,
    so it enters Adam's moments). ``clip_norm > 0``: the gradient is first clipped to that global norm.
    With neither, plain ``optax.adam(lr)`` (its state is not wrapped in a chain's tuple).
    """
    parts = [optax.clip_by_global_norm(clip_norm)] if clip_norm > 0 else []
    if weight_decay > 0:
        parts.append(optax.add_decayed_weights(weight_decay))
    return optax.chain(*parts, optax.adam(lr)) if parts else optax.adam(lr)


def step(tx: optax.GradientTransformation, params: Any, opt_state: Any, grads: Any) -> tuple[Any, Any]:
    """One optimiser step of ``tx`` with ``grads`` -> (new params, new optimiser state)."""
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state
