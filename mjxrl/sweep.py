"""Sweeps: the cartesian product of config values x seeds, as few compiled programs as possible.

Every swept key is either *vmappable* (``config.vmappable_keys()``: a number that only enters the
arithmetic, e.g. learning rates, tau, gamma, sigma, ERE's eta0, PER's betas, AQE's K as a mask,
REDQ's M as a mask) or *structural* (it changes shapes or the program: widths, N, h, utd_ratio,
num_envs, the sampler ...). The structural values form *groups*, one compiled program each, run one
after another; inside a group every point's vmappable values are leaves of the train state
(``TrainState.hparams``), so all points x seeds run in ONE vmap. A memory planner splits a group
into several programs (or refuses) when its replay buffers would not fit the device.

A sweep directory holds ``sweep.json`` (grid, groups, points with their full configs),
``config.json`` (the first point's config), ``eval.csv`` / ``train.csv`` with ``point`` and the
swept values beside ``seed``, and ``summary.csv`` / ``summary.md`` (mean +/- std over seeds of the
early and final return per point). ``programs/<n>/`` holds program n's checkpoints (the format of
``mjxrl train``) and, once it has finished, ``done.json``: ``run_sweep(..., resume=True)`` skips
finished programs and continues a started one from its newest checkpoint.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import os
import shutil
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from .config import Config, ConfigError, load_toml, nest, parse_set, resolve, to_dict, vmappable_keys

#: Keys a sweep may not vary (they name the run itself or its length and seeding).
FORBIDDEN_PREFIXES = ("env.name", "algo.name", "train.")


@dataclasses.dataclass
class SweepProgram:
    """One compiled program of a sweep: a config and the points it vmaps (with every seed)."""

    cfg: Config  # the group's config (structural values applied)
    points: list[int]  # indices into Plan.points
    hparams: list[dict[str, float]]  # vmappable values of each of those points
    bytes_per_entry: int = 0  # estimated device bytes of one (point, seed) entry of this program


@dataclasses.dataclass
class Plan:
    grid: dict[str, list[Any]]
    vmapped_keys: list[str]
    structural_keys: list[str]
    points: list[dict[str, Any]]  # every point's swept values, in grid order
    configs: list[Config]  # every point's fully resolved config
    programs: list[SweepProgram]
    bytes_per_entry: int  # the largest program's estimated device bytes of one (point, seed) entry
    budget_bytes: int


def _split_values(text: str) -> list[str]:
    """``"1e-4,3e-4"`` -> two items; commas inside brackets (``[64,64],[256,256]``) do not split."""
    items, depth, cur = [], 0, ""
    for ch in text:
        depth += ch in "[{("
        depth -= ch in "]})"
        if ch == "," and depth == 0:
            items.append(cur)
            cur = ""
        else:
            cur += ch
    items.append(cur)
    return [i.strip() for i in items]


def parse_grid(items: Sequence[str], grid_file: str | None = None) -> dict[str, list[Any]]:
    """``["algo.actor_lr=1e-4,3e-4", ...]`` (and a TOML file's ``[grid]`` table) -> {key: values}."""
    grid: dict[str, list[Any]] = {}
    if grid_file:
        table = load_toml(grid_file, "--grid-file").get("grid")
        if not isinstance(table, dict) or not table:
            raise ConfigError(
                f'{grid_file}: needs a [grid] table of key = [values], e.g. "algo.tau" = [0.005, 0.01]'
            )
        for key, values in table.items():
            if not isinstance(values, list) or not values:
                raise ConfigError(f"{grid_file}: grid key {key!r} needs a non-empty list of values")
            grid[key] = list(values)
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--grid {item!r}: expected KEY=V1,V2,..., e.g. algo.actor_lr=1e-4,3e-4")
        key, text = item.split("=", 1)
        key = key.strip()
        if not text.strip():
            raise ConfigError(f"--grid {item!r}: no values")
        values = []
        for v in _split_values(text):
            if not v:
                raise ConfigError(f"--grid {item!r}: an empty value (two commas, or one at an end)")
            node = parse_set(f"{key}={v}")
            for part in key.split("."):
                node = node[part]
            values.append(node)
        if key in grid:
            raise ConfigError(f"--grid {key} given twice")
        grid[key] = values
    if not grid:
        raise ConfigError("a sweep needs at least one --grid KEY=V1,V2,... (or --grid-file)")
    for key in grid:
        if key.startswith(FORBIDDEN_PREFIXES):
            raise ConfigError(
                f"--grid {key}: env.name, algo.name and train.* cannot be swept (run separate sweeps; "
                "seeds come from --seeds)"
            )
        if len(set(map(repr, grid[key]))) != len(grid[key]):
            raise ConfigError(f"--grid {key}: repeated values {grid[key]}")
    return grid


def _get(cfg: Config, key: str) -> Any:
    node: Any = cfg
    for part in key.split("."):
        node = node[part] if isinstance(node, dict) else getattr(node, part)
    return node


def transition_bytes(cfg: Config, obs_size: int, action_size: int) -> int:
    """Device bytes of one stored transition (obs, action, reward, next_obs, discount: float32) plus
    the sampler's per-row arrays (PER: priority and sum-tree leaves). With a shared observation ring
    (``buffer.next_obs = "shared"``) a row holds two int32 indices and the ring
    ``1 + obs_ring_extra`` observations per row."""
    if cfg.buffer.next_obs == "shared":
        row = 4 * (2 + action_size + 2) + int(math.ceil(4 * obs_size * (1 + cfg.buffer.obs_ring_extra)))
    else:
        row = 4 * (2 * obs_size + action_size + 2)
    if cfg.buffer.sampler == "per":
        row += 4 * 3  # priority + ~2 sum-tree nodes per leaf
    return row


def buffer_bytes(cfg: Config, components: Any = None) -> int:
    """Estimated device bytes of one entry's replay buffer (``transition_bytes`` x capacity).
    ``components``: ``trainer.build(cfg)`` if already built (else only the env is made)."""
    if components is not None:
        env = components.env
    else:
        from .envs import make as make_env

        env = make_env(cfg.env.name, physics=cfg.env.physics, **cfg.env.task)
    return cfg.buffer.capacity * transition_bytes(cfg, env.observation_size, env.action_size)


def learner_bytes(cfg: Config, components: Any = None) -> int:
    """Device bytes of one entry's learner state (parameters, target networks, optimiser moments),
    from its shapes (``jax.eval_shape``: nothing is allocated or compiled), plus one more copy of the
    actor's and critics' parameters for the gradients of an update. ``components``: as above."""
    from .trainer import build

    c = components if components is not None else build(cfg)
    obs = jax.ShapeDtypeStruct((c.env.observation_size,), np.float32)
    action = jax.ShapeDtypeStruct(c.space.low.shape, np.float32)
    state = jax.eval_shape(c.algo.init, jax.random.PRNGKey(0), obs, action)
    nbytes = lambda tree: sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(tree))
    grads = [getattr(state, k, None) for k in ("actor", "critic")]
    return nbytes(state) + nbytes(grads)


