"""Typed, frozen run configuration; TOML presets; ``--set a.b=c`` overrides; strict keys and values.

Composition order (later wins): dataclass defaults <- ``configs/env/<env>.toml`` <-
``configs/algo/<algo>.toml`` <- the env preset's ``[tuned.<algo>]`` table <- ``--config FILE`` <- ``--set``.
Every field carries its help text in ``metadata["help"]``; ``describe()`` renders them for ``--help``.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import json
import math
import os
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, get_origin, get_type_hints

from .algos.base import LearnerConfig
from .algos.sac import SACConfig
from .envs import PHYSICS_PRESETS, Physics
from .schema import ConfigError, _f, choices_of

__all__ = ["ConfigError", "Config", "LearnerConfig", "_f", "resolve", "to_dict"]


@dataclass(frozen=True)
class EnvConfig:
    """Which task, how many copies per seed, and its physics."""

    name: str = _f("point", "registered env name (`mjxrl list` shows them)")
    num_envs: int = _f(
        1, "envs stepped in parallel per seed (1 = thesis protocol; >1 = wall-clock mode)", minimum=1
    )
    episode_length: int = _f(0, "time limit in env steps (0 = the task's own, 1000 for gym tasks)", minimum=0)
    physics_preset: str = _f(
        "faithful", "named physics preset applied before env.physics.*", choices=tuple(PHYSICS_PRESETS)
    )
    physics: Physics = _f(
        Physics(), "physics knobs (solver, iterations, ls_iterations, cone, disable_eulerdamp)"
    )
    task: dict = _f({}, "task-config overrides, e.g. env.task.ctrl_cost_weight=0.01 (validated by the task)")
    normalize_obs: bool = _f(
        False,
        "learn and act on running-mean/std normalised observations (stats in the learner state, "
        "checkpointed, used by evaluation and exported policies); off in the thesis presets",
    )
    normalize_obs_clip: float = _f(
        10.0, "normalised observations are clipped to +-this (0 = no clip; env.normalize_obs)", minimum=0.0
    )


@dataclass(frozen=True)
class BufferConfig:
    """Device-resident replay buffer, one ring per seed."""

    capacity: int = _f(1_000_000, "transitions kept per seed (ring; oldest overwritten)", minimum=1)
    sampler: str = _f(
        "uniform",
        "how mini-batches are drawn: uniform, ere (emphasise recent experience), per (prioritised), exp",
        choices=("uniform", "ere", "per", "exp"),
    )
    batch_size: int = _f(256, "mini-batch size of every gradient update", minimum=1)
    ere_eta0: float = _f(
        0.995,
        "ERE: initial (and maximal-emphasis) eta_0 (Table 3.1)",
        minimum=0.0,
        maximum=1.0,
        vmappable=True,
    )
    ere_c_min: int = _f(5000, "ERE: smallest sampling window c_min (section 3.4.4)", minimum=1)
    ere_window: str = _f(
        "capacity",
        "ERE: N in eq. 3.7 is the buffer capacity (thesis) or its current size",
        choices=("capacity", "size"),
    )
    ere_adaptive: bool = _f(True, "ERE: adapt eta to the training-return improvement (Algorithm 2)")
    ere_horizon: int = _f(
        500_000, "ERE: env steps back to which the return improvement is measured", minimum=1
    )
    ere_phase_updates: int = _f(1000, "ERE: K of the update phase before the first episode ends", minimum=1)
    per_beta1: float = _f(
        0.4, "PER: priority exponent beta1 (alpha in Schaul et al.)", minimum=0.0, vmappable=True
    )
    per_beta2: float = _f(
        0.4, "PER: importance-weight exponent beta2 (beta in Schaul et al.)", minimum=0.0, vmappable=True
    )
    per_eps: float = _f(1e-6, "PER: priority = |TD error| + per_eps", minimum=0.0)
    per_structure: str = _f(
        "sumtree",
        "PER: sum-tree (O(B log N)) or flat cumulative sum (O(N)) per draw",
        choices=("sumtree", "flat"),
    )
    per_weights: str = _f(
        "max",
        "PER: importance weights (1/(N P(i)))^beta2 divided by their buffer maximum (max; Schaul et al.) "
        "or as eq. 3.5 writes them (eq3.5)",
        choices=("max", "eq3.5"),
    )
    exp_lambda: float = _f(
        5e-6, "EXP: rate lambda of the exponential recency density (eq. 3.6)", minimum=0.0, vmappable=True
    )
    next_obs: str = _f(
        "stored",
        "stored: every row keeps obs and next_obs; shared: one observation ring that a row's obs and "
        "next_obs index (about half the memory for large observations, same samples)",
        choices=("stored", "shared"),
    )
    obs_ring_extra: float = _f(
        0.125,
        "shared next_obs: ring rows beyond capacity, as a fraction of it (room for the reset "
        "observations of episodes; too small stops the run with a clear error)",
        minimum=0.0,
    )


@dataclass(frozen=True)
class TrainConfig:
    """Run length, evaluation and logging."""

    seed: int = _f(0, "seed of the first run; seeds are seed, seed+1, ...", minimum=0)
    num_seeds: int = _f(1, "independent runs vmapped in one program", minimum=1)
    num_env_steps: int = _f(300_000, "env steps per seed (all num_envs counted)", minimum=1)
    eval_interval: int = _f(5_000, "env steps between evaluations (deterministic policy)", minimum=1)
    eval_episodes: int = _f(10, "episodes per evaluation", minimum=1)
    qbias_episodes: int = _f(
        3,
        "further episodes per evaluation, of the stochastic policy, for the Q-bias diagnostics (REDQ's "
        "code: 1,000 pairs, the first qbias_cutoff of each episode); 0 = no diagnostics",
        minimum=0,
    )
    qbias_cutoff: int = _f(
        350, "the first this many steps of each Q-bias episode enter the diagnostics (REDQ's code)", minimum=1
    )
    log_interval: int = _f(
        1_000, "env steps per compiled chunk: one train.csv row and progress line", minimum=1
    )
    checkpoint_interval: int = _f(
        50_000,
        "env steps between checkpoints of the whole train state (at the first chunk end past each "
        "multiple; 0 = only at the end)",
        minimum=0,
    )
    tensorboard: bool = _f(False, "also write TensorBoard events (needs tensorboardX)")
    video_interval: int = _f(
        0,
        "render one episode of the deterministic policy (seed index 0) every this many env steps to "
        "RUN_DIR/videos/ (headless GL; skipped with one warning if none); 0 = no videos",
        minimum=0,
    )
    wandb: str = _f(
        "",
        "also log to Weights & Biases, this project (needs wandb: pip install 'mjxrl[wandb]'); "
        "empty = off; the run's files are written either way",
    )
    wandb_mode: str = _f(
        "online",
        "W&B mode: online, or offline (no network; `wandb sync RUN_DIR/wandb/offline-run-*` later)",
        choices=("online", "offline"),
    )
    devices: int = _f(
        0,
        "devices to shard the seed (x sweep point) axis over; 0 = the most local devices that divide "
        "the number of vmapped entries; results do not depend on it",
        minimum=0,
    )
    matmul_precision: str = _f(
        "default", "jax matmul precision", choices=("default", "high", "highest", "bfloat16", "tensorfloat32")
    )
    xla_command_buffers: str = _f(
        "off",
        "GPU: run XLA while/conditional loops (MJX's solver and line search) as CUDA-graph command "
        "buffers, so their predicates stay on the device (XLA_FLAGS --xla_gpu_enable_command_buffer "
        "with WHILE,CONDITIONAL); per process, set before the first device use; changes no arithmetic",
        choices=("off", "on"),
    )
    background_compile: str = _f(
        "auto",
        "compile the evaluation program in a background thread while the first chunks compile and run "
        "(off: at the first evaluation; auto: on unless jax's backend is the CPU, where the compile "
        "competes with the chunks for the same cores); results do not depend on it",
        choices=("auto", "on", "off"),
    )


@dataclass(frozen=True)
class Config:
    """A whole run: ``Config.from_preset(env=..., algo=..., ...)`` builds one as ``mjxrl train`` does."""

    env: EnvConfig = _f(EnvConfig(), "environment")
    algo: LearnerConfig = _f(SACConfig(), "learner: the config of the algo preset's learner (by algo.name)")
    buffer: BufferConfig = _f(BufferConfig(), "replay buffer")
    train: TrainConfig = _f(TrainConfig(), "run length, evaluation, logging")

    @classmethod
    def from_preset(
        cls,
        env: str | None = None,
        algo: str | None = None,
        *,
        files: Sequence[str] = (),
        overrides: dict[str, Any] | None = None,
    ) -> Config:
        """The resolved config of ``mjxrl train --env env --algo algo`` (presets, then ``files`` as
        ``--config``), with ``overrides`` on top as ``--set`` would put them: dotted keys
        (``{"train.num_seeds": 4}``) or section dicts (``{"algo": {"tau": 0.01}}``), values as Python
        values. Validated; ConfigError names what is wrong and what is valid."""
        return resolve(env, algo, files=list(files), extra=_overrides(overrides))

    @classmethod
    def from_toml(cls, path: str, env: str | None = None, algo: str | None = None) -> Config:
        """The config of a TOML file (as ``--config path``; its ``env.name``/``algo.name`` unless given)."""
        return cls.from_preset(env, algo, files=[path])

    @classmethod
    def from_json(cls, path: str) -> Config:
        """The config a run wrote (``RUN_DIR/config.json``, or the directory itself)."""
        if os.path.isdir(path):
            path = os.path.join(path, "config.json")
        try:
            with open(path) as f:
                raw = json.load(f)
        except (OSError, ValueError) as e:
            raise ConfigError(f"{path}: cannot read a config ({e})") from None
        if not isinstance(raw, dict):
            raise ConfigError(f"{path}: not an mjxrl config (expected a JSON object)")
        return resolve(extra=raw)

    def replace(self, overrides: dict[str, Any]) -> Config:
        """This config with ``overrides`` (as in ``from_preset``) on top, validated again; its other
        values stay as they are: ``cfg.replace({"algo.tau": 0.01})``."""
        return resolve(extra=merge(to_dict(self), _overrides(overrides)))

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    def to_json(self) -> str:
        return to_json(self)


def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)  # (each class's own module resolves its annotations)


def _coerce(value: Any, typ: Any, where: str) -> Any:
    """Coerce a TOML/CLI value to the field type, or raise ConfigError."""
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}={value!r} is not a boolean (true/false)")
    if typ is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}={value!r} is not an integer")
        if isinstance(value, float) and value.is_integer():
            return int(value)
        try:
            return int(str(value).replace("_", "")) if not isinstance(value, int) else value
        except ValueError:
            raise ConfigError(f"{where}={value!r} is not an integer") from None
    if typ is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}={value!r} is not a number")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}={value!r} is not a number") from None
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}={value!r} is not a string")
        return value
    if typ is tuple or get_origin(typ) is tuple:
        if isinstance(value, str):
            value = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}={value!r} is not a list, e.g. 256,256")
        return tuple(_coerce(v, int, f"{where}[{i}]") for i, v in enumerate(value))
    if typ is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}={value!r} is not a table")
        return dict(value)
    return value


def learner_classes() -> dict[str, type]:
    """Every registered learner's config dataclass, by learner name (``mjxrl.algos``)."""
    from . import algos

    return {name: learner.config_cls for name, learner in sorted(algos.learners().items())}


