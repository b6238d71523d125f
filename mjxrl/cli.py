"""``mjxrl COMMAND``: thin: parse, validate, call the library. Bad input exits with code 2."""

from __future__ import annotations

import argparse
import json
import os
import sys
import textwrap
from collections.abc import Sequence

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
        "configs/algo/ALGO.toml <- [tuned.ALGO] of configs/env/ENV.toml <- --config FILE <- --set"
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
        "--wandb",
        metavar="PROJECT",
        help="also log to this Weights & Biases project (train.wandb; --set train.wandb_mode=offline "
        "without a network)",
    )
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
    from .thesis import cli as reproduce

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

    evaluate = sub.add_parser(
        "eval",
        help="score a run's checkpoint with its own evaluation program (mean ± std return per seed)",
        description="Score a checkpoint of an `mjxrl train` run on the device with the run's own "
        "evaluation program and keys: the final checkpoint with the run's settings reproduces the run's "
        "last eval.csv rows. Seeds are indices 0 .. train.num_seeds - 1 into the run's seeds.",
    )
    evaluate.add_argument("run", metavar="RUN_DIR", help="run directory (or RUN_DIR/checkpoints/step_N)")
    evaluate.add_argument(
        "--episodes", type=Number(int, 1), help="episodes per seed (default the run's train.eval_episodes)"
    )
    evaluate.add_argument("--seeds", metavar="I,J,...", help="seed indices, e.g. 0,1 or 0-3 (default all)")
    evaluate.add_argument(
        "--checkpoint",
        type=Number(int, 0),
        metavar="STEP",
        help="env step of the checkpoint (default newest)",
    )
    evaluate.add_argument(
        "--stochastic", action="store_true", help="act with the exploring policy (default deterministic)"
    )
    evaluate.add_argument("--json", metavar="FILE", help="also write the results (every episode) as JSON")

    export = sub.add_parser(
        "export",
        help="write a run's actor as a plain .npz (weights + JSON spec) for numpy inference",
        description="Write one seed's deterministic actor of an `mjxrl train` run as an .npz of plain "
        "arrays with a JSON spec; mjxrl.export.numpy_policy (docs/api.md) runs it with numpy alone.",
    )
    export.add_argument("run", metavar="RUN_DIR", help="run directory (or RUN_DIR/checkpoints/step_N)")
    export.add_argument("--out", required=True, metavar="FILE", help="the .npz file to write")
    export.add_argument("--seed", type=Number(int, 0), default=0, help="seed index (default 0)")
    export.add_argument(
        "--checkpoint",
        type=Number(int, 0),
        metavar="STEP",
        help="env step of the checkpoint (default newest)",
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
    if getattr(args, "wandb", None):
        sets.append(f"train.wandb={json.dumps(args.wandb)}")
    cfg = resolve(args.env, args.algo, files=args.config, sets=[*sets, *extra_sets])
    _process_options(cfg)
    return cfg


def _process_options(cfg) -> None:
    """Settings of the whole process that must precede the first device use (XLA reads its flags
    when the backend starts): ``train.xla_command_buffers``."""
    from .trainer import apply_xla_command_buffers

    apply_xla_command_buffers(cfg.train.xla_command_buffers)


def _first_line(doc: str | None) -> str:
    lines = (doc or "").strip().splitlines()
    return lines[0].strip() if lines else ""


def cmd_list() -> int:
    """Every env, online algo and offline learner, one line each: the env class's docstring, the
    algo preset's header comment (configs/algo/<name>.toml), the offline config class's docstring."""
    from .algos import learner_of, list_algos
    from .config import preset_summary
    from .envs import env_class, list_envs
    from .offline.registry import get, list_offline_algos

    sections = [
        ("envs (train --env)", [(n, _first_line(env_class(n).__doc__)) for n in list_envs()]),
        (
            "ecosystem envs (train --env; docs/envs.md)",
            [
                ("brax:NAME", "a Brax env, e.g. brax:ant (an unknown NAME lists the installed ones)"),
                (
                    "playground:NAME",
                    "a MuJoCo Playground env, e.g. playground:CartpoleBalance "
                    "(pip install 'mjxrl[playground]')",
                ),
            ],
        ),
        (
            "algos (train --algo; [learner])",
            [(n, f"[{learner_of(n).name}] {preset_summary('algo', n)}") for n in list_algos()],
        ),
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


def _exit_code(outcome) -> int:
    """The exit code of a finished session (``session.Outcome``); prints the run directory, except
    after an unsafe-state stop (which the session has reported)."""
    if outcome.unsafe:
        return EXIT_NONFINITE
    print(outcome.out)
    return 128 + outcome.signum if outcome.signum is not None else 0


def cmd_train(args: argparse.Namespace) -> int:
    from . import session
    from .config import ConfigError, to_json

    res = None
    if args.resume:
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
                "--resume RUN_DIR continues the run there with its own config: leave out "
                f"{', '.join(given)}; only --steps and --set of "
                f"{', '.join(sorted(session.RESUMABLE_FIELDS))} may be given"
            )
        sets = list(args.set) + ([f"train.num_env_steps={args.steps}"] if args.steps is not None else [])
        sets += [f"train.wandb={json.dumps(args.wandb)}"] if args.wandb else []
        res = session.resume_config(args.resume, sets)
        cfg = res.cfg
        _process_options(cfg)
    else:
        if not args.env:
            raise ConfigError("mjxrl train needs --env ENV (see `mjxrl list`), or --resume RUN_DIR")
        cfg = _resolve(args)
    if args.dry_run:
        print(to_json(cfg))
        return 0
    outcome = session.train(
        cfg, args.out, resume=res, init_from=args.init_from, overwrite=args.overwrite, quiet=args.quiet
    )
    return _exit_code(outcome)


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
    from . import session
    from .config import ConfigError
    from .logging import OutputDirError, check_out_dir
    from .sweep import describe_plan, parse_grid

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
    # With --resume, every check against the sweep in --out comes before anything there is written.
    p, status = session.plan_sweep(
        args.env,
        args.algo,
        grid,
        seeds,
        args.config,
        sets,
        memory_fraction=args.memory_fraction,
        resume_out=args.out if args.resume else None,
    )
    if args.dry_run:
        info = describe_plan(p)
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
    outcome = session.sweep(
        p,
        args.out,
        status=status,
        overwrite=args.overwrite,
        quiet=args.quiet,
        early_at=args.early_at,
        resume_command=lambda out: _sweep_command(args, out),
    )
    return _exit_code(outcome)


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
    from .envs import EnvModuleError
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
            from .thesis import cli as reproduce

            return reproduce.handle(args)
        if args.command == "dataset":
            from .offline import dataset_cli

            return dataset_cli.handle(args)
        if args.command in ("plot", "table", "render", "eval", "export"):
            return {
                "plot": cmd_plot,
                "table": cmd_table,
                "render": cmd_render,
                "eval": cmd_eval,
                "export": cmd_export,
            }[args.command](args)
    except (ConfigError, OutputDirError, ResultsError, RenderError, CheckpointError, EnvModuleError) as e:
        print(f"mjxrl {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("mjxrl: interrupted; files written so far are kept", file=sys.stderr)
        return 130
    parser.error(f"unknown command {args.command}")
    return EXIT_USAGE


def cmd_eval(args: argparse.Namespace) -> int:
    from .policy import PolicyError, evaluate, format_table, parse_seeds

    try:
        res = evaluate(
            args.run,
            parse_seeds(args.seeds),
            args.episodes,
            args.checkpoint,
            deterministic=not args.stochastic,
        )
    except PolicyError as e:
        print(f"mjxrl eval: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(format_table(res))
    if args.json:
        folder = os.path.dirname(os.path.abspath(args.json))
        os.makedirs(folder, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
            f.write("\n")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .export import export_policy
    from .policy import PolicyError

    try:
        spec = export_policy(args.run, args.out, args.seed, args.checkpoint)
    except PolicyError as e:
        print(f"mjxrl export: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    src = spec["source"]
    print(
        f"{args.out}: {spec['algo']} actor {spec['layer_sizes']} of seed {src['seed']} at "
        f"{src['env_steps']:,} env steps ({src['checkpoint']})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
