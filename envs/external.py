"""Envs from outside mjxrl's suite adapted to its task contract (``base.py``): yours, Brax's, Playground's.

- ``EnvAdapter`` wraps any env object with brax's ``Env`` interface (``reset(key) -> State``,
  ``step(state, action) -> State``, ``action_size``): a Brax ``PipelineEnv``, a MuJoCo Playground
  ``MjxEnv`` (its ``State.data`` becomes ``pipeline_state``), or a user's own object. It supplies what
  mjxrl's trainer reads and such an env may lack: ``action_low``/``action_high`` (the env's own, else
  [-1, 1], Brax's and Playground's convention: their envs rescale to the actuator range themselves),
  ``observation_size``, ``episode_length`` (the env's own, a Brax ``EpisodeWrapper``'s, else 1000),
  ``physics``/``impl`` (MJX's JAX implementation); float32 obs/reward/done/metrics; and ``done`` as
  *termination* only: a step that Brax's ``EpisodeWrapper`` flags ``info["truncation"]`` is not a
  termination (mjxrl's ``TrainingEnv`` applies the time limit, bootstraps from the true final
  observation and auto-resets). Wrappers that reset or batch by themselves are refused.
- ``registered_task``, ``brax_task``, ``playground_task`` build the class that ``envs.env_class``
  returns for a registered factory, ``brax:NAME`` and ``playground:NAME``: its ``config_cls`` is a
  dataclass of the env's keyword arguments (what ``env.task.KEY=VALUE`` may set, validated like a
  built-in task's config) and ``create(overrides, physics)`` builds the adapted env.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import inspect
import math
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .base import Physics, State
from .wrappers import INFO_KEYS

__all__ = [
    "BRAX_BACKENDS",
    "DEFAULT_EPISODE_LENGTH",
    "PLAYGROUND_INSTALL",
    "EnvAdapter",
    "ExternalTask",
    "brax_task",
    "list_brax_envs",
    "list_playground_envs",
    "playground_task",
    "registered_task",
]

#: Brax physics backends ``brax:NAME`` may run on (``env.task.backend``; mjx is the default here).
BRAX_BACKENDS = ("mjx", "generalized", "positional", "spring")
#: Time limit of an external env that names none (Brax's and Playground's trainers' default).
DEFAULT_EPISODE_LENGTH = 1000
#: How to install MuJoCo Playground (PyPI package ``playground``, module ``mujoco_playground``).
PLAYGROUND_INSTALL = "pip install 'mjxrl[playground]' (or: pip install playground)"
#: Physics of an adapted env: MJX's JAX implementation (or pure JAX), MuJoCo's own contact frame.
EXTERNAL_PHYSICS = Physics(impl="jax", faithful_contacts=False)
#: Prefix of the env's own ``info`` keys that ``TrainingEnv`` uses too (brax's EpisodeWrapper's
#: ``steps``): the adapter keeps them as ``env/<key>``.
INNER_PREFIX = "env/"
#: Wrappers that reset or batch envs by themselves (mjxrl auto-resets and vmaps itself).
_REFUSED_WRAPPERS = (
    "AutoResetWrapper",
    "BraxAutoResetWrapper",
    "VmapWrapper",
    "DomainRandomizationVmapWrapper",
    "BraxDomainRandomizationVmapWrapper",
    "EvalWrapper",
)


def _describe_obs(obs: Any) -> str:
    if isinstance(obs, Mapping):
        return "{" + ", ".join(f"{k!r}: {tuple(getattr(v, 'shape', ()))}" for k, v in obs.items()) + "}"
    return type(obs).__name__


def _like(new: Any, old: Any) -> Any:
    """``new`` cast to ``old``'s dtype where both are arrays of one shape."""
    if hasattr(old, "dtype") and hasattr(new, "dtype") and jnp.shape(new) == jnp.shape(old):
        return jnp.asarray(new, old.dtype)
    return new