def _section_classes(typ: type) -> list[type]:
    """The dataclasses a section of type ``typ`` can hold: the algo section any learner's config."""
    return list(learner_classes().values()) if typ is LearnerConfig else [typ]


def _section_class(typ: type, raw: dict[str, Any]) -> type:
    """The dataclass of a section: for ``algo``, the config of the learner its preset names."""
    if typ is not LearnerConfig:
        return typ
    from . import algos

    try:
        return algos.learner_of(raw.get("name", LearnerConfig.name)).config_cls
    except ValueError as e:
        raise ConfigError(f"algo.name: {e}") from None


def _field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def _sections_with(name: str) -> list[str]:
    """The top-level sections (env, algo, buffer, train) that have a field ``name``."""
    return [
        section
        for section, typ in _hints(Config).items()
        if dataclasses.is_dataclass(typ) and any(name in _field_names(c) for c in _section_classes(typ))
    ]


def _same(value: Any, default: Any) -> bool:
    """Whether a raw (TOML/JSON) ``value`` is the field default ``default`` (NaN equals NaN)."""
    try:
        if isinstance(default, float) and not isinstance(value, bool):
            v = float(value)
            return v == default or (math.isnan(v) and math.isnan(default))
        if isinstance(default, tuple):
            return tuple(value) == default
    except (TypeError, ValueError):
        return False
    return value == default


