"""``mjxrl COMMAND``: thin: parse, validate, call the library. Bad input exits with code 2."""

from __future__ import annotations

import argparse
import json
import os
import sys
import textwrap
import time
from collections.abc import Sequence
from typing import Any

EXIT_USAGE = 2
#: A run stopped because its learner became NaN/Inf (the last good checkpoint is kept).
EXIT_NONFINITE = 3


def _config_help() -> str:
    from .config import describe

    lines = textwrap.wrap(
        "config fields (set with --set KEY=VALUE or in a --config TOML file). The values shown are the "
        "built-in defaults; the env and algo presets below change many of them (e.g. a short "
        "train.num_env_steps for point): --dry-run prints the values a run would use.",
        96,
    )
    for key, default, help_text in describe():
        lines.append(f"  {key} = {default}")
        lines += ["      " + t for t in textwrap.wrap(help_text, 90)]
    lines.append(
        "\npresets compose in this order (later wins): dataclass defaults <- configs/env/ENV.toml <- "
        "configs/algo/ALGO.toml <- configs/tuned/ENV-ALGO.toml <- --config FILE <- --set"
    )
    return "\n".join(lines)


def _add_run_args(p: argparse.ArgumentParser, env_required: bool) -> None:
    from .config import Number

    p.add_argument("--env", required=env_required, help="env name (see `mjxrl list`)")
    p.add_argument("--algo", help="algo name (see `mjxrl list`; default sac)")
    p.add_argument(
        "--seeds", type=Number(int, 1), help="number of seeds vmapped in one program (train.num_seeds)"
    )
    p.add_argument("--steps", type=Number(int, 1), help="env steps per seed (train.num_env_steps)")
    p.add_argument("--config", action="append", default=[], metavar="FILE", help="TOML file(s) of overrides")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="one config override")