def entry_bytes(cfg: Config, components: Any = None) -> int:
    """Estimated device bytes of one (point, seed) entry: its replay buffer (which dominates at thesis
    sizes) and its learner (``learner_bytes``: which dominates for very wide networks)."""
    from .trainer import build

    c = components if components is not None else build(cfg)
    return buffer_bytes(cfg, c) + learner_bytes(cfg, c)


#: Fraction of the device's memory a run's (or a sweep program's) estimate may use by default.
MEMORY_FRACTION = 0.8


def check_fits(
    cfg: Config, memory_fraction: float = MEMORY_FRACTION, devices: int = 1, components: Any = None
) -> int:
    """Refuse (ConfigError, before anything is compiled or written) a run of ``cfg`` whose estimated
    device memory (``entry_bytes`` x seeds, the seeds spread over ``devices``) is more than
    ``memory_fraction`` of one device; the message gives the estimate, its parts and the field to
    lower. Returns the estimate per device. ``components``: ``trainer.build(cfg)`` if already built."""
    from .trainer import build

    c = components if components is not None else build(cfg)
    seeds = cfg.train.num_seeds
    per_device = -(-seeds // max(devices, 1))
    buf, learner = buffer_bytes(cfg, c), learner_bytes(cfg, c)
    need = (buf + learner) * per_device
    budget = device_budget(memory_fraction)
    if need > budget:
        lower = _lower_hint(cfg, buf, learner)
        where = f" on each of {devices} devices" if devices > 1 else ""
        raise ConfigError(
            f"this run needs about {_gib(need)} of device memory{where}: per seed {_gib(buf)} of replay "
            f"buffer (buffer.capacity={cfg.buffer.capacity:,}) and {_gib(learner)} of networks, targets, "
            f"optimiser states and gradients (algo.hidden_sizes={list(cfg.algo.hidden_sizes)}), x "
            f"{per_device} seed(s); more than the {_gib(budget)} budget ({memory_fraction:.0%} of the "
            f"device's {_gib(budget / memory_fraction)}): {lower}"
        )
    return need


def _lower_hint(cfg: Config, buf: int | None = None, learner: int | None = None) -> str:
    """What to lower when an entry does not fit: the larger of its buffer and its learner."""
    if buf is None or learner is None:
        from .trainer import build

        c = build(cfg)
        buf, learner = buffer_bytes(cfg, c), learner_bytes(cfg, c)
    if buf >= learner:
        return "lower buffer.capacity or --seeds"
    return "lower algo.hidden_sizes (or algo.critic_hidden_sizes, algo.num_critics) or --seeds"


def _gib(n: float) -> str:
    return f"{n / 2**30:,.2f} GiB" if n >= 2**27 else f"{n / 2**20:,.1f} MiB"


def device_budget(fraction: float) -> int:
    """``fraction`` of the first device's memory (GPU: its allocator limit; CPU: physical RAM)."""
    dev = jax.devices()[0]
    limit = None
    try:
        stats = dev.memory_stats() or {}
        limit = stats.get("bytes_limit")
    except (AttributeError, RuntimeError, NotImplementedError):
        limit = None
    if not limit:
        limit = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return int(limit * fraction)


def plan(
    env: str,
    algo: str | None,
    grid: dict[str, list[Any]],
    num_seeds: int,
    files: Sequence[str] = (),
    sets: Sequence[str] = (),
    budget_bytes: int | None = None,
    memory_fraction: float = MEMORY_FRACTION,
    partition: Sequence[Sequence[int]] | None = None,
) -> Plan:
    """Resolve and validate every point; group them by structural values; fit groups into memory.

    ``partition``: the programs' point lists to use instead of the planner's split (a resumed sweep
    keeps the split of the sweep it continues); each must hold points of one structural group and fit
    the budget."""
    vm = vmappable_keys()
    vmapped = [k for k in grid if k in vm]
    structural = [k for k in grid if k not in vm]
    base_sets = [*sets, f"train.num_seeds={num_seeds}"]
    points, configs = [], []
    for combo in itertools.product(*grid.values()):
        point = dict(zip(grid, combo))
        try:
            cfg = resolve(env, algo, files=list(files), sets=base_sets, extra=nest(point))
        except ConfigError as e:
            raise ConfigError(f"sweep point {point}: {e}") from None
        points.append(point)
        configs.append(cfg)
    budget = budget_bytes if budget_bytes is not None else device_budget(memory_fraction)
    groups: dict[str, list[int]] = {}
    for i, point in enumerate(points):
        groups.setdefault(repr([point[k] for k in structural]), []).append(i)
    # One estimate per structural group: its members share every shape.
    group_bytes = {key: entry_bytes(configs[members[0]]) for key, members in groups.items()}
    group_of = {i: key for key, members in groups.items() for i in members}
    parts: list[list[int]] = []
    if partition is None:
        for key, members in groups.items():
            per_entry = group_bytes[key]
            fit = budget // max(per_entry * num_seeds, 1)
            if fit < 1:
                cfg = configs[members[0]]
                raise ConfigError(
                    f"one sweep point x {num_seeds} seeds needs about {per_entry * num_seeds / 2**30:.2f} "
                    f"GiB of device memory (replay buffer, networks and optimiser states), more than the "
                    f"{budget / 2**30:.2f} GiB budget ({memory_fraction:.0%} of the device): "
                    f"{_lower_hint(cfg)}, or raise --memory-fraction"
                )
            parts += [members[start : start + fit] for start in range(0, len(members), fit)]
    else:
        parts = [[int(i) for i in part] for part in partition]
        flat = sorted(i for part in parts for i in part)
        if flat != list(range(len(points))) or any(len({group_of[i] for i in part}) != 1 for part in parts):
            raise ConfigError(
                f"the programs {parts} do not split the {len(points)} points of this grid into groups of "
                "equal structural values"
            )
        for n, part in enumerate(parts):
            need = group_bytes[group_of[part[0]]] * num_seeds * len(part)
            if need > budget:
                raise ConfigError(
                    f"program {n} ({len(part)} points x {num_seeds} seeds) needs about "
                    f"{need / 2**30:.2f} GiB of device memory, more than the {budget / 2**30:.2f} GiB "
                    f"budget here ({memory_fraction:.0%} of the device): raise --memory-fraction or use a "
                    "device with more memory"
                )
    first = {i: members[0] for members in groups.values() for i in members}
    programs = [  # a program's config is its group's first point's (the vmapped values are leaves)
        SweepProgram(
            configs[first[part[0]]],
            part,
            [{k: float(_get(configs[i], k)) for k in vmapped} for i in part],
            group_bytes[group_of[part[0]]],
        )
        for part in parts
    ]
    largest = max(prog.bytes_per_entry for prog in programs)
    return Plan(grid, vmapped, structural, points, configs, programs, largest, budget)


def describe_plan(p: Plan) -> dict[str, Any]:
    """A JSON-able summary of a plan (``--dry-run`` prints it; sweep.json keeps it)."""
    seeds = p.configs[0].train.num_seeds
    return {
        "grid": p.grid,
        "vmapped_keys": p.vmapped_keys,
        "structural_keys": p.structural_keys,
        "num_points": len(p.points),
        "seeds": seeds,
        "programs": [
            {
                "points": prog.points,
                "structural": {k: p.points[prog.points[0]][k] for k in p.structural_keys},
                "entries": len(prog.points) * seeds,
                "estimated_bytes": len(prog.points) * seeds * prog.bytes_per_entry,
            }
            for prog in p.programs
        ],
        "budget_bytes": p.budget_bytes,
    }


def _labels(p: Plan, prog: SweepProgram) -> list[dict[str, Any]]:
    cfg = prog.cfg
    return [
        {"point": i, **{k: _label_value(p.points[i][k]) for k in p.grid}, "seed": cfg.train.seed + s}
        for i in prog.points
        for s in range(cfg.train.num_seeds)
    ]


def _label_value(v: Any) -> Any:
    return json.dumps(v, separators=(",", ":")) if isinstance(v, (list, tuple, dict)) else v


#: ``sweep.json["resumable"]`` of sweeps that checkpoint every program (``--resume`` needs it).
RESUME_FORMAT = 1
#: Config fields a resumed sweep may change: they do not alter what it computes.
RESUMABLE_FIELDS = ("train.checkpoint_interval", "train.devices")
PROGRAMS_DIR = "programs"
DONE_FILE = "done.json"


def program_dir(out: str, n: int) -> str:
    """``out/programs/<n>``: program n's ``checkpoints/step_*`` (``mjxrl train``'s format) and, once it
    has finished, ``done.json``."""
    return os.path.join(out, PROGRAMS_DIR, str(n))


@dataclasses.dataclass
class ProgramStatus:
    """Where program n of a sweep being resumed stands."""

    env_steps: int = 0  # per seed, at its newest checkpoint (0: none; the program starts afresh)
    chunk: int = 0  # chunks done at that checkpoint
    checkpoint: str | None = None  # that checkpoint's folder
    complete: bool = False  # finished: it is skipped


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix[:-1]: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}."))
    return out