def _drop_other_learners_defaults(cls: type, raw: dict[str, Any], prefix: str) -> dict[str, Any]:
    """``raw`` without the fields of OTHER learners' configs that hold those learners' defaults.

    Run directories written before every learner had its own config dataclass hold one union of
    all learners' fields (``config.json``, checkpoints); those fields had no effect on this
    learner, so they are dropped. Setting one to another value is an error that names its learner.
    """
    mine, out = _field_names(cls), {}
    for key, value in raw.items():
        owners = [c for c in learner_classes().values() if key not in mine and key in _field_names(c)]
        if not owners:
            out[key] = value
            continue
        default = next(f for f in dataclasses.fields(owners[0]) if f.name == key).default
        if _same(value, default):
            continue
        raise ConfigError(
            f"{prefix}{key}={value!r} is a field of the {', '.join(c.learner for c in owners)} learner(s); "
            f"{prefix}name={raw.get('name', cls.name)!r} is a preset of the {cls.learner} learner, which has "
            f"no such field (valid: {', '.join(sorted(mine))})"
        )
    return out


def without_other_learners_defaults(raw: dict[str, Any]) -> dict[str, Any]:
    """A whole raw config dict (e.g. an earlier version's ``config.json``) without the algo fields
    of other learners that hold those learners' defaults (what ``resolve`` drops too); any other
    value is kept, so that comparing it with a resolved config still shows it."""
    algo = raw.get("algo")
    if not isinstance(algo, dict):
        return raw
    try:
        cls = _section_class(LearnerConfig, algo)
    except ConfigError:
        return raw
    mine, kept = _field_names(cls), {}
    for key, value in algo.items():
        owners = [c for c in learner_classes().values() if key not in mine and key in _field_names(c)]
        default = (
            next((f.default for f in dataclasses.fields(owners[0]) if f.name == key), None)
            if owners
            else None
        )
        if not owners or not _same(value, default):
            kept[key] = value
    return {**raw, "algo": kept}