def build_parser() -> argparse.ArgumentParser:
    from .config import Number

    parser = argparse.ArgumentParser(
        prog="mjxrl",
        description="Vectorised off-policy deep RL on MJX: env steps, replay and updates in one jitted loop.",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"mjxrl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.add_parser("list", help="list envs, algos and offline learners, one line each")

    fmt = argparse.RawDescriptionHelpFormatter
    train = sub.add_parser(
        "train",
        help="train a learner; writes config.json, eval.csv, train.csv into --out",
        formatter_class=fmt,
        epilog=_config_help(),
    )
    _add_run_args(train, env_required=False)
    train.add_argument("--out", help="run directory (default runs/ENV-ALGO-TIMESTAMP)")
    train.add_argument(
        "--resume",
        metavar="RUN_DIR",
        help="continue RUN_DIR from its newest checkpoint (same config; --steps/--set train.num_env_steps=N "
        "may extend it)",
    )
    train.add_argument(
        "--init-from",
        metavar="RUN_DIR",
        help="warm-start a NEW run with the learner (params, targets, optimiser states) of RUN_DIR's "
        "newest checkpoint; env, buffer and counters start fresh; same algo and network sizes; "
        "one seed is copied to all",
    )
    train.add_argument("--overwrite", action="store_true", help="replace the files of a run already in --out")
    train.add_argument("--quiet", action="store_true", help="no progress lines")
    train.add_argument("--dry-run", action="store_true", help="print the resolved config as JSON and exit")

    sweep = sub.add_parser(
        "sweep",
        help="values x seeds in one vmap: the cartesian product of --grid values, every point with --seeds",
        formatter_class=fmt,
        description=textwrap.dedent(
            """\
            Run the cartesian product of --grid values, each point with --seeds seeds. Vmappable keys
            (marked "vmappable" in the field list below) become leaves of the train state, so all their
            points x seeds run in ONE compiled program; any other (structural) key - widths, N, h,
            utd_ratio, num_envs, the sampler - groups the points into separate programs, run one after
            another. A memory planner splits a group into several programs, or refuses, when its replay
            buffers would not fit (--memory-fraction of the device).

            Every program checkpoints (train.checkpoint_interval, and at its end) into
            --out/programs/N. Ctrl-C or SIGTERM checkpoints at the end of the current chunk and exits
            with 128+signal; the same command with --resume then continues the sweep: finished
            programs are skipped, the interrupted one continues from its newest checkpoint (its rows
            past that checkpoint are dropped and recomputed), the rest run normally; eval.csv and
            train.csv end up with the rows of an uninterrupted sweep. --resume refuses (exit 2, files
            untouched) when the grid, env, algo, seeds or config differ from --out/sweep.json.

            examples:
              mjxrl sweep --env hopper --algo aqe --seeds 8 --grid algo.keep_k=8,12,16,20
              mjxrl sweep --env point --seeds 2 --grid algo.critic_lr=1e-3,3e-4 \\
                  --grid algo.hidden_sizes=[64,64],[128,128]
              mjxrl sweep --env hopper --algo sop --grid-file grid.toml
                  (grid.toml: [grid] with "buffer.ere_eta0" = [0.994, 0.996])
              mjxrl sweep --env hopper --algo aqe --seeds 8 --grid algo.keep_k=8,12,16,20 \\
                  --out runs/keep-k --resume    (continue that sweep after a stop or crash)
            """
        ),
        epilog=_config_help(),
    )
    _add_run_args(sweep, env_required=True)
    sweep.add_argument(
        "--grid", action="append", default=[], metavar="KEY=V1,V2,...", help="one swept key and its values"
    )
    sweep.add_argument("--grid-file", metavar="FILE", help="TOML file with a [grid] table of key = [values]")
    sweep.add_argument("--out", help="sweep directory (default runs/sweep-ENV-ALGO-TIMESTAMP)")
    sweep.add_argument(
        "--overwrite", action="store_true", help="replace the files of a sweep already in --out"
    )
    sweep.add_argument(
        "--resume",
        action="store_true",
        help="continue the interrupted sweep in --out (give the sweep's own --env/--algo/--seeds/--steps/"
        "--grid/--set/--config; only train.checkpoint_interval and train.devices may change)",
    )
    sweep.add_argument("--quiet", action="store_true", help="no progress lines")
    sweep.add_argument(
        "--dry-run", action="store_true", help="print the plan (points, programs, memory estimate) and exit"
    )
    sweep.add_argument(
        "--memory-fraction",
        type=Number(float, maximum=1, above=0),
        default=0.8,
        help="fraction of the device's memory the planner lets one program's replay buffers use "
        "(default 0.8)",
    )
    sweep.add_argument(
        "--early-at",
        type=Number(int, 1),
        help="env steps of the summary's early-stage column (default min(100K, half the run))",
    )

    bench = sub.add_parser(
        "bench",
        help="print one JSON line: raw env-steps/s, training env-steps/s, updates/s, compile times",
        formatter_class=fmt,
        epilog=_config_help(),
    )
    _add_run_args(bench, env_required=True)
    bench.add_argument("--num-envs", type=Number(int, 1), help="envs per seed (env.num_envs)")
    bench.add_argument(
        "--raw-steps",
        type=Number(int, 1),
        default=200,
        help="scan length of the raw env measurement (default 200)",
    )
    bench.add_argument(
        "--chunks",
        type=Number(int, 1),
        default=2,
        help="timed training chunks after the compile chunk (default 2)",
    )
    bench.add_argument("--no-train", action="store_true", help="measure raw env stepping only")
    bench.add_argument(
        "--learner",
        action="store_true",
        help="instead: critic updates/s of the learner alone on synthetic batches (no env)",
    )
    bench.add_argument(
        "--brax",
        action="store_true",
        help="instead: brax's SAC trainer and ours on the same env object and settings (num_envs, "
        "utd, batch, replay, lr, gamma, tau, widths, steps), env-steps/s and eval returns of both",
    )
    bench.add_argument(
        "--breakdown",
        action="store_true",
        help="also: time the env, the configured sampler and the learner alone at the loop's shapes, "
        "and report each one's ms per loop iteration, its fraction of the loop, and the loop's "
        "fraction of the env and learner ceilings",
    )
    bench.add_argument(
        "--presets",
        action="store_true",
        help="instead: speed and one-step fidelity of every physics preset on the raw task "
        "(seeds x num_envs envs, --raw-steps steps; one JSON line per preset)",
    )
    bench.add_argument(
        "--batches",
        metavar="B1,B2,...",
        help="instead: the raw env ceiling at each total batch size (1 seed x B envs, random actions; "
        "one JSON line per batch; with --set env.physics_preset=... for another preset)",
    )
    bench.add_argument(
        "--samplers",
        action="store_true",
        help="instead: microseconds per mini-batch of each replay sampler on a full buffer (buffer.capacity)",
    )

    from .offline import offline_cli

    offline_cli.add_parser(sub)
    from .offline import dataset_cli

    dataset_cli.add_parser(sub)
    from . import reproduce

    reproduce.add_parser(sub)

    plot = sub.add_parser("plot", help="learning curves (mean +/- std over seeds) of run directories")
    plot.add_argument(
        "runs",
        nargs="+",
        metavar="RUN_DIR",
        help="directories written by `mjxrl train`, `mjxrl sweep` or `mjxrl offline` (x axis: env steps; "
        "epochs for offline runs)",
    )
    plot.add_argument(
        "--metric",
        default="return_mean",
        help="eval.csv or train.csv column(s), comma-separated: one row of panels each "
        "(e.g. return_mean,alpha,entropy,mu_abs_mean,saturated_frac,q_bias_mean)",
    )
    plot.add_argument("--out", default="fig.png", help="figure file, .png or .svg (default fig.png)")
    plot.add_argument("--title", help="figure title")

    table = sub.add_parser("table", help="thesis-style tables (Markdown or CSV) of run directories")
    table.add_argument(
        "runs", nargs="+", metavar="RUN_DIR", help="directories written by `mjxrl train` or `mjxrl sweep`"
    )
    table.add_argument(
        "--kind",
        required=True,
        choices=("early", "late", "efficiency"),
        help="early/late: return at --at env steps; efficiency: env steps to reach --threshold",
    )
    table.add_argument(
        "--at",
        type=Number(float, above=0),
        help="env steps (early default 100000; late default: last common evaluation)",
    )
    table.add_argument("--threshold", type=Number(float), help="return to reach (efficiency)")
    table.add_argument("--baseline", help="algo (or group label) the ratio columns compare against")
    table.add_argument("--metric", default="return_mean", help="eval.csv column (default return_mean)")
    table.add_argument("--out", help="write .md or .csv (default: print Markdown)")

    render = sub.add_parser("render", help="video of a policy rolled out in a run's env (MP4 or GIF)")
    render.add_argument("source", metavar="RUN_DIR_OR_CONFIG", help="run directory, config .json or .toml")
    render.add_argument(
        "--episodes", type=Number(int, 1), default=1, help="episodes, one after another (default 1)"
    )
    render.add_argument(
        "--out", help="video file, .mp4 (needs imageio-ffmpeg) or .gif (default video.mp4, else video.gif)"
    )
    render.add_argument(
        "--policy",
        default="auto",
        choices=("auto", "trained", "init", "random"),
        help="auto: trained if the run has a checkpoint, else init; trained: the newest checkpoint's "
        "policy; init: freshly initialised (untrained) params; random: uniform actions",
    )
    render.add_argument(
        "--seed", type=Number(int, 0), help="PRNG seed of resets, init and actions (default train.seed)"
    )
    render.add_argument(
        "--max-steps", type=Number(int, 1), help="env steps per episode (default the time limit)"
    )
    render.add_argument(
        "--width", type=Number(int, 1), default=320, help="frame width in pixels (default 320)"
    )
    render.add_argument(
        "--height", type=Number(int, 1), default=240, help="frame height in pixels (default 240)"
    )
    render.add_argument(
        "--fps", type=Number(float, above=0), default=30.0, help="target frame rate (real time)"
    )
    return parser


def _resolve(args: argparse.Namespace, extra_sets: Sequence[str] = ()):
    from .config import resolve

    sets = list(args.set)
    if args.seeds is not None:
        sets.append(f"train.num_seeds={args.seeds}")
    if args.steps is not None:
        sets.append(f"train.num_env_steps={args.steps}")
    if getattr(args, "num_envs", None) is not None:
        sets.append(f"env.num_envs={args.num_envs}")
    cfg = resolve(args.env, args.algo, files=args.config, sets=[*sets, *extra_sets])
    _process_options(cfg)
    return cfg


def _process_options(cfg) -> None:
    """Settings of the whole process that must precede the first device use (XLA reads its flags
    when the backend starts): ``train.xla_command_buffers``."""
    from .train import apply_xla_command_buffers

    apply_xla_command_buffers(cfg.train.xla_command_buffers)


def _first_line(doc: str | None) -> str:
    lines = (doc or "").strip().splitlines()
    return lines[0].strip() if lines else ""


def cmd_list() -> int:
    """Every env, online algo and offline learner, one line each: the env class's docstring, the
    algo preset's header comment (configs/algo/<name>.toml), the offline config class's docstring."""
    from .algos import list_algos
    from .config import preset_summary
    from .envs import env_class, list_envs
    from .offline.registry import get, list_offline_algos

    sections = [
        ("envs (train --env)", [(n, _first_line(env_class(n).__doc__)) for n in list_envs()]),
        ("algos (train --algo)", [(n, preset_summary("algo", n)) for n in list_algos()]),
        (
            "offline learners (offline --algo)",
            [(n, _first_line(get(n).config_cls.__doc__)) for n in list_offline_algos()],
        ),
    ]
    width = max(len(n) for _, rows in sections for n, _ in rows)
    for i, (title, rows) in enumerate(sections):
        print(("\n" if i else "") + f"{title}:")
        for name, text in rows:
            print(f"  {name:<{width}}  {text}".rstrip())
    return 0


#: Fields a resumed run may change: they do not alter what the run has computed so far.
RESUMABLE_FIELDS = {"train.num_env_steps", "train.checkpoint_interval", "train.tensorboard", "train.devices"}


class _Resume:
    """What ``--resume RUN_DIR`` continues: the config, the checkpoints to try (newest readable first;
    older ones are the fall-backs past a damaged one), the newest's meta, and notes to print."""

    def __init__(self, cfg, candidates, meta, damaged, edited):
        self.cfg, self.candidates, self.meta = cfg, candidates, meta
        self.damaged = damaged  # [(folder, error)] of newer checkpoints whose meta.json is unreadable
        self.edited = edited  # [(key, value in config.json, value used)]: _edited_fields

    @property
    def finished(self) -> bool:
        return int(self.meta["env_steps"]) >= self.cfg.train.num_env_steps


def _flat_config(d: dict, prefix: str = "") -> dict:
    """``{"algo": {"gamma": 0.99}}`` -> ``{"algo.gamma": 0.99}`` (env.task stays one value)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and k != "task":
            out.update(_flat_config(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _edited_fields(run_dir: str, saved: dict, used: dict) -> list[tuple[str, Any, Any]]:
    """``(key, value in config.json, value used)`` of every field where ``run_dir/config.json``
    differs from the checkpoint's config ``saved`` (a user's edit, or the --steps of a session that
    stopped before its first checkpoint) and the resume does not use the file's value (``used``: the
    checkpoint's config with this command's --steps/--set)."""
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            on_disk = json.load(f)
    except (OSError, ValueError):
        return []
    if not isinstance(on_disk, dict):
        return []
    plain = lambda x: _flat_config(json.loads(json.dumps(x, default=str)))
    disk, ckpt, now = plain(on_disk), plain(saved), plain(used)
    keys = sorted(set(disk) | set(ckpt))
    return [
        (k, disk.get(k), now.get(k)) for k in keys if disk.get(k) != ckpt.get(k) and disk.get(k) != now.get(k)
    ]


def _resume_config(args: argparse.Namespace) -> _Resume:
    """What ``--resume RUN_DIR`` continues (``_Resume``); ConfigError on any mismatch."""
    from . import checkpoint
    from .config import ConfigError, merge, parse_set, resolve, to_dict
    from .logging import unfinished_note

    given = [
        flag
        for flag, on in (
            ("--out", args.out),
            ("--env", args.env),
            ("--algo", args.algo),
            ("--config", args.config),
            ("--seeds", args.seeds is not None),
            ("--init-from", args.init_from),
            ("--overwrite", args.overwrite),
        )
        if on
    ]
    if given:
        raise ConfigError(
            f"--resume RUN_DIR continues the run there with its own config: leave out {', '.join(given)}; "
            f"only --steps and --set of {', '.join(sorted(RESUMABLE_FIELDS))} may be given"
        )
    candidates = checkpoint.complete(args.resume)
    if not candidates:
        note = unfinished_note(os.path.abspath(args.resume))
        note = (
            f": it holds a run {note}; run the same `mjxrl train` command again with --overwrite to "
            "start it afresh"
            if note
            else ""
        )
        raise ConfigError(
            f"--resume {args.resume}: no complete checkpoint in {args.resume}/checkpoints{note}"
        )
    damaged, meta = [], None
    for path in candidates:  # the newest checkpoint whose meta.json reads
        try:
            meta = checkpoint.read_meta(path)
            break
        except checkpoint.DamagedCheckpointError as e:
            damaged.append((path, e))
        except checkpoint.CheckpointError as e:
            raise ConfigError(f"--resume {args.resume}: {e}") from None
    if meta is None:
        raise ConfigError(
            f"--resume {args.resume}: every checkpoint is damaged ({'; '.join(str(e) for _, e in damaged)})"
        )
    try:
        saved = resolve(extra=meta["config"])
    except (ConfigError, KeyError) as e:
        raise ConfigError(f"--resume {args.resume}: checkpoint {candidates[len(damaged)]}: {e}") from None
    sets = list(args.set) + ([f"train.num_env_steps={args.steps}"] if args.steps is not None else [])
    raw = meta["config"]
    for item in sets:  # the user's changes go on top of the saved config
        raw = merge(raw, parse_set(item))
    cfg = resolve(extra=raw)

    changed = sorted(
        k for k, v in _flat_config(to_dict(cfg)).items() if _flat_config(to_dict(saved)).get(k) != v
    )
    bad = [k for k in changed if k not in RESUMABLE_FIELDS]
    if bad:
        raise ConfigError(
            f"--resume {args.resume}: cannot change {', '.join(bad)} of a checkpointed run; "
            f"a resume may change only {', '.join(sorted(RESUMABLE_FIELDS))}"
        )
    if cfg.train.num_env_steps < meta["env_steps"]:
        raise ConfigError(
            f"--resume: train.num_env_steps={cfg.train.num_env_steps} is below the checkpoint's "
            f"{meta['env_steps']}"
        )
    edited = _edited_fields(args.resume, to_dict(saved), to_dict(cfg))
    return _Resume(cfg, candidates[len(damaged) :], meta, damaged, edited)


def _edited_note(run_dir: str, edited: list[tuple[str, Any, Any]]) -> str:
    """The warning for a config.json that differs from the checkpoint's config."""
    shown = "; ".join(
        f"{k}: {json.dumps(disk)} in config.json, {json.dumps(used)} used" for k, disk, used in edited[:8]
    )
    more = f" and {len(edited) - 8} more" if len(edited) > 8 else ""
    text = (
        f"{run_dir}/config.json differs from the config its checkpoint was saved with ({shown}{more}); "
        "a resume continues the checkpoint's config (with this command's --steps/--set), so these "
        "values of config.json are discarded and the file is rewritten"
    )
    flags = [f"--set {k}={json.dumps(disk)}" for k, disk, _ in edited if k in RESUMABLE_FIELDS]
    if flags:
        text += f"; to apply those a resume may change, give {' '.join(flags)}"
    return text