class EnvAdapter:
    """An env object with brax's ``Env`` interface, made to meet mjxrl's task contract (module doc)."""

    def __init__(
        self,
        env: Any,
        *,
        name: str = "",
        episode_length: int | None = None,
        action_repeat: int = 1,
        action_low: Any = None,
        action_high: Any = None,
    ):
        self.env = env
        self.name = name or type(env).__name__
        self.action_repeat = int(action_repeat)
        if self.action_repeat < 1:
            raise ValueError(f"{self.name}: action_repeat={action_repeat} must be >= 1")
        wrapped_length = None
        inner = env
        while inner is not None and type(inner).__name__.endswith("Wrapper"):
            kind = type(inner).__name__
            if kind in _REFUSED_WRAPPERS:
                raise ValueError(
                    f"{self.name}: is wrapped in {kind}, which resets or batches envs by itself; give mjxrl "
                    "the env without it (mjxrl vmaps the env and adds its own time limit and auto-reset, "
                    "keeping the true final observation); a brax EpisodeWrapper may stay"
                )
            if kind == "EpisodeWrapper" and wrapped_length is None:
                # Its counter advances action_repeat env steps per step; it truncates at episode_length.
                wrapped_length = math.ceil(int(inner.episode_length) / max(int(inner.action_repeat), 1))
            inner = getattr(inner, "env", None)
        own = getattr(env, "episode_length", None)
        if episode_length is None:
            episode_length = wrapped_length
        if episode_length is None and isinstance(own, (int, np.integer)) and not isinstance(own, bool):
            episode_length = int(own)
        self.episode_length = int(episode_length or DEFAULT_EPISODE_LENGTH)
        self.action_size = int(env.action_size)
        low = getattr(env, "action_low", None) if action_low is None else action_low
        high = getattr(env, "action_high", None) if action_high is None else action_high
        shape = (self.action_size,)
        self.action_low = np.broadcast_to(np.asarray(-1.0 if low is None else low, np.float32), shape).copy()
        self.action_high = np.broadcast_to(
            np.asarray(1.0 if high is None else high, np.float32), shape
        ).copy()
        if not np.all(self.action_low < self.action_high):
            raise ValueError(f"{self.name}: action bounds low={self.action_low} high={self.action_high}")
        physics = getattr(env, "physics", None)
        self.physics = physics if isinstance(physics, Physics) else EXTERNAL_PHYSICS
        impl = getattr(env, "impl", None)
        self.impl = impl if isinstance(impl, str) else "jax"
        # Traced once per argument signature (as MjxEnv's reset/step): init, the training chunk's
        # auto-reset and evaluation reuse the jaxpr.
        self._reset = jax.jit(self._reset_impl)
        self._step = jax.jit(self._step_impl)
        self._state_cls = None  # the env's own State class where it is not brax's (Playground's)
        obs = jax.eval_shape(self._reset, jax.random.PRNGKey(0)).obs  # also checks the state (_ours)
        if len(obs.shape) != 1:
            raise ValueError(f"{self.name}: observation of shape {obs.shape}; mjxrl needs a flat vector")
        self.observation_size = int(obs.shape[-1])

    def __getattr__(self, name: str) -> Any:
        if name == "env" or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def __repr__(self) -> str:
        return f"EnvAdapter({self.name})"

    @property
    def backend(self) -> str:
        return getattr(self.env, "backend", "mjx")

    # -- State conversion ---------------------------------------------------------------------------

    def _ours(self, s: Any, prev_info: dict | None = None) -> State:
        """The env's state as a brax State: float32 leaves, ``done`` = termination only."""
        if isinstance(s, State):
            pipeline_state = s.pipeline_state
        elif hasattr(s, "data") and hasattr(s, "obs"):  # Playground's State(data, obs, reward, ...)
            self._state_cls, pipeline_state = type(s), s.data
        else:
            raise TypeError(
                f"{self.name}: reset/step returned a {type(s).__name__}; expected brax's State "
                "(pipeline_state, obs, reward, done, metrics, info) or Playground's (data, obs, ...)"
            )
        if isinstance(s.obs, Mapping) or not hasattr(s.obs, "shape"):
            raise ValueError(
                f"{self.name}: its observation is {_describe_obs(s.obs)}, not one array; mjxrl's learners "
                "take one flat observation vector, so this env is not supported as it is (wrap it so that "
                "reset/step return the array to learn from, e.g. the dict's 'state' entry)"
            )
        info = {(INNER_PREFIX + k if k in INFO_KEYS else k): v for k, v in s.info.items()}
        done = jnp.asarray(s.done, jnp.float32)
        if "truncation" in info:  # brax's EpisodeWrapper: done at its time limit is no termination
            done = done * (1.0 - jnp.asarray(info["truncation"], jnp.float32))
        for key, old in (prev_info or {}).items():  # keep the info leaves' dtypes (a scan carries them)
            if key in info and jax.tree.structure(info[key]) == jax.tree.structure(old):
                info[key] = jax.tree.map(_like, info[key], old)
        return State(
            pipeline_state=pipeline_state,
            obs=jnp.asarray(s.obs, jnp.float32),
            reward=jnp.asarray(s.reward, jnp.float32),
            done=done,
            metrics={k: jnp.asarray(v, jnp.float32) for k, v in s.metrics.items()},
            info=info,
        )

    def _theirs(self, state: State) -> Any:
        """Our State as the env's own: its info keys back under their names, Playground's ``data``."""
        n = len(INNER_PREFIX)
        info = {
            (k[n:] if k.startswith(INNER_PREFIX) and k[n:] in INFO_KEYS else k): v
            for k, v in state.info.items()
        }
        if self._state_cls is None:
            return state.replace(info=info)
        return self._state_cls(
            data=state.pipeline_state,
            obs=state.obs,
            reward=state.reward,
            done=state.done,
            metrics=dict(state.metrics),
            info=info,
        )

    # -- The task contract ----------------------------------------------------------------------------

    def _reset_impl(self, key: jax.Array) -> State:
        return self._ours(self.env.reset(key))

    def _step_impl(self, state: State, action: jax.Array) -> State:
        theirs = self._theirs(state)
        if self.action_repeat == 1:
            nxt = self.env.step(theirs, action)
            reward = nxt.reward
        else:  # as brax's EpisodeWrapper: repeat the action, sum the rewards, keep the last state

            def body(s, _):
                n = self.env.step(s, action)
                return n, jnp.asarray(n.reward, jnp.float32)

            nxt, rewards = jax.lax.scan(body, theirs, None, length=self.action_repeat)
            reward = jnp.sum(rewards)
        ours = self._ours(nxt, state.info)
        ours = ours.replace(reward=jnp.asarray(reward, jnp.float32))
        # Metrics an outer wrapper added at reset (brax's EvalWrapper) are carried, ours win.
        extra = {k: v for k, v in state.metrics.items() if k not in ours.metrics}
        return ours.replace(metrics={**extra, **ours.metrics}) if extra else ours

    def reset(self, key: jax.Array) -> State:
        return self._reset(key)

    def step(self, state: State, action: jax.Array) -> State:
        return self._step(state, action)

    @property
    def dt(self) -> float:
        return float(getattr(self.env, "dt", 0.0)) * self.action_repeat