def _build(cls: type, raw: dict[str, Any], prefix: str) -> Any:
    """Build dataclass ``cls`` from a nested dict, strictly (unknown keys and bad values raise)."""
    if issubclass(cls, LearnerConfig):
        raw = _drop_other_learners_defaults(cls, raw, prefix)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        names = ", ".join(f"{prefix}{u}" for u in unknown)
        guesses = []
        for u in unknown:  # misplaced (a field of another section), else the closest spelling here
            moved = [f"{sec}.{u}" for sec in _sections_with(u) if f"{sec}." != prefix]
            guesses += moved or [f"{prefix}{c}" for c in difflib.get_close_matches(u, list(fields), n=1)]
        hint = f" (did you mean {', '.join(guesses)}?)" if guesses else ""
        raise ConfigError(
            f"unknown config key(s) {names}{hint}; valid in {prefix or 'top level'}: {', '.join(fields)}"
        )
    hints = _hints(cls)
    kwargs = {}
    for name, value in raw.items():
        typ, where = hints[name], f"{prefix}{name}"
        if dataclasses.is_dataclass(typ):
            if not isinstance(value, dict):
                raise ConfigError(f"{where} is a section; set its fields, e.g. {where}.<field>=...")
            kwargs[name] = _build(_section_class(typ, value), value, f"{where}.")
            continue
        if typ is dict and name == "task":  # free-form: validated by the task when built
            kwargs[name] = _coerce(value, dict, where)
            continue
        value = _coerce(value, typ, where)
        meta = fields[name].metadata
        choices = choices_of(meta)
        if choices and value not in choices:
            raise ConfigError(f"{where}={value!r}; valid: {', '.join(map(str, choices))}")
        if isinstance(value, float) and not math.isfinite(value):
            allowed = meta.get("nonfinite", ())
            if str(value) not in allowed:
                means = f" (only {' or '.join(allowed)} has a meaning here)" if allowed else ""
                raise ConfigError(f"{where}={value} is not a finite number{means}")
            kwargs[name] = value
            continue
        if meta.get("integral") and not float(value).is_integer():
            raise ConfigError(
                f"{where}={value:g} must be a whole number (e.g. {math.floor(value):g} or "
                f"{math.ceil(value):g})"
            )
        if meta.get("minimum") is not None and isinstance(value, (int, float)):
            if value < meta["minimum"]:
                raise ConfigError(f"{where}={value} must be >= {meta['minimum']}")
        if meta.get("maximum") is not None and isinstance(value, (int, float)) and value > meta["maximum"]:
            raise ConfigError(f"{where}={value} must be <= {meta['maximum']}")
        kwargs[name] = value
    return cls(**kwargs)


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; ``over`` wins. ``env.task`` tables merge key by key too."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _dotted(key: str, value: Any) -> dict[str, Any]:
    """``("train.num_seeds", 4)`` -> ``{"train": {"num_seeds": 4}}`` (the value as given, not parsed)."""
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"override key {key!r}: expected section.field, e.g. train.num_seeds")
    out: dict[str, Any] = value
    for part in reversed(parts):
        out = {part: out}
    return out