class _StopOnSignal:
    """SIGINT/SIGTERM ask the run to checkpoint at the next chunk boundary and exit; a second one aborts."""

    def __init__(self):
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self):
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signum is not None:  # second signal: stop now (the last checkpoint is kept)
            raise KeyboardInterrupt
        self.signum = signum
        print(
            "\nmjxrl: stop requested; saving a checkpoint at the end of this chunk (again to abort)",
            file=sys.stderr,
        )

    def requested(self) -> bool:
        return self.signum is not None

    def __exit__(self, *exc):
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def _warm_start(program, cfg, source: str):
    """Initial state of a new run whose learner comes from ``source``'s newest checkpoint."""
    import jax

    from . import checkpoint
    from .config import ConfigError
    from .train import seed_keys

    path = checkpoint.latest(source)
    if path is None:
        raise ConfigError(f"--init-from {source}: no complete checkpoint in {source}/checkpoints")
    state = program.init(seed_keys(cfg))
    try:
        learner = checkpoint.restore_part(path, jax.eval_shape(lambda: state.learner), ".learner")
    except checkpoint.CheckpointError as e:
        raise ConfigError(f"--init-from {source}: {e}") from None
    return state._replace(learner=learner), path


class _NullWriter:
    """The run writer of the non-writing processes of a multi-host run."""

    def train_row(self, *args: Any) -> None:
        pass

    def eval_row(self, env_steps: int, result: dict) -> list[dict[str, float]]:
        return []

    def close(self) -> None:
        pass