class ExternalTask:
    """Base of the classes ``envs.env_class`` returns for envs outside mjxrl's suite (module doc)."""

    #: Dataclass of the env's keyword arguments (``env.task.KEY=VALUE``).
    config_cls: ClassVar[type]
    #: Whether the env takes ``env.physics`` knobs (a factory with a ``physics`` parameter does).
    takes_physics: ClassVar[bool] = False
    #: The name the env is trained as (``--env``).
    env_name: ClassVar[str] = ""

    @classmethod
    def build(cls, overrides: dict[str, Any], physics: Physics | None) -> Any:
        raise NotImplementedError

    @classmethod
    def create(cls, overrides: dict[str, Any], physics: Physics | None = None) -> EnvAdapter:
        """The adapted env with the given ``env.task`` overrides (only those: the rest stay the env's own)."""
        if physics is not None and physics != Physics() and not cls.takes_physics:
            raise ValueError(
                f"env {cls.env_name!r} takes no env.physics knobs or env.physics_preset (they configure "
                "mjxrl's own MJX tasks); set its own options with env.task.KEY=VALUE"
            )
        env = cls.build(dict(overrides), physics)
        if isinstance(env, EnvAdapter) or _is_mjxrl_task(env):
            return env
        return EnvAdapter(env, name=cls.env_name)


