"""mjxrl's MJX environment suite: ``make(name, ...)``, ``list_envs()``, the ``ENVS`` registry.

Modules are imported lazily (``"module:Class"``) so that listing envs costs no MJX model load.

Envs from outside the suite (``external.py``; docs/envs.md, "Your own envs, Brax and Playground envs"):

- ``register(name, factory)``: a user's factory (keyword arguments -> env object with brax's ``Env``
  interface, or an ``MjxEnv`` subclass) trains as ``--env name``. The CLI imports the modules named in
  ``MJXRL_ENV_MODULES`` (comma-separated; each calls ``register`` when imported) on the first lookup.
- ``brax:NAME``: Brax's env ``NAME`` (``brax.envs.get_environment``), on its MJX backend by default.
- ``playground:NAME``: MuJoCo Playground's env ``NAME`` (``pip install 'mjxrl[playground]'``).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from typing import Any

from .base import PHYSICS_PRESETS, MjxEnv, Physics, State, TaskConfig, config_from_overrides
from .wrappers import TrainingEnv

#: Prefixes of the ecosystem envs (``brax:NAME``, ``playground:NAME``); no registered name has them.
EXTERNAL_PREFIXES = ("brax:", "playground:")
#: Environment variable naming the modules that register users' envs (comma-separated).
ENV_MODULES_VAR = "MJXRL_ENV_MODULES"

#: name -> "module:Class" (module relative to this package).
ENVS: dict[str, str] = {
    "point": "point:Point",
    "hopper": "hopper:Hopper",
    "walker2d": "walker2d:Walker2d",
    "halfcheetah": "halfcheetah:HalfCheetah",
    "ant": "ant:Ant",
    "humanoid": "humanoid:Humanoid",
    # DeepMind Control suite tasks (dm_control's MJCF and task logic; docs/envs.md)
    "cheetah-run": "dmc_cheetah:Cheetah",
    "fish-swim": "dmc_fish:FishSwim",
    "fish-upright": "dmc_fish:FishUpright",
    "hopper-hop": "dmc_hopper:HopperHop",
    "hopper-stand": "dmc_hopper:HopperStand",
    "humanoid-run": "dmc_humanoid:HumanoidRun",
    "humanoid-stand": "dmc_humanoid:HumanoidStand",
    "humanoid-walk": "dmc_humanoid:HumanoidWalk",
    "quadruped-run": "dmc_quadruped:QuadrupedRun",
    "quadruped-walk": "dmc_quadruped:QuadrupedWalk",
    "walker-run": "dmc_walker:WalkerRun",
    "walker-stand": "dmc_walker:WalkerStand",
    "walker-walk": "dmc_walker:WalkerWalk",
}

__all__ = [
    "ENVS",
    "PHYSICS_PRESETS",
    "MjxEnv",
    "Physics",
    "State",
    "TaskConfig",
    "TrainingEnv",
    "env_class",
    "list_envs",
    "make",
    "register",
    "unregister",
]

#: Envs registered with ``register``: name -> task class (an MjxEnv subclass or an ExternalTask).
_REGISTERED: dict[str, type] = {}
#: Modules of ``MJXRL_ENV_MODULES`` imported so far.
_IMPORTED_MODULES: set[str] = set()


def _find_cwd_modules(module: str) -> None:
    """Put the working directory last on ``sys.path`` where ``module`` is found only there (the
    ``mjxrl`` console script, unlike ``python -m``, does not search it)."""
    import importlib.util
    import sys

    top, cwd = module.split(".")[0], os.getcwd()
    if cwd in sys.path or "" in sys.path or importlib.util.find_spec(top) is not None:
        return
    if os.path.exists(os.path.join(cwd, f"{top}.py")) or os.path.isdir(os.path.join(cwd, top)):
        sys.path.append(cwd)


class EnvModuleError(ValueError):
    """A module named in ``MJXRL_ENV_MODULES`` failed to import (the message names it and why)."""


def _import_env_modules() -> None:
    """Import the modules named in ``MJXRL_ENV_MODULES`` not imported yet (each registers its envs)."""
    for module in (m.strip() for m in os.environ.get(ENV_MODULES_VAR, "").split(",")):
        if not module or module in _IMPORTED_MODULES:
            continue
        _IMPORTED_MODULES.add(module)
        try:
            _find_cwd_modules(module)
            importlib.import_module(module)
        except Exception as e:
            _IMPORTED_MODULES.discard(module)
            raise EnvModuleError(
                f"{ENV_MODULES_VAR}={os.environ[ENV_MODULES_VAR]!r}: importing {module!r} failed "
                f"({type(e).__name__}: {e})"
            ) from e


def register(
    name: str,
    factory: Callable[..., Any],
    *,
    description: str | None = None,
    overwrite: bool = False,
) -> None:
    """Make ``factory`` trainable as ``--env name`` (CLI, once the registering module is imported: see
    ``MJXRL_ENV_MODULES``) and ``config.resolve(name, ...)`` / ``make(name, **kwargs)`` (API).

    ``factory(**kwargs)`` returns an env object with brax's ``Env`` interface (``reset(key) -> State``,
    ``step(state, action) -> State``, ``action_size``; ``done`` = termination; optional
    ``action_low``/``action_high`` (default [-1, 1]) and ``episode_length`` (default 1000)), e.g. a Brax
    ``PipelineEnv``; its named parameters (each with a default) are the ``env.task`` fields, and a
    ``physics`` parameter receives the ``env.physics`` knobs. An ``MjxEnv`` subclass registers as
    mjxrl's own tasks do (its ``config_cls``, ``physics``). ``description`` is ``mjxrl list``'s line
    (default: the factory's docstring's first line). A name taken (also by a built-in task) raises
    ValueError unless ``overwrite=True``.
    """
    from .external import registered_task

    if not isinstance(name, str) or not name or name != name.strip() or any(c.isspace() for c in name):
        raise ValueError(f"register: env name {name!r} must be a non-empty string without whitespace")
    if name.startswith(EXTERNAL_PREFIXES):
        raise ValueError(
            f"register: env name {name!r} uses a reserved prefix ({', '.join(EXTERNAL_PREFIXES)})"
        )
    if not overwrite and (name in ENVS or name in _REGISTERED):
        kind = "a built-in task" if name in ENVS and name not in _REGISTERED else "already registered"
        raise ValueError(f"register: env {name!r} is {kind}; pass overwrite=True to replace it")
    if isinstance(factory, type) and issubclass(factory, MjxEnv):
        cls = factory
        if description:  # `mjxrl list` shows the class's docstring
            cls = type(
                factory.__name__, (factory,), {"__doc__": description, "__module__": factory.__module__}
            )
    else:
        cls = registered_task(name, factory, description)
    _REGISTERED[name] = cls


def unregister(name: str) -> None:
    """Remove the env ``register`` added as ``name`` (KeyError if there is none)."""
    if name not in _REGISTERED:
        raise KeyError(
            f"no env registered as {name!r} (registered: {', '.join(sorted(_REGISTERED)) or 'none'})"
        )
    del _REGISTERED[name]


def list_envs() -> list[str]:
    """Registered env names, sorted: the suite's and ``register``'s (``brax:``/``playground:`` not listed)."""
    _import_env_modules()
    return sorted(set(ENVS) | set(_REGISTERED))


def env_class(name: str) -> type:
    """The task class registered as ``name`` (ValueError naming the valid envs otherwise).

    ``brax:NAME`` and ``playground:NAME`` (and ``register``'s factories) give an ``external.ExternalTask``
    class: ``config_cls`` (the env's keyword arguments) and ``create(overrides, physics)``.
    """
    _import_env_modules()
    if name in _REGISTERED:
        return _REGISTERED[name]
    if name.startswith("brax:"):
        from .external import brax_task

        return brax_task(name[len("brax:") :])
    if name.startswith("playground:"):
        from .external import playground_task

        return playground_task(name[len("playground:") :])
    if name not in ENVS:
        raise ValueError(
            f"unknown env {name!r}; valid: {', '.join(list_envs())}, or brax:NAME / playground:NAME "
            f"(Brax's and MuJoCo Playground's envs), or an env a module in {ENV_MODULES_VAR} registers"
        )
    module, cls = ENVS[name].split(":")
    return getattr(importlib.import_module(f".{module}", __name__), cls)


def make(name: str, physics: Physics | dict[str, Any] | None = None, **task_overrides: Any) -> Any:
    """Build the raw task ``name`` with task-config overrides and physics knobs (dict or Physics)."""
    cls = env_class(name)
    config = config_from_overrides(cls.config_cls, task_overrides, f"env {name!r} task")
    if isinstance(physics, dict):
        physics = config_from_overrides(Physics, physics, "physics")
    if isinstance(cls, type) and issubclass(cls, MjxEnv):
        return cls(config=config, physics=physics)
    return cls.create(task_overrides, physics)