def _restore_intact(res: _Resume, template, run_dir: str):
    """(state, meta, folder) of the newest of ``res.candidates`` that restores; a damaged newer one is
    set aside (``checkpoint.set_aside``) once an older one has restored, with a warning."""
    from . import checkpoint
    from .config import ConfigError

    damaged = list(res.damaged)
    for path in res.candidates:
        try:
            meta = checkpoint.read_meta(path)
            state = checkpoint.restore(path, template)
        except checkpoint.DamagedCheckpointError as e:
            damaged.append((path, e))
            continue
        except checkpoint.CheckpointError as e:
            raise ConfigError(f"--resume {run_dir}: {e}") from None
        for bad, e in damaged:
            kept = checkpoint.set_aside(bad)
            print(
                f"mjxrl: warning: {e}; resuming from the newest intact checkpoint, {path} "
                f"({int(meta['env_steps']):,} env steps per seed); the damaged one is kept as {kept}",
                file=sys.stderr,
            )
        return state, meta, path
    raise ConfigError(
        f"--resume {run_dir}: no intact checkpoint ({'; '.join(str(e) for _, e in damaged)}); the run's "
        "files are untouched"
    )


def _finished_message(out: str, cfg, meta) -> str:
    steps, log = int(meta["env_steps"]), cfg.train.log_interval
    return (
        f"mjxrl train: {out} is finished: its checkpoint is at {steps:,} env steps per seed, its "
        f"train.num_env_steps; nothing to do (nothing was changed). To train it further: mjxrl train "
        f"--resume {out} --steps N with N > {steps:,}, a multiple of train.log_interval={log:,} "
        f"(e.g. --steps {2 * steps})"
    )