def _plain(x: Any) -> Any:
    """``x`` as it reads back from JSON (tuples -> lists, non-JSON values -> str)."""
    return json.loads(json.dumps(x, default=str))


def _config_diff(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """``key: saved -> now`` of every config field (but RESUMABLE_FIELDS) that differs."""
    a, b = _flat(_plain(saved)), _flat(_plain(now))
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in RESUMABLE_FIELDS)
    return [f"{k}: {json.dumps(a.get(k))} in the sweep, {json.dumps(b.get(k))} here" for k in keys]


def _grid_args(grid: dict[str, list[Any]]) -> str:
    def value(v: Any) -> str:
        return json.dumps(v, separators=(",", ":")) if isinstance(v, (list, dict)) else str(v)

    return " ".join(f"--grid {k}={','.join(value(v) for v in vs)}" for k, vs in grid.items())


def read_sweep_info(out: str) -> dict[str, Any]:
    """``out/sweep.json`` of a sweep ``--resume`` can continue (ConfigError otherwise)."""
    path = os.path.join(out, "sweep.json")
    if not os.path.exists(path):
        raise ConfigError(
            f"--resume: {out} holds no sweep.json, so there is no sweep to continue; "
            "run without --resume to start one there"
        )
    try:
        with open(path) as f:
            info = json.load(f)
        info["grid"], info["points"], info["programs"] = dict(info["grid"]), info["points"], info["programs"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"--resume: {path} is not a valid sweep description ({e})") from None
    if info.get("resumable") != RESUME_FORMAT:
        raise ConfigError(
            f"--resume: the sweep in {out} was written without program checkpoints (an older mjxrl), "
            "so it cannot be resumed; run the unfinished points as a new sweep with a narrower grid"
        )
    return info


