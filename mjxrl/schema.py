"""What every config dataclass is made of: the field helper ``_f`` and ``ConfigError``.

A module of its own so that the learners (``mjxrl.algos``, each with its own config dataclass)
and ``mjxrl.config`` (which composes them into a run's ``Config``) both import it, and neither
imports the other at module level.
"""

from __future__ import annotations

from dataclasses import field
from typing import Any


class ConfigError(ValueError):
    """A bad key or value in a configuration; the message names it and what is valid."""


def _f(default: Any, help: str, choices: tuple | None = None, minimum: float | None = None, **kw: Any):
    """A config field with its help text and checks. ``minimum``/``maximum``: bounds; ``choices``
    (a tuple, or a function returning one: a registry filled at import time); ``nonfinite``: the
    non-finite values that mean something in a float field (e.g. ``("inf",)`` = no clip), named in
    its help; any other NaN/inf is refused. ``integral``: a float field that must hold a whole
    number (a count kept as a float so that a sweep can vmap it). ``vmappable``: see
    ``config.vmappable_keys``."""
    meta = {"help": help, "choices": choices, "minimum": minimum, **kw}
    if isinstance(default, (dict, list, tuple)) and not isinstance(default, tuple):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def choices_of(meta: Any) -> tuple | None:
    """A field's valid values (``metadata["choices"]``, called if it is a function), or None."""
    choices = meta.get("choices")
    return tuple(choices()) if callable(choices) else choices