def _is_mjxrl_task(env: Any) -> bool:
    from .base import MjxEnv

    return isinstance(env, MjxEnv)


def _field(default: Any) -> Any:
    if getattr(type(default), "__hash__", None) is None:  # list, dict, set: a fresh copy per config
        return dataclasses.field(default_factory=lambda d=default: copy.deepcopy(d))
    return dataclasses.field(default=default)


def _config_class(
    name: str, params: dict[str, Any], doc: str, check: Callable[[Any], None] | None = None
) -> type:
    """A frozen dataclass ``name`` with one field per ``params`` item (its default); ``check(self)``
    runs after construction (raise ValueError to refuse a value)."""
    fields = [(key, Any, _field(default)) for key, default in params.items()]
    ns = {"__doc__": doc}
    if check is not None:
        ns["__post_init__"] = lambda self: check(self)
    return dataclasses.make_dataclass(name, fields, frozen=True, namespace=ns)


def _keyword_defaults(fn: Callable, skip: tuple[str, ...] = ()) -> tuple[dict[str, Any], list[str], bool]:
    """``(defaults, required, takes_physics)`` of ``fn``'s named parameters (``*args``/``**kwargs``
    and ``skip`` left out)."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return {}, [], False
    defaults, required, physics = {}, [], False
    for p in sig.parameters.values():
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) or p.name in ("self", *skip):
            continue
        if p.name == "physics":
            physics = True
            continue
        if p.default is p.empty:
            required.append(p.name)
        else:
            defaults[p.name] = p.default
    return defaults, required, physics


def _first_line(doc: str | None) -> str:
    for line in (doc or "").strip().splitlines():
        line = line.strip().lstrip("#").strip()
        if line:
            return line
    return ""


# -- Your own envs ------------------------------------------------------------------------------------


def registered_task(name: str, factory: Callable[..., Any], description: str | None = None) -> type:
    """The task class of ``envs.register(name, factory)`` (a factory that is not an MjxEnv subclass).

    Every named parameter of ``factory`` except ``physics`` must have a default: it becomes an
    ``env.task`` field. A ``physics`` parameter receives the ``env.physics`` knobs (a ``Physics``).
    """
    if not callable(factory):
        raise TypeError(
            f"register({name!r}, ...): the factory must be callable (kwargs -> env), not {factory!r}"
        )
    defaults, required, takes_physics = _keyword_defaults(factory)
    if required:
        raise ValueError(
            f"register({name!r}, ...): every parameter of the factory must have a default (they are the "
            f"env.task fields); {', '.join(required)} has none"
        )
    where = f"{getattr(factory, '__module__', '?')}.{getattr(factory, '__qualname__', repr(factory))}"
    text = description or _first_line(getattr(factory, "__doc__", None)) or f"user env ({where})"

    def build(cls, overrides, physics):
        if cls.takes_physics:
            overrides["physics"] = physics if physics is not None else Physics()
        return factory(**overrides)

    return type(
        f"Registered_{name}",
        (ExternalTask,),
        {
            "__doc__": text,
            "config_cls": _config_class(f"{name}_config", defaults, f"env.task fields of {name} ({where})"),
            "takes_physics": takes_physics,
            "env_name": name,
            "factory": staticmethod(factory),
            "build": classmethod(build),
        },
    )


# -- Brax -------------------------------------------------------------------------------------------


def _brax_registry() -> dict[str, Any]:
    from brax import envs as brax_envs

    return dict(getattr(brax_envs, "_envs", {}))


def list_brax_envs() -> list[str]:
    """The Brax envs of the installed brax, as ``brax:NAME``."""
    return [f"brax:{n}" for n in sorted(_brax_registry())]


def _check_backend(config: Any) -> None:
    if config.backend not in BRAX_BACKENDS:
        raise ValueError(f"env.task.backend={config.backend!r}; valid: {', '.join(BRAX_BACKENDS)}")


@functools.cache
def brax_task(short: str) -> type:
    """The task class of ``brax:SHORT``: ``brax.envs.get_environment(SHORT, backend=..., **env.task)``."""
    registry = _brax_registry()
    if short not in registry:
        raise ValueError(f"unknown Brax env 'brax:{short}'; valid: {', '.join(list_brax_envs())}")
    target = registry[short]
    defaults, _, _ = _keyword_defaults(target.__init__ if isinstance(target, type) else target)
    defaults["backend"] = "mjx"  # brax's own default is 'generalized'; MJX is what mjxrl is built on
    defaults.setdefault("n_frames", None)  # None: the env's own (PipelineEnv's n_frames)
    name = f"brax:{short}"

    def build(cls, overrides, physics):
        from brax import envs as brax_envs

        if overrides.get("n_frames") is None:
            overrides.pop("n_frames", None)
        overrides.setdefault("backend", "mjx")
        return brax_envs.get_environment(short, **overrides)

    return type(
        f"Brax_{short}",
        (ExternalTask,),
        {
            "__doc__": f"Brax's {short} ({getattr(target, '__name__', short)}), through mjxrl's adapter",
            "config_cls": _config_class(
                f"brax_{short}_config",
                defaults,
                f"Keyword arguments of brax's {short} env (backend: {', '.join(BRAX_BACKENDS)})",
                _check_backend,
            ),
            "env_name": name,
            "build": classmethod(build),
        },
    )


# -- MuJoCo Playground -------------------------------------------------------------------------------


def _playground_registry():
    try:
        from mujoco_playground import registry
    except ImportError as e:
        raise ValueError(
            f"playground:NAME envs need MuJoCo Playground, which is not installed here ({e}); "
            f"install it with: {PLAYGROUND_INSTALL}"
        ) from None
    return registry


def list_playground_envs() -> list[str]:
    """MuJoCo Playground's envs as ``playground:NAME`` (ValueError saying how to install it if absent)."""
    return [f"playground:{n}" for n in _playground_registry().ALL_ENVS]


