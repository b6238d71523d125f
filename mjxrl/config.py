"""Typed, frozen run configuration; TOML presets; ``--set a.b=c`` overrides; strict keys and values.

Composition order (later wins): dataclass defaults <- ``configs/env/<env>.toml`` <-
``configs/algo/<algo>.toml`` <- ``configs/tuned/<env>-<algo>.toml`` <- ``--config FILE`` <- ``--set``.
Every field carries its help text in ``metadata["help"]``; ``describe()`` renders them for ``--help``.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from typing import Any, get_origin, get_type_hints

from .envs import PHYSICS_PRESETS, Physics


class ConfigError(ValueError):
    """A bad key or value in a configuration; the message names it and what is valid."""


def _f(default: Any, help: str, choices: tuple | None = None, minimum: float | None = None, **kw: Any):
    """A config field with its help text and checks. ``minimum``/``maximum``: bounds; ``choices``;
    ``nonfinite``: the non-finite values that mean something in a float field (e.g. ``("inf",)`` =
    no clip), named in its help; any other NaN/inf is refused. ``integral``: a float field that must
    hold a whole number (a count kept as a float so that a sweep can vmap it). ``vmappable``: see
    vmappable_keys."""
    meta = {"help": help, "choices": choices, "minimum": minimum, **kw}
    if isinstance(default, (dict, list, tuple)) and not isinstance(default, tuple):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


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
class AlgoConfig:
    """Learner hyper-parameters (thesis Table 3.1 defaults; each algo preset sets its own)."""

    name: str = _f("sac", "learner (`mjxrl list` shows them)")
    hidden_sizes: tuple = _f((256, 256), "hidden units per layer of every network (actor and critics)")
    actor_lr: float = _f(3e-4, "Adam learning rate of the actor", minimum=0.0, vmappable=True)
    critic_lr: float = _f(3e-4, "Adam learning rate of the critics", minimum=0.0, vmappable=True)
    alpha_lr: float = _f(3e-4, "Adam learning rate of log(alpha) (SAC)", minimum=0.0, vmappable=True)
    gamma: float = _f(0.99, "discount factor", minimum=0.0, maximum=1.0, vmappable=True)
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
        "the K lowest), median, remove_minmax, redq (min over a random M of N), tqc (drop the top atoms)",
        choices=("min", "keep_k", "median", "remove_minmax", "redq", "tqc"),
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
    utd_ratio: int = _f(1, "gradient updates per collected transition, per seed", minimum=1)
    policy_delay: int = _f(1, "actor (and target) update every this many critic updates (TD3: 2)", minimum=1)
    warmup_steps: int = _f(10_000, "env steps of uniform-random actions before the policy acts", minimum=0)
    update_after: int = _f(1_000, "env steps collected before the first gradient update", minimum=1)
    actor_q: str = _f("min", "critic reduction the actor maximises", choices=("first", "min", "mean"))
    # SAC (stochastic tanh-Gaussian actor).
    init_alpha: float = _f(1.0, "SAC: initial temperature alpha", minimum=0.0, vmappable=True)
    target_entropy: float = _f(
        float("nan"), "SAC: entropy target (nan = -dim(A))", vmappable=True, nonfinite=("nan",)
    )
    # Deterministic-actor family (DDPG, TD3, TD3+, SOP, SOP_IG, SAC without entropy).
    squash: str = _f(
        "tanh",
        "deterministic actors: 'tanh' = M tanh(mu + eps) (SOP); 'tanh_net' = clip(M tanh(mu) + M eps) "
        "(DDPG/TD3); 'none' = clip(p + M eps) with inverting gradients (SOP_IG)",
        choices=("tanh", "tanh_net", "none"),
    )
    explore_sigma: float = _f(
        0.29,
        "std of the exploration noise eps (pre-tanh units for squash=tanh, else times M)",
        minimum=0.0,
        vmappable=True,
    )
    target_sigma: float = _f(
        0.29, "std of the target-policy smoothing noise (0 = none)", minimum=0.0, vmappable=True
    )
    target_noise_clip: float = _f(
        float("inf"),
        "clip of the target smoothing noise (TD3: 0.5; inf = no clip)",
        minimum=0.0,
        vmappable=True,
        nonfinite=("inf",),
    )
    target_policy: bool = _f(False, "use a Polyak-averaged target actor in the critic target (DDPG/TD3)")
    normalize_output: bool = _f(False, "SOP output normalisation: mu <- mu / G when G = mean|mu| > 1")
    normalize_beta: float = _f(
        1.0,
        "SOP normalisation cap beta: mu <- mu / max(G / beta, 1), G = mean|mu| (1 = the thesis, "
        "section 3.3.1; 1.2 with explore_sigma = target_sigma = 0.3 = the authors' 2019 code, "
        "docs/algorithms/sop.md)",
        minimum=1e-6,
    )
    inverting_gradients: bool = _f(False, "SOP_IG: bound the actor by inverting gradients (eq. 3.2)")
    actor_loss_noise: bool = _f(
        False, "actor loss on the noisy action M tanh(mu + eps) instead of M tanh(mu) (SAC without entropy)"
    )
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
    """A whole run."""

    env: EnvConfig = _f(EnvConfig(), "environment")
    algo: AlgoConfig = _f(AlgoConfig(), "learner")
    buffer: BufferConfig = _f(BufferConfig(), "replay buffer")
    train: TrainConfig = _f(TrainConfig(), "run length, evaluation, logging")


def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls, globalns={**globals(), "Physics": Physics})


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


def _sections_with(name: str) -> list[str]:
    """The top-level sections (env, algo, buffer, train) that have a field ``name``."""
    return [
        section
        for section, typ in _hints(Config).items()
        if dataclasses.is_dataclass(typ) and name in {f.name for f in dataclasses.fields(typ)}
    ]


def _build(cls: type, raw: dict[str, Any], prefix: str) -> Any:
    """Build dataclass ``cls`` from a nested dict, strictly (unknown keys and bad values raise)."""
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
            kwargs[name] = _build(typ, value, f"{where}.")
            continue
        if typ is dict and name == "task":  # free-form: validated by the task when built
            kwargs[name] = _coerce(value, dict, where)
            continue
        value = _coerce(value, typ, where)
        meta = fields[name].metadata
        if meta.get("choices") and value not in meta["choices"]:
            raise ConfigError(f"{where}={value!r}; valid: {', '.join(map(str, meta['choices']))}")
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
    from .envs import list_envs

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
    algo = algo or user.get("algo", {}).get("name") or AlgoConfig.name
    if env not in list_envs():
        raise ConfigError(f"unknown env {env!r}; valid: {', '.join(list_envs())}")
    if algo not in algos.list_algos():
        raise ConfigError(f"unknown algo {algo!r}; valid: {', '.join(algos.list_algos())}")
    raw: dict[str, Any] = {}
    for layer in (_preset("env", env), _preset("algo", algo), _preset("tuned", f"{env}-{algo}"), user):
        raw = merge(raw, layer)
    raw = merge(raw, {"env": {"name": env}, "algo": {"name": algo}})
    env_raw = raw.get("env", {})
    preset = env_raw.get("physics_preset", EnvConfig.physics_preset)
    if preset not in PHYSICS_PRESETS:
        raise ConfigError(f"env.physics_preset={preset!r}; valid: {', '.join(PHYSICS_PRESETS)}")
    env_raw["physics"] = merge(PHYSICS_PRESETS[preset], env_raw.get("physics", {}))
    raw["env"] = env_raw
    cfg = _build(Config, raw, "")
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
    if cfg.algo.inverting_gradients and cfg.algo.squash != "none":
        raise ConfigError("algo.inverting_gradients=true needs algo.squash='none' (SOP_IG has no tanh)")
    a = cfg.algo
    estimates = a.num_critics * a.critic_heads
    if a.target_reduction == "keep_k" and a.keep_k > estimates:
        raise ConfigError(
            f"algo.keep_k={a.keep_k:g} exceeds the N*h = {a.num_critics}*{a.critic_heads} = {estimates} "
            "target estimates; valid: 1 <= keep_k <= N*h"
        )
    if a.target_reduction == "redq" and a.redq_m > a.num_critics:
        raise ConfigError(f"algo.redq_m={a.redq_m} exceeds algo.num_critics={a.num_critics}; valid: 1..N")
    if a.target_reduction == "remove_minmax" and estimates < 3:
        raise ConfigError(f"algo.target_reduction='remove_minmax' needs N*h >= 3 estimates (got {estimates})")
    if a.target_reduction == "tqc":
        if a.critic_heads < 2:
            raise ConfigError(
                "algo.target_reduction='tqc' needs algo.critic_heads >= 2 (the atoms per critic)"
            )
        if a.tqc_drop >= a.critic_heads:
            raise ConfigError(
                f"algo.tqc_drop={a.tqc_drop} must be < algo.critic_heads={a.critic_heads} (atoms per critic)"
            )
    if len(cfg.algo.hidden_sizes) < 1 or min(cfg.algo.hidden_sizes) < 1:
        raise ConfigError(
            f"algo.hidden_sizes={cfg.algo.hidden_sizes} must be a non-empty list of positive ints"
        )
    critic_layers = len(a.critic_hidden_sizes or a.hidden_sizes)
    if a.critic_action_layer >= critic_layers:
        raise ConfigError(
            f"algo.critic_action_layer={a.critic_action_layer} but the critic has {critic_layers} hidden "
            f"layers; valid: 0..{critic_layers - 1}"
        )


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
        if dataclasses.is_dataclass(typ):
            rows += describe(typ, f"{prefix}{f.name}.")
            continue
        help_text = f.metadata.get("help", "")
        if not help_text and cls is Physics:
            help_text = _PHYSICS_HELP.get(f.name, "")
        if f.metadata.get("choices"):
            help_text += f" [{'|'.join(map(str, f.metadata['choices']))}]"
        if f.metadata.get("vmappable"):
            help_text += " (vmappable: a sweep over it runs in one program)"
        rows.append((f"{prefix}{f.name}", repr(default), help_text))
    return rows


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
            keys |= vmappable_keys(hints[f.name], f"{prefix}{f.name}.")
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