def check_resume(out: str, p: Plan) -> list[list[int]]:
    """Refuse (ConfigError, before anything is written) to resume the sweep in ``out`` with a plan of
    another grid, env, algo, seed count or config; returns the saved programs' point lists (the
    split a resumed sweep must keep: ``plan(..., partition=...)``)."""
    info = read_sweep_info(out)
    path = os.path.join(out, "sweep.json")
    valid = (
        "a resume needs the same --env, --algo, --seeds, --steps, --grid/--grid-file, --set and --config "
        f"as the sweep it continues (only {' and '.join(RESUMABLE_FIELDS)} may change)"
    )
    saved_grid, grid = info["grid"], _plain(p.grid)
    if list(saved_grid.items()) != list(grid.items()):
        raise ConfigError(
            f"--resume {out}: the grid differs from {path}: the sweep there is {_grid_args(saved_grid)}, "
            f"this command gives {_grid_args(grid)}; {valid}"
        )
    seeds = p.configs[0].train.num_seeds
    if info.get("seeds") != seeds:
        raise ConfigError(
            f"--resume {out}: --seeds {seeds} differs from the sweep's {info.get('seeds')} ({path}); {valid}"
        )
    if len(info["points"]) != len(p.points):
        raise ConfigError(
            f"--resume {out}: {path} holds {len(info['points'])} points, this grid {len(p.points)}; {valid}"
        )
    for i, (saved, cfg) in enumerate(zip(info["points"], p.configs)):
        diff = _config_diff(saved.get("config", {}), to_dict(cfg))
        if diff:
            first = [d for d in diff if d.startswith(("env.name:", "algo.name:"))] or diff
            raise ConfigError(
                f"--resume {out}: the config of sweep point {i} differs from {path} "
                f"({'; '.join(first[:5])}{' ...' if len(first) > 5 else ''}); {valid}"
            )
    try:
        return [[int(i) for i in prog["points"]] for prog in info["programs"]]
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"--resume: {path} has no valid program list ({e})") from None