def _overrides(overrides: dict[str, Any] | None) -> dict[str, Any]:
    """``{"train.num_seeds": 4, "algo": {"tau": 0.01}}`` as one nested dict."""
    if overrides is not None and not isinstance(overrides, dict):
        raise ConfigError(f"overrides={overrides!r}: give a dict, e.g. {{'train.num_seeds': 4}}")
    out: dict[str, Any] = {}
    for key, value in (overrides or {}).items():
        out = merge(out, _dotted(str(key), value))
    return out


def parse_set(item: str) -> dict[str, Any]:
    """``"a.b.c=v"`` -> ``{"a": {"b": {"c": v}}}`` with ``v`` parsed as TOML when possible."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value, e.g. algo.actor_lr=1e-3")
    key, text = item.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text
    return nest({key: value})


def nest(flat: dict[str, Any]) -> dict[str, Any]:
    """``{"a.b": 1, "a.c": 2}`` -> ``{"a": {"b": 1, "c": 2}}``."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def _preset(kind: str, name: str) -> dict[str, Any]:
    """``configs/<kind>/<name>.toml`` as a dict ({} if absent); ``extends = "other"`` layers it on another."""
    res = importlib.resources.files("mjxrl.configs").joinpath(kind, f"{name}.toml")
    if not res.is_file():
        return {}
    raw = tomllib.loads(res.read_text())
    raw.pop("learner", None)  # an algo preset's learner: read by mjxrl.algos.learner_of
    parent = raw.pop("extends", None)
    return merge(_preset(kind, parent), raw) if parent else raw


def preset_summary(kind: str, name: str) -> str:
    """The first sentence of ``configs/<kind>/<name>.toml``'s header comment, up to its first ": "
    (what the preset is, without its settings): ``mjxrl list``'s one line per algo. "" if none."""
    res = importlib.resources.files("mjxrl.configs").joinpath(kind, f"{name}.toml")
    if not res.is_file():
        return ""
    words = []
    for line in res.read_text().splitlines():
        if not line.startswith("#"):
            break
        words.append(line.lstrip("#").strip())
    text = " ".join(w for w in words if w)
    text = re.split(r"(?<!\bal)\. |: |, which ", text, maxsplit=1)[0]  # (not at "et al. 2018")
    return text.rstrip(".")


def preset_exists(kind: str, name: str) -> bool:
    """Whether ``configs/<kind>/<name>.toml`` ships with the package."""
    return importlib.resources.files("mjxrl.configs").joinpath(kind, f"{name}.toml").is_file()