def _before_first_checkpoint(out: str, args: argparse.Namespace) -> str:
    """Clean-up of a NEW run that failed before its first checkpoint: with --overwrite, the run it was
    replacing is put back; otherwise its files are kept (for the error's diagnosis) and the returned
    note says the directory cannot be resumed, only overwritten."""
    from .logging import undo_overwrite

    if args.overwrite and undo_overwrite(out):
        return f"no checkpoint had been written, so the run {out} held before --overwrite is back in place"
    return (
        f"no checkpoint had been written, so {out} cannot be resumed; once the cause is fixed, run the "
        "same command again with --overwrite (it replaces these files)"
    )


def cmd_train(args: argparse.Namespace) -> int:
    from . import checkpoint
    from .config import ConfigError, short_run_warnings, to_json
    from .distributed import is_main
    from .logging import Progress, RunWriter, check_out_dir, finish_overwrite, prepare_out_dir, record_session
    from .sweep import check_fits
    from .train import UnsafeStateError, build, compile_program, entry_mesh, run, seed_keys

    start, resume_at, init_path, res = None, None, None, None
    if args.resume:
        res = _resume_config(args)
        cfg = res.cfg
        _process_options(cfg)
        out = os.path.abspath(args.resume)
    else:
        if not args.env:
            raise ConfigError("mjxrl train needs --env ENV (see `mjxrl list`), or --resume RUN_DIR")
        cfg = _resolve(args)
        out = None
    if args.dry_run:
        print(to_json(cfg))
        return 0
    if res is not None and res.finished:  # nothing to run: no compile, no new session in run.json
        if res.edited:
            print(f"mjxrl: warning: {_edited_note(out, res.edited)}", file=sys.stderr)
        print(_finished_message(out, cfg, res.meta), file=sys.stderr)
        print(out)
        return 0
    if not args.resume:
        out = args.out or os.path.join(
            "runs", f"{cfg.env.name}-{cfg.algo.name}-{time.strftime('%Y%m%d-%H%M%S')}"
        )
        if is_main():
            check_out_dir(out, overwrite=args.overwrite)  # refuse before compiling or warm-starting
    components = build(cfg)
    mesh = entry_mesh(cfg.train.num_seeds, cfg.train.devices)
    check_fits(cfg, devices=1 if mesh is None else mesh.devices.size, components=components)
    if is_main():
        for w in short_run_warnings(cfg) if not args.resume else []:
            print(f"mjxrl: warning: {w}", file=sys.stderr)
        if res is not None and res.edited:
            print(f"mjxrl: warning: {_edited_note(out, res.edited)}", file=sys.stderr)
    program = compile_program(cfg, components=components)
    if args.resume:
        import jax

        template = jax.eval_shape(program.init, seed_keys(cfg))
        state, meta, _ = _restore_intact(res, template, args.resume)
        start = (state, int(meta["chunk"]))
        resume_at = int(meta["env_steps"])
    else:
        if args.init_from:
            state, init_path = _warm_start(program, cfg, args.init_from)
            start = (state, 0)
        if is_main():
            out = prepare_out_dir(out, overwrite=args.overwrite)
    fresh = is_main() and not args.resume  # a failure before its first checkpoint is cleaned up
    saved = {"env_steps": None}
    writer: Any = _NullWriter()
    try:
        if is_main():
            writer = RunWriter(out, cfg, tensorboard=cfg.train.tensorboard, resume_at=resume_at)
            env = program.components.env
            # C MuJoCo's plane-capsule contact frame (envs/contacts.py; impl=c is C MuJoCo itself)
            faithful = env.physics.faithful_contacts or env.impl == "c"
            extra = {"physics_impl": env.impl, "faithful_contacts": faithful}
            if init_path:
                extra["init_from"] = os.path.abspath(init_path)
            warnings = record_session(out, resume_at or 0, extra)
        else:  # another host of a multi-host run: computes its entries, process 0 writes the files
            warnings, args.quiet = [], True
        progress = Progress(
            cfg.train.num_env_steps, cfg.train.num_seeds, quiet=args.quiet, start_env_steps=resume_at or 0
        )
        for w in warnings:
            print(
                f"mjxrl: warning: since the last session of this run, {w}; the resumed run may not "
                "repeat the uninterrupted one bit for bit",
                file=sys.stderr,
            )
        if not args.quiet:
            verb = f"resuming at {resume_at:,} env steps" if resume_at is not None else "training"
            if init_path:
                verb += f" from the learner of {init_path}"
            print(
                f"mjxrl: {verb} {cfg.algo.name} on {cfg.env.name}, {cfg.train.num_seeds} seed(s) -> {out}",
                file=sys.stderr,
            )
            print("mjxrl: compiling (the first chunk includes compile time) ...", file=sys.stderr)

        def on_chunk(env_steps, row, sps):
            writer.train_row(env_steps, row, sps)
            progress.chunk(env_steps, sps)

        def on_eval(env_steps, result):
            progress.eval(writer.eval_row(env_steps, result))

        def on_checkpoint(state, chunks_done, env_steps):
            checkpoint.save(out, state, cfg, chunks_done, env_steps)
            if saved["env_steps"] is None and fresh and args.overwrite:
                finish_overwrite(out)  # the new run has proven itself: the replaced one goes now
            saved["env_steps"] = env_steps

        stopper = _StopOnSignal()
        try:
            with stopper:
                run(
                    cfg,
                    on_chunk=on_chunk,
                    on_eval=on_eval,
                    program=program,
                    on_checkpoint=on_checkpoint,
                    start=start,
                    should_stop=stopper.requested,
                )
        finally:
            progress.finish()
    except UnsafeStateError as e:
        writer.close()
        if fresh and saved["env_steps"] is None:
            kept = _before_first_checkpoint(out, args)
        else:
            last = checkpoint.latest(out)
            kept = f"the last good checkpoint is {last}; files written so far are kept"
        print(f"\nmjxrl train: error: {e} {kept}", file=sys.stderr)
        return EXIT_NONFINITE
    except BaseException:
        writer.close()
        if fresh and saved["env_steps"] is None:
            print(f"mjxrl train: {_before_first_checkpoint(out, args)}", file=sys.stderr)
        raise
    finally:
        writer.close()
    if stopper.signum is not None:
        print(
            f"mjxrl: stopped by signal {stopper.signum} after {saved['env_steps']:,} env steps per seed; "
            f"continue with: mjxrl train --resume {out}",
            file=sys.stderr,
        )
        print(out)
        return 128 + stopper.signum
    if is_main():
        print(progress.summary(out), file=sys.stderr)
    print(out)
    return 0