def _flatten(overrides: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in overrides.items():
        if isinstance(value, Mapping):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _check_playground(config: Any) -> None:
    impl = getattr(config, "impl", "jax")
    if impl not in ("jax", None):
        raise ValueError(
            f"env.task.impl={impl!r}: mjxrl runs Playground envs on MJX's JAX implementation only "
            "(env.task.impl=jax, the default here)"
        )


@functools.cache
def playground_task(short: str) -> type:
    """The task class of ``playground:SHORT``: ``mujoco_playground.registry.load(SHORT,
    config_overrides=...)`` with the ``env.task`` overrides (nested tables as dotted keys), on MJX's
    JAX implementation."""
    registry = _playground_registry()
    if short not in registry.ALL_ENVS:
        valid = ", ".join(f"playground:{n}" for n in registry.ALL_ENVS)
        raise ValueError(f"unknown MuJoCo Playground env 'playground:{short}'; valid: {valid}")
    config = registry.get_default_config(short)
    defaults = {k: (v.to_dict() if hasattr(v, "to_dict") else v) for k, v in config.items()}
    if "impl" in defaults:
        defaults["impl"] = "jax"  # Playground's default is warp; its warp sizing is not mapped here
    name = f"playground:{short}"

    def build(cls, overrides, physics):
        if "impl" in defaults:
            overrides.setdefault("impl", "jax")
        env = _playground_registry().load(short, config_overrides=_flatten(overrides) or None)
        cfg = getattr(env, "_config", None)
        length = getattr(cfg, "episode_length", None) if cfg is not None else None
        repeat = int(getattr(cfg, "action_repeat", 1) or 1) if cfg is not None else 1
        episode = math.ceil(int(length) / repeat) if length else None
        return EnvAdapter(env, name=name, episode_length=episode, action_repeat=repeat)

    return type(
        f"Playground_{short}",
        (ExternalTask,),
        {
            "__doc__": f"MuJoCo Playground's {short}, through mjxrl's adapter",
            "config_cls": _config_class(
                f"playground_{short}_config",
                defaults,
                f"MuJoCo Playground's config of {short}",
                _check_playground,
            ),
            "env_name": name,
            "build": classmethod(build),
        },
    )