def resume_status(out: str, p: Plan) -> list[ProgramStatus]:
    """Each program's state in ``out``: finished, at a checkpoint, or not started. Reads only metadata
    (ConfigError/CheckpointError for a checkpoint of another config)."""
    from . import checkpoint

    status = []
    for n, prog in enumerate(p.programs):
        d = program_dir(out, n)
        total = prog.cfg.train.num_env_steps
        done_path = os.path.join(d, DONE_FILE)
        if os.path.exists(done_path):
            try:
                with open(done_path) as f:
                    done = json.load(f)
                saved_cfg, points = done["config"], done["points"]
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise ConfigError(f"--resume: {done_path} is unreadable ({e})") from None
            diff = _config_diff(saved_cfg, to_dict(prog.cfg))
            if diff or points != prog.points:
                raise ConfigError(
                    f"--resume: {done_path} records another program {n} than this plan's "
                    f"({'; '.join(diff[:3]) or f'points {points}, here {prog.points}'})"
                )
            status.append(ProgramStatus(total, total // prog.cfg.train.log_interval, None, True))
            continue
        path = checkpoint.latest(d)
        if path is None:
            status.append(ProgramStatus())
            continue
        meta = checkpoint.read_meta(path)
        diff = _config_diff(meta.get("config", {}), to_dict(prog.cfg))
        if diff:
            raise checkpoint.CheckpointError(
                f"checkpoint {path} was written for another config than program {n} of this sweep "
                f"({'; '.join(diff[:3])})"
            )
        steps, chunk = int(meta["env_steps"]), int(meta["chunk"])
        status.append(ProgramStatus(steps, chunk, path, steps >= total))
    if any(s.env_steps for s in status) and not _csv_header(os.path.join(out, "eval.csv")):
        raise ConfigError(
            f"--resume: {out}/eval.csv is missing although programs have checkpoints; "
            "the sweep's rows cannot be continued (start a new sweep in another --out)"
        )
    return status


def _csv_header(path: str) -> list[str]:
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return next(csv.reader(f), [])


def _drop_rows_after(path: str, limit: dict[int, int]) -> dict[int, float]:
    """Keep the header and every row but those of a point in ``limit`` past its env step (and torn
    rows of a killed writer); returns the latest kept ``wall_time_s`` of each point in ``limit``."""
    if not os.path.exists(path):
        return {}
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return {}
    header, body = rows[0], rows[1:]
    point, step, wall = header.index("point"), header.index("env_steps"), header.index("wall_time_s")
    kept, walls = [], {}
    for r in body:
        if len(r) != len(header):
            continue
        i = int(r[point])
        if i in limit:
            if int(r[step]) > limit[i]:
                continue
            walls[i] = max(walls.get(i, 0.0), float(r[wall]))
        kept.append(r)
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows([header, *kept])
    os.replace(tmp, path)
    return walls


def run_sweep(
    p: Plan,
    out: str,
    on_program: Callable[[int, SweepProgram], None] | None = None,
    on_chunk: Callable[[int, dict[str, np.ndarray], float], None] | None = None,
    on_eval: Callable[[int, list[dict[str, Any]]], None] | None = None,
    early_at: int | None = None,
    on_program_end: Callable[[int], None] | None = None,
    resume: bool = False,
    should_stop: Callable[[], bool] | None = None,
) -> list[dict[str, Any]] | None:
    """Run every program of ``p`` into the sweep directory ``out``; returns the summary rows.

    Every program checkpoints into ``program_dir(out, n)`` (every ``train.checkpoint_interval`` env
    steps and at its end) and writes ``done.json`` when finished. ``resume``: continue the sweep in
    ``out`` (``check_resume`` first; ``p`` must keep its split): finished programs are skipped, a
    started one continues from its newest checkpoint (its rows past it are dropped: the run repeats
    them), the others run normally. ``should_stop()`` is asked after every chunk; when it says True
    the running program checkpoints and the sweep returns None (resume it later).
    """
    from . import checkpoint
    from .logging import RunWriter
    from .trainer import compile_program, run

    eval_path = os.path.join(out, "eval.csv")
    if resume:
        partition = check_resume(out, p)
        if partition != [prog.points for prog in p.programs]:
            raise ConfigError(
                f"--resume {out}: the sweep there ran the programs {partition}, this plan splits the points "
                f"into {[prog.points for prog in p.programs]}: plan with partition= those of sweep.json"
            )
        status = resume_status(out, p)
    else:
        # A new sweep (e.g. --overwrite of an old one) must not find that sweep's checkpoints.
        shutil.rmtree(os.path.join(out, PROGRAMS_DIR), ignore_errors=True)
        with open(os.path.join(out, "sweep.json"), "w") as f:
            info = describe_plan(p)
            info["resumable"] = RESUME_FORMAT
            info["points"] = [
                {"point": i, **pt, "config": to_dict(c)} for i, (pt, c) in enumerate(zip(p.points, p.configs))
            ]
            json.dump(info, f, indent=1, default=str)
        status = [ProgramStatus() for _ in p.programs]
    truncated = not resume
    for n, prog in enumerate(p.programs):
        if status[n].complete:
            continue
        if should_stop is not None and should_stop():
            return None
        if on_program:
            on_program(n, prog)
        program = compile_program(prog.cfg, prog.hparams if p.vmapped_keys else None)
        if not p.vmapped_keys and len(prog.points) > 1:
            raise AssertionError("a program without vmapped keys holds exactly one point")
        start = None
        if status[n].checkpoint:  # restored before any row is dropped
            template = jax.eval_shape(program.init, program.keys())
            start = (checkpoint.restore(status[n].checkpoint, template), status[n].chunk)
        walls: dict[int, float] = {}
        if not truncated:  # rows of unfinished programs past their checkpoints: the runs repeat them
            limit = {i: s.env_steps for s, q in zip(status, p.programs) if not s.complete for i in q.points}
            for name in ("eval.csv", "train.csv"):
                for i, w in _drop_rows_after(os.path.join(out, name), limit).items():
                    walls[i] = max(walls.get(i, 0.0), w)
            truncated = True
        append = n > 0 or (resume and bool(_csv_header(eval_path)))
        writer = RunWriter(out, prog.cfg, labels=_labels(p, prog), append=append)
        if start is not None:  # wall_time_s continues where the program stopped
            writer.start -= max((walls.get(i, 0.0) for i in prog.points), default=0.0)
        total = prog.cfg.train.num_env_steps
        pdir = program_dir(out, n)

        def chunk_cb(env_steps, row, sps, writer=writer):
            writer.train_row(env_steps, row, sps)
            if on_chunk:
                on_chunk(env_steps, row, sps)

        def eval_cb(env_steps, result, writer=writer):
            rows = writer.eval_row(env_steps, result)
            if on_eval:
                on_eval(env_steps, rows)

        def checkpoint_cb(state, chunks_done, env_steps, cfg=prog.cfg, pdir=pdir, total=total):
            checkpoint.save(pdir, state, cfg, chunks_done, env_steps, keep=1 if env_steps >= total else 2)

        try:
            run(
                prog.cfg,
                on_chunk=chunk_cb,
                on_eval=eval_cb,
                program=program,
                on_checkpoint=checkpoint_cb,
                start=start,
                should_stop=should_stop,
            )
        finally:
            writer.close()
            if on_program_end:
                on_program_end(n)
        latest = checkpoint.latest(pdir)
        if latest is None or checkpoint.read_meta(latest)["env_steps"] < total:
            return None  # stopped by should_stop at a checkpoint
        done = {"program": n, "points": prog.points, "env_steps": total, "config": to_dict(prog.cfg)}
        tmp = os.path.join(pdir, DONE_FILE + ".tmp")
        with open(tmp, "w") as f:
            json.dump(done, f, indent=1, default=str)
        os.replace(tmp, os.path.join(pdir, DONE_FILE))
        if should_stop is not None and should_stop():
            return None
    rows = summarize_sweep(out, p, early_at)
    write_summary(out, p, rows)
    return rows


def summarize_sweep(out: str, p: Plan, early_at: int | None = None) -> list[dict[str, Any]]:
    """Per point: mean +/- std over seeds of the return at the last evaluation and at ``early_at``
    (default: 100K env steps, or the middle of the run if it is shorter), each seed's evaluation at
    or before that step."""
    with open(os.path.join(out, "eval.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    total = p.configs[0].train.num_env_steps
    early = early_at if early_at is not None else min(100_000, total // 2)
    summary = []
    for i, point in enumerate(p.points):
        mine = [r for r in rows if int(r["point"]) == i]
        entry: dict[str, Any] = {"point": i, **{k: _label_value(v) for k, v in point.items()}}
        for name, at in (("early", early), ("final", total)):
            per_seed = []
            for seed in sorted({r["seed"] for r in mine}):
                steps = [(int(r["env_steps"]), float(r["return_mean"])) for r in mine if r["seed"] == seed]
                before = [v for s, v in steps if s <= at]
                if before:
                    per_seed.append(before[-1])
            entry[f"{name}_at"] = at
            entry[f"{name}_mean"] = float(np.mean(per_seed)) if per_seed else math.nan
            entry[f"{name}_std"] = float(np.std(per_seed)) if per_seed else math.nan
            entry[f"{name}_seeds"] = len(per_seed)
        summary.append(entry)
    return summary


def write_summary(out: str, p: Plan, rows: list[dict[str, Any]]) -> str:
    """``summary.csv`` and ``summary.md`` of a sweep; returns the Markdown table."""
    cols = list(rows[0])
    with open(os.path.join(out, "summary.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    keys = list(p.grid)
    head = ["point", *keys, f"early (@{rows[0]['early_at']:,})", f"final (@{rows[0]['final_at']:,})"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["point"]), *(str(r[k]) for k in keys)]
        for name in ("early", "final"):
            cells.append(f"{r[f'{name}_mean']:.1f} ± {r[f'{name}_std']:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(text)
    return text