def _sweep_command(args: argparse.Namespace, out: str) -> str:
    """The command line that resumes this sweep."""
    import shlex

    argv = ["mjxrl", "sweep", "--env", args.env]
    argv += ["--algo", args.algo] if args.algo else []
    argv += ["--seeds", str(args.seeds)] if args.seeds is not None else []
    argv += ["--steps", str(args.steps)] if args.steps is not None else []
    for flag, items in (("--config", args.config), ("--set", args.set), ("--grid", args.grid)):
        for item in items:
            argv += [flag, item]
    argv += ["--grid-file", args.grid_file] if args.grid_file else []
    argv += ["--memory-fraction", str(args.memory_fraction)] if args.memory_fraction != 0.8 else []
    argv += ["--early-at", str(args.early_at)] if args.early_at is not None else []
    argv += ["--quiet"] if args.quiet else []
    return shlex.join([*argv, "--out", out, "--resume"])


def cmd_sweep(args: argparse.Namespace) -> int:
    from .config import ConfigError, short_run_warnings
    from .logging import (
        OutputDirError,
        Progress,
        check_out_dir,
        finish_overwrite,
        has_checkpoint,
        prepare_out_dir,
        record_session,
        undo_overwrite,
    )
    from .sweep import check_resume, describe_plan, parse_grid, plan, resume_status, run_sweep
    from .train import UnsafeStateError

    if not 0 < args.memory_fraction <= 1:
        raise ConfigError(f"--memory-fraction {args.memory_fraction}: must be in (0, 1]")
    if args.resume and not args.out:
        raise ConfigError("--resume needs --out DIR: the directory of the sweep to continue")
    if args.resume and args.overwrite:
        raise ConfigError(
            "--resume continues the sweep in --out and --overwrite replaces it: give one or the other"
        )
    grid = parse_grid(args.grid, args.grid_file)
    sets = list(args.set)
    if args.steps is not None:
        sets.append(f"train.num_env_steps={args.steps}")
    if args.seeds is not None and args.seeds < 1:
        raise ConfigError(f"--seeds {args.seeds}: must be >= 1")
    seeds = args.seeds
    if seeds is None:
        seeds = _resolve(args).train.num_seeds
    p = plan(args.env, args.algo, grid, seeds, args.config, sets, memory_fraction=args.memory_fraction)
    status = None
    if args.resume:  # every check before anything in --out is written
        out = os.path.abspath(args.out)
        partition = check_resume(out, p)
        if partition != [q.points for q in p.programs]:  # keep the split the sweep ran with
            p = plan(
                args.env,
                args.algo,
                grid,
                seeds,
                args.config,
                sets,
                memory_fraction=args.memory_fraction,
                partition=partition,
            )
        status = resume_status(out, p)
    info = describe_plan(p)
    if args.dry_run:
        if status is not None:
            info["resume"] = [
                {"program": n, "complete": s.complete, "env_steps": s.env_steps} for n, s in enumerate(status)
            ]
        if args.out and not args.resume:  # the run itself would be refused: say so now
            try:
                check_out_dir(args.out, overwrite=args.overwrite)
            except OutputDirError as e:
                info["out_error"] = str(e)
        print(json.dumps(info, indent=1, default=str))
        return 0
    cfg0 = p.configs[0]
    if not args.resume:
        for w in dict.fromkeys(w for c in p.configs for w in short_run_warnings(c)):
            print(f"mjxrl: warning: {w}", file=sys.stderr)
        out = args.out or os.path.join(
            "runs", f"sweep-{cfg0.env.name}-{cfg0.algo.name}-{time.strftime('%Y%m%d-%H%M%S')}"
        )
        out = prepare_out_dir(out, overwrite=args.overwrite)
    extra: dict[str, Any] = {"sweep": {k: info[k] for k in ("grid", "vmapped_keys", "structural_keys")}}
    if status is not None:
        extra["resumed"] = [{"program": n, "env_steps": s.env_steps} for n, s in enumerate(status)]
    warnings = record_session(out, 0, extra)
    log = (lambda msg: None) if args.quiet else (lambda msg: print(f"mjxrl: {msg}", file=sys.stderr))
    if status is not None:
        for w in warnings:
            print(
                f"mjxrl: warning: since the last session of this sweep, {w}; the resumed programs may not "
                "repeat the uninterrupted ones bit for bit",
                file=sys.stderr,
            )
    verb = "resuming the sweep" if status is not None else "sweep"
    log(f"{verb} of {len(p.points)} point(s) x {seeds} seed(s), {cfg0.algo.name} on {cfg0.env.name} -> {out}")
    log(f"vmapped in one program: {', '.join(p.vmapped_keys) or '(none)'}")
    log(f"structural (one program per value): {', '.join(p.structural_keys) or '(none)'}")
    if status is not None:
        done = [n + 1 for n, s in enumerate(status) if s.complete]
        log(f"finished program(s), skipped: {', '.join(map(str, done)) or '(none)'}")
    progress: dict[str, Any] = {}

    def on_program(n, prog):
        structural = {k: p.points[prog.points[0]][k] for k in p.structural_keys}
        what = ", ".join(f"{k}={v}" for k, v in structural.items()) or "all points"
        est = info["programs"][n]["estimated_bytes"] / 2**20
        at = status[n].env_steps if status is not None else 0
        log(
            f"program {n + 1}/{len(p.programs)}: {what}; points {prog.points} x {seeds} seeds "
            f"= {len(prog.points) * seeds} entries, replay buffers ~{est:,.0f} MiB; "
            + (f"resuming at {at:,} env steps; " if at else "")
            + "compiling ..."
        )
        progress["p"] = Progress(
            prog.cfg.train.num_env_steps, len(prog.points) * seeds, quiet=args.quiet, start_env_steps=at
        )

    replacing = {"on": bool(args.overwrite)}  # --overwrite: the old sweep stays until a checkpoint

    def on_chunk(steps, row, sps):
        progress["p"].chunk(steps, sps)
        if replacing["on"] and has_checkpoint(out):
            finish_overwrite(out)
            replacing["on"] = False

    stopper = _StopOnSignal()
    try:
        with stopper:
            rows = run_sweep(
                p,
                out,
                on_program=on_program,
                on_chunk=on_chunk,
                on_eval=lambda steps, rows: progress["p"].eval(rows),
                on_program_end=lambda n: progress["p"].finish(),
                early_at=args.early_at,
                resume=args.resume,
                should_stop=stopper.requested,
            )
    except BaseException as e:
        if replacing["on"] and not has_checkpoint(out) and undo_overwrite(out):
            print(
                f"mjxrl sweep: no checkpoint had been written, so the sweep {out} held before --overwrite "
                "is back in place",
                file=sys.stderr,
            )
            replacing["on"] = False
        if not isinstance(e, UnsafeStateError):
            raise
        print(
            f"\nmjxrl sweep: error: {e}; files written so far and earlier checkpoints are kept in {out}",
            file=sys.stderr,
        )
        return EXIT_NONFINITE
    if replacing["on"]:  # stopped by a signal right after its first checkpoint, or before any
        if rows is not None or has_checkpoint(out):
            finish_overwrite(out)
        else:
            undo_overwrite(out)
    if rows is None:
        signum = stopper.signum or 0
        print(
            f"mjxrl: stopped by signal {signum}; the running program checkpointed at the end of its chunk; "
            f"continue with: {_sweep_command(args, out)}",
            file=sys.stderr,
        )
        print(out)
        return 128 + signum
    if not args.quiet and rows:
        with open(os.path.join(out, "summary.md")) as f:
            print(f.read(), file=sys.stderr, end="")
    print(out)
    return 0