def load_toml(path: str, flag: str = "--config") -> dict[str, Any]:
    """Read a user TOML file (given as ``flag``), turning IO and syntax problems into ConfigError."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{flag} {path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{flag} {path}: is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{flag} {path}: not valid TOML ({e})") from None


def resolve(
    env: str | None = None,
    algo: str | None = None,
    files: list[str] | None = None,
    sets: list[str] | None = None,
    extra: dict[str, Any] | None = None,
) -> Config:
    """Compose presets, files and overrides into a validated ``Config``."""
    from . import algos
    from .envs import env_class

    user: dict[str, Any] = {}
    for path in files or []:
        user = merge(user, load_toml(path))
    for item in sets or []:
        user = merge(user, parse_set(item))
    user = merge(user, extra or {})
    for name, typ in _hints(Config).items():  # e.g. `--set algo=td3` or `algo = "td3"` in a file
        if name in user and dataclasses.is_dataclass(typ) and not isinstance(user[name], dict):
            flag = f" (or --{name} NAME)" if name in ("env", "algo") else ""
            raise ConfigError(
                f"{name}={user[name]!r}: {name} is a section; set its fields, e.g. {name}.<field>=...{flag}"
            )
    env = env or user.get("env", {}).get("name") or EnvConfig.name
    algo = algo or user.get("algo", {}).get("name") or LearnerConfig.name
    try:  # a built-in, registered (envs.register, MJXRL_ENV_MODULES), brax:NAME or playground:NAME env
        env_cls = env_class(env)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if algo not in algos.list_algos():
        raise ConfigError(f"unknown algo {algo!r}; valid: {', '.join(algos.list_algos())}")
    raw: dict[str, Any] = {}
    env_preset = _preset("env", env)
    tuned = env_preset.pop("tuned", {}).get(algo, {})  # the env's [tuned.ALGO] table, for this algo only
    for layer in (env_preset, _preset("algo", algo), tuned, user):
        raw = merge(raw, layer)
    raw = merge(raw, {"env": {"name": env}, "algo": {"name": algo}})
    env_raw = raw.get("env", {})
    preset = env_raw.get("physics_preset", EnvConfig.physics_preset)
    if preset not in PHYSICS_PRESETS:
        raise ConfigError(f"env.physics_preset={preset!r}; valid: {', '.join(PHYSICS_PRESETS)}")
    env_raw["physics"] = merge(PHYSICS_PRESETS[preset], env_raw.get("physics", {}))
    raw["env"] = env_raw
    cfg = _build(Config, raw, "")
    if not getattr(env_cls, "takes_physics", True) and cfg.env.physics != Physics():
        raise ConfigError(
            f"env {env!r} takes no env.physics knobs or env.physics_preset (they configure mjxrl's own MJX "
            "tasks); set its own options with env.task.KEY=VALUE"
        )
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    """Cross-field checks; ConfigError names the fields and what is valid."""
    from .envs import config_from_overrides, env_class

    try:
        cfg.env.physics.validate()
    except ValueError as e:
        raise ConfigError(f"env.{e}") from None
    try:
        config_from_overrides(env_class(cfg.env.name).config_cls, cfg.env.task, f"env.task ({cfg.env.name})")
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e)) from None
    _check_task_finite(cfg, env_class(cfg.env.name).config_cls())
    t = cfg.train
    steps_per_chunk = cfg.env.num_envs
    if t.log_interval % steps_per_chunk:
        raise ConfigError(
            f"train.log_interval={t.log_interval} must be a multiple of env.num_envs={cfg.env.num_envs}"
        )
    if t.eval_interval % t.log_interval:
        raise ConfigError(
            f"train.eval_interval={t.eval_interval} must be a multiple of train.log_interval={t.log_interval}"
        )
    if t.num_env_steps % t.log_interval:
        raise ConfigError(
            f"train.num_env_steps={t.num_env_steps} must be a multiple of "
            f"train.log_interval={t.log_interval} "
            f"(e.g. {max(t.log_interval, (t.num_env_steps // t.log_interval) * t.log_interval)})"
        )
    if cfg.env.num_envs > cfg.buffer.capacity:
        raise ConfigError(
            f"env.num_envs={cfg.env.num_envs} exceeds buffer.capacity={cfg.buffer.capacity}: one step's "
            "transitions must fit in the buffer"
        )
    cfg.algo.check()  # the learner's own cross-field checks (and its target reduction's)


def short_run_warnings(cfg: Config) -> list[str]:
    """What a run shorter than its start-up or evaluation intervals will not do (``mjxrl train`` and
    ``mjxrl sweep`` print these as warnings before they compile)."""
    t, a = cfg.train, cfg.algo
    steps = f"train.num_env_steps={t.num_env_steps:,}"
    out = []
    if t.num_env_steps <= a.warmup_steps:
        out.append(
            f"{steps} <= algo.warmup_steps={a.warmup_steps:,}: every action of the run is uniformly "
            "random (the policy never acts while collecting)"
        )
    if t.num_env_steps < a.update_after:
        out.append(
            f"{steps} < algo.update_after={a.update_after:,}: no gradient update happens, so the "
            "evaluated policy is the untrained initial one"
        )
    if t.num_env_steps < t.eval_interval:
        out.append(
            f"{steps} < train.eval_interval={t.eval_interval:,}: the only evaluation is the final one "
            f"at {t.num_env_steps:,} env steps"
        )
    return out


def _nonfinite(value: Any) -> set[str]:
    """The non-finite floats in ``value`` (a number or a list of numbers), as strings."""
    items = value if isinstance(value, (list, tuple)) else [value]
    return {str(float(v)) for v in items if isinstance(v, float) and not math.isfinite(v)}


def _check_task_finite(cfg: Config, defaults: Any) -> None:
    """``env.task.*`` overrides may hold NaN/inf only where the task's own default does (e.g. the
    open upper end of hopper's ``healthy_z_range``)."""
    for key, value in cfg.env.task.items():
        bad = _nonfinite(value) - _nonfinite(getattr(defaults, key, None))
        if bad:
            raise ConfigError(
                f"env.task.{key}={value!r} holds {', '.join(sorted(bad))}: not a finite number "
                f"(the default of {cfg.env.name} is {getattr(defaults, key, None)!r})"
            )