def _raw_only_intervals(num_envs: int, keep: str = "") -> list[str]:
    """Sets for a bench that runs no training loop: the loop's intervals only have to stay valid
    multiples of ``num_envs``, so they become ``num_envs`` (except the keys named in ``keep``)."""
    keys = ("log_interval", "eval_interval", "num_env_steps")
    return [f"train.{k}={num_envs}" for k in keys if f"train.{k}" not in keep]


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import bench
    from .config import ConfigError

    user_keys = " ".join(args.set)
    extra = _raw_only_intervals(args.num_envs, keep=user_keys) if args.no_train and args.num_envs else []
    base = _resolve(args, extra)
    # Time chunks with updates running: start-up shorter than one chunk unless the user set it.
    if "algo.warmup_steps" not in user_keys:
        extra.append("algo.warmup_steps=0")
    if "algo.update_after" not in user_keys:
        extra.append(f"algo.update_after={base.env.num_envs}")
    cfg = _resolve(args, extra) if extra else base
    for flag, value in (("--raw-steps", args.raw_steps), ("--chunks", args.chunks)):
        if value < 1:
            raise ConfigError(f"{flag} {value}: must be >= 1")
    modes = [f"--{m}" for m in ("brax", "batches", "presets", "samplers", "learner") if getattr(args, m)]
    if args.breakdown and modes:
        modes.append("--breakdown")
    if len(modes) > 1:
        raise ConfigError(f"{' and '.join(modes)} are separate measurements: give one per command")
    if args.brax:
        from .bench import brax_side_by_side

        print(json.dumps({"env": cfg.env.name, "num_envs": cfg.env.num_envs, **brax_side_by_side(cfg)}))
        return 0
    if args.batches:
        from .bench import bench as bench_one

        try:
            batches = [int(b) for b in args.batches.split(",") if b.strip()]
        except ValueError:
            batches = []
        if not batches or min(batches) < 1:
            raise ConfigError(f"--batches {args.batches!r}: give positive integers, e.g. 1,16,256,4096")
        for b in batches:  # one process, so a later batch's failure keeps the earlier lines
            sets = ["train.num_seeds=1", f"env.num_envs={b}", *_raw_only_intervals(b)]
            one = _resolve(args, [*extra, *sets])
            print(json.dumps(bench_one(one, args.raw_steps, 0, skip_train=True)), flush=True)
        return 0
    if args.presets:
        from .bench import physics_presets

        for rec in physics_presets(cfg, args.raw_steps):
            print(json.dumps(rec), flush=True)
        return 0
    if args.samplers or args.learner:
        import jax

        from .bench import learner_rate, sampler_rates

        dev = jax.devices()[0]
        rec = {"env": cfg.env.name, "algo": cfg.algo.name, "seeds": cfg.train.num_seeds}
        rec.update(utd_ratio=cfg.algo.utd_ratio, device=getattr(dev, "device_kind", str(dev)))
        rec.update(sampler_rates(cfg) if args.samplers else learner_rate(cfg))
        print(json.dumps(rec))
        return 0
    if args.breakdown:
        if args.no_train:
            raise ConfigError("--breakdown times the training loop: drop --no-train")
        from .bench import breakdown

        print(json.dumps(breakdown(cfg, args.raw_steps, args.chunks)))
        return 0
    print(json.dumps(bench(cfg, args.raw_steps, args.chunks, skip_train=args.no_train)))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from .results import load_runs, plot

    metrics = [m.strip() for m in args.metric.split(",") if m.strip()]
    print(plot(load_runs(args.runs), metrics, args.out, title=args.title))
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    from .results import load_runs, make_table, write_table

    table = make_table(load_runs(args.runs), args.kind, args.at, args.threshold, args.baseline, args.metric)
    text = write_table(table, args.out)
    print(args.out if args.out else text, end="\n" if args.out else "")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from .render import render

    log = lambda msg: print(f"mjxrl render: {msg}", file=sys.stderr)
    summary = render(
        args.source,
        args.out,
        args.episodes,
        args.policy,
        args.seed,
        args.max_steps,
        args.width,
        args.height,
        args.fps,
        log=log,
    )
    print(json.dumps(summary))
    return 0