class Number:
    """argparse ``type`` of a numeric CLI option: parses as ``kind`` (int or float); the bounds are
    checked after parsing by ``check_numbers`` (so a refusal is an exit-2 ConfigError naming the flag,
    like every other bad value). Floats must be finite unless ``nonfinite`` allows it.

    ``minimum``/``maximum``: inclusive bounds; ``above``: an exclusive lower bound."""

    def __init__(
        self,
        kind: type = int,
        minimum: float | None = None,
        maximum: float | None = None,
        above: float | None = None,
        nonfinite: bool = False,
    ):
        self.kind, self.minimum, self.maximum, self.above = kind, minimum, maximum, above
        self.nonfinite = nonfinite
        self.__name__ = kind.__name__  # argparse's "invalid int value: 'x'"

    def __call__(self, text: str) -> Any:
        return self.kind(text)

    def problem(self, value: Any) -> str | None:
        """What is wrong with a parsed ``value`` (None: it is valid)."""
        if isinstance(value, float) and not math.isfinite(value) and not self.nonfinite:
            return "must be a finite number"
        if self.above is not None and not value > self.above:
            return f"must be > {self.above:g}" + (
                f" and <= {self.maximum:g}" if self.maximum is not None else ""
            )
        if self.minimum is not None and value < self.minimum:
            return f"must be >= {self.minimum:g}"
        if self.maximum is not None and value > self.maximum:
            return f"must be <= {self.maximum:g}"
        return None


def check_numbers(parser: Any, args: Any) -> None:
    """Check every numeric option of the (sub)command ``args`` was parsed for against its ``Number``
    type (ConfigError ``--flag VALUE: must be ...``); a plain ``type=float`` option is still refused
    NaN/inf. Walks the chosen subparsers only (two commands may give one flag different bounds)."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            chosen = getattr(args, action.dest, None)
            if chosen in action.choices:
                check_numbers(action.choices[chosen], args)
            continue
        value = getattr(args, action.dest, None) if action.option_strings else None
        if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        kind = action.type
        problem = kind.problem(value) if isinstance(kind, Number) else None
        if problem is None and isinstance(value, float) and not math.isfinite(value):
            if not (isinstance(kind, Number) and kind.nonfinite):
                problem = "must be a finite number"
        if problem:
            raise ConfigError(f"{action.option_strings[-1]} {value}: {problem}")


def to_dict(cfg: Config) -> dict[str, Any]:
    """Plain nested dict of a config (JSON-safe: inf/nan as strings)."""

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return str(x)
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return clean(dataclasses.asdict(cfg))


def to_json(cfg: Config) -> str:
    """The fully resolved config as pretty JSON (written next to every run's results)."""
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


def describe(cls: type = Config, prefix: str = "") -> list[tuple[str, str, str]]:
    """(key, default, help) for every leaf field, for ``--help``."""
    rows = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if typ is LearnerConfig:
            rows += _describe_learners(f"{prefix}{f.name}.")
            continue
        if dataclasses.is_dataclass(typ):
            rows += describe(typ, f"{prefix}{f.name}.")
            continue
        help_text = f.metadata.get("help", "")
        if not help_text and cls is Physics:
            help_text = _PHYSICS_HELP.get(f.name, "")
        if choices_of(f.metadata):
            help_text += f" [{'|'.join(map(str, choices_of(f.metadata)))}]"
        if f.metadata.get("vmappable"):
            help_text += " (vmappable: a sweep over it runs in one program)"
        rows.append((f"{prefix}{f.name}", repr(default), help_text))
    return rows


def _describe_learners(prefix: str) -> list[tuple[str, str, str]]:
    """The algo section's rows: every learner's fields, once each; a field that not every learner
    has says whose it is (``mjxrl list`` shows each algo preset's learner)."""
    classes = learner_classes()
    rows: dict[str, tuple[str, str, str]] = {}
    owners: dict[str, list[str]] = {}
    for name, cls in classes.items():
        for row in describe(cls, prefix):
            rows.setdefault(row[0], row)
            owners.setdefault(row[0], []).append(name)
    out = []
    for key, (k, default, text) in rows.items():
        if len(owners[key]) < len(classes):
            text += f" (learner {', '.join(owners[key])} only)"
        out.append((k, default, text))
    return out


def vmappable_keys(cls: type = Config, prefix: str = "") -> frozenset[str]:
    """Keys whose values only enter the computation as numbers (``metadata["vmappable"]``).

    A sweep over them is one compiled program: each value becomes a leaf of the train state
    (``TrainState.hparams``) instead of a constant. Every other key is *structural*: it changes
    shapes or the program (network widths, N, h, utd_ratio, num_envs, sampler, algo choices).
    """
    keys: set[str] = set()
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            for section_cls in _section_classes(hints[f.name]):  # (algo: every learner's)
                keys |= vmappable_keys(section_cls, f"{prefix}{f.name}.")
        elif f.metadata.get("vmappable"):
            keys.add(f"{prefix}{f.name}")
    return frozenset(keys)


_PHYSICS_HELP = {
    "solver": "constraint solver: model (MJCF's own; PGS->newton) | newton | cg",
    "iterations": "solver iterations (0 = model's own)",
    "ls_iterations": "line-search iterations (0 = model's own)",
    "cone": "friction cone: model | pyramidal | elliptic",
    "disable_eulerdamp": "disable implicit joint damping (faster, less faithful)",
    "faithful_contacts": "C MuJoCo's plane-capsule contact frame (true) or MJX's own (false)",
    "impl": "physics implementation: auto (warp on a GPU with warp-lang, else jax) | jax | warp (MuJoCo "
    "Warp) | c (C MuJoCo, float64, CPU backend only)",
    "naconmax": "warp: contact slots shared by all worlds of one call (0 = sized from model and batch)",
    "njmax": "warp: constraint rows per world (0 = sized from the model)",
}