def _enable_compile_cache() -> None:
    """Persistent XLA compilation cache (~/.cache/mjxrl/jax) so repeated runs skip recompiling.

    ``JAX_COMPILATION_CACHE_DIR`` chooses another folder; ``MJXRL_NO_COMPILE_CACHE=1`` turns it off.
    """
    if os.environ.get("MJXRL_NO_COMPILE_CACHE") == "1" or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    import jax

    if jax.config.jax_compilation_cache_dir:  # already set (e.g. by the test suite)
        return
    path = os.path.join(os.path.expanduser("~"), ".cache", "mjxrl", "jax")
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)  # private: compiled programs are loaded from it
        os.chmod(path, 0o700)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mjxrl`` console script."""
    from .checkpoint import CheckpointError
    from .config import ConfigError, check_numbers
    from .distributed import DistributedError, initialize_from_env
    from .logging import OutputDirError
    from .render import RenderError
    from .results import ResultsError

    try:  # before anything touches a jax backend
        multihost = initialize_from_env()
    except DistributedError as e:
        print(f"mjxrl: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    parser = build_parser()
    args = parser.parse_args(argv)
    _enable_compile_cache()
    if multihost and args.command not in ("train", "list"):
        print(
            f"mjxrl {args.command}: error: only `mjxrl train` runs over several hosts (MJXRL_COORDINATOR "
            "is set); run it on one host, sharded over its devices with --set train.devices=N",
            file=sys.stderr,
        )
        return EXIT_USAGE
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        check_numbers(parser, args)  # every numeric option: finite and within its bounds
        if args.command == "list":
            return cmd_list()
        if args.command == "train":
            return cmd_train(args)
        if args.command == "bench":
            return cmd_bench(args)
        if args.command == "sweep":
            return cmd_sweep(args)
        if args.command == "offline":
            from .offline.offline_cli import cmd_offline

            return cmd_offline(args)
        if args.command == "reproduce":
            from . import reproduce

            return reproduce.handle(args)
        if args.command == "dataset":
            from .offline import dataset_cli

            return dataset_cli.handle(args)
        if args.command in ("plot", "table", "render"):
            return {"plot": cmd_plot, "table": cmd_table, "render": cmd_render}[args.command](args)
    except (ConfigError, OutputDirError, ResultsError, RenderError, CheckpointError) as e:
        print(f"mjxrl {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("mjxrl: interrupted; files written so far are kept", file=sys.stderr)
        return 130
    parser.error(f"unknown command {args.command}")
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
