"""``mjxrl dataset generate|info|convert``: offline datasets of thesis section 5.3.1 (docs/datasets.md).

Thin: parse, validate, call ``mjxrl.offline.generate`` / ``mjxrl.offline.io``. Bad input exits with
code 2 and a message, before any work is done and without touching existing files.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from collections.abc import Sequence
from typing import Any

EXIT_USAGE = 2

_DESCRIPTION = """\
Offline datasets (thesis section 5.3.1), written as Minari dataset directories (default) or
D4RL-layout .hdf5 files (--out ending in .hdf5/.h5).

  training batch:   the whole replay stream of an online run (the BCQ authors' DDPG, ddpg-bcq,
                    with sigma 0.5 / 0.1 as in the thesis; or SAC),
                    one dataset per seed (--seeds, default 2: ...-seed0-v0, ...-seed1-v0):
    mjxrl dataset generate --kind training --env hopper --algo ddpg-bcq --sigma 0.5 \\
        --out data/hopper-ddpg0.5-v0
  execution batch:  a trained policy held fixed (sigma 0: deterministic; own: its exploration), from
                    a run's newest checkpoint or one RUN/checkpoints/step_<N> folder; one per seed:
    mjxrl dataset generate --kind execution --run runs/hopper-sac --sigma 0 --out data/hopper-sac-exec-v0
  with oracle continuation returns (section 5.3.3: each time-limit episode continued to 2000 steps by
  the same policy; for `mjxrl offline --set algo.returns=oracle`; training batches: by the learner
  of the nearest chunk boundary, at most train.log_interval / 2 env steps away):
    mjxrl dataset generate --kind execution --run runs/hopper-sac --sigma 0 --oracle-horizon 2000 \\
        --out data/hopper-sac-exec-oracle-v0
    mjxrl dataset generate --kind training --env hopper --algo ddpg-bcq --sigma 0.5 --oracle-horizon 2000 \\
        --out data/hopper-ddpg0.5-oracle-v0
  inspect / convert:
    mjxrl dataset info data/hopper-ddpg0.5-seed0-v0
    mjxrl dataset convert data/hopper-ddpg0.5-seed0-v0 data/hopper-ddpg0.5-seed0.hdf5
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``dataset`` (with its ``generate``, ``info``, ``convert`` actions) on ``subparsers``."""
    from ..config import Number

    fmt = argparse.RawDescriptionHelpFormatter
    parser = subparsers.add_parser(
        "dataset",
        help="offline datasets: generate training/execution batches, info, convert (Minari <-> HDF5)",
        description=_DESCRIPTION,
        formatter_class=fmt,
    )
    sub = parser.add_subparsers(dest="dataset_command", metavar="ACTION")

    gen = sub.add_parser(
        "generate",
        help="generate a training or execution batch on the device",
        description=_DESCRIPTION,
        formatter_class=fmt,
    )
    gen.add_argument(
        "--kind",
        required=True,
        choices=("training", "execution"),
        help="training: replay stream of an online run; execution: rollouts of a trained policy",
    )
    gen.add_argument(
        "--out",
        required=True,
        metavar="PATH",
        help="Minari directory (name it NAME-v0 for minari.load_dataset) or .hdf5/.h5 file; with "
        "--seeds K > 1 (the default is 2), each seed's dataset goes to PATH with -seed<seed> inserted "
        "before -v<N> or the extension",
    )
    gen.add_argument(
        "--steps", type=Number(int, 1), default=1_000_000, help="transitions per dataset (default 1M)"
    )
    gen.add_argument("--format", choices=("minari", "hdf5"), help="default: from the --out extension")
    gen.add_argument("--overwrite", action="store_true", help="replace existing datasets at --out")
    gen.add_argument("--quiet", action="store_true", help="no progress lines")
    gen.add_argument(
        "--sigma",
        help="training: DDPG's exploration noise std in units of the action limit (algo.explore_sigma; "
        "default the algo preset's); execution: 0 (deterministic act) or own (the policy's exploration)",
    )
    tr = gen.add_argument_group("--kind training")
    tr.add_argument("--env", help="env name (see `mjxrl list`)")
    tr.add_argument(
        "--algo",
        help="online learner that generates the stream: ddpg-bcq (the BCQ authors' DDPG, the thesis' "
        "training batches) or sac; any `mjxrl list` algo",
    )
    gen.add_argument(
        "--seeds",
        type=Number(int, 1),
        default=2,
        help="datasets per scenario, one per seed (default 2, as in the thesis); training: vmapped "
        "in one program",
    )
    gen.add_argument(
        "--seed",
        type=Number(int, 0),
        help="first seed (seeds are SEED..SEED+K-1); training: train.seed (default the preset's); "
        "execution: the PRNG seed of resets and exploration (default 0)",
    )
    tr.add_argument("--config", action="append", default=[], metavar="FILE", help="TOML file(s) of overrides")
    tr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="one config override")
    ex = gen.add_argument_group("--kind execution")
    ex.add_argument(
        "--run",
        metavar="RUN_DIR",
        help="`mjxrl train` run directory (its newest checkpoint acts) or one of its "
        "checkpoints/step_<N> folders (an earlier, e.g. mediocre, policy)",
    )
    ex.add_argument(
        "--num-envs",
        type=Number(int, 1),
        help="envs rolled out side by side; divides --steps (default: the most, up to 1000, that "
        "leave each env at least one full episode)",
    )
    ex.add_argument(
        "--policy-seed", type=Number(int, 0), default=0, help="which of the run's seeds acts (default 0)"
    )
    gen.add_argument(
        "--oracle-horizon",
        type=Number(int),
        metavar="H",
        help="also record oracle continuation returns (thesis 5.3.3: H = 2000): every episode cut at the "
        "time limit, or by the end of the data, is continued by the same policy to H steps and the "
        "discounted return of the continuation is stored (for algo.returns=oracle); costs up to H / "
        "time-limit times the env steps. Training batches: continued between chunks by the learner of "
        "the nearest chunk boundary (at most train.log_interval / 2 env steps from the cut)",
    )
    gen.add_argument(
        "--oracle-gamma",
        type=Number(float),
        metavar="GAMMA",
        help="discount of the continuation returns (default 0.99, Table 5.3; must equal the offline "
        "learner's algo.gamma)",
    )

    info = sub.add_parser("info", help="print a dataset's summary and metadata as JSON")
    info.add_argument("path", metavar="PATH", help="Minari dataset directory or .hdf5/.h5 file")

    conv = sub.add_parser("convert", help="copy a dataset into the other format (Minari <-> HDF5)")
    conv.add_argument("src", metavar="SRC", help="Minari directory or .hdf5/.h5 file")
    conv.add_argument("dst", metavar="DST", help=".hdf5/.h5 file (D4RL layout) or Minari directory")
    conv.add_argument("--overwrite", action="store_true", help="replace an existing dataset at DST")
    parser.set_defaults(dataset_parser=parser)
    return parser


def output_paths(out: str, seeds: Sequence[int]) -> list[str]:
    """``out`` for one seed; else ``-seed<s>`` inserted before ``-v<N>`` (Minari ids) or the extension."""
    if len(seeds) == 1:
        return [out]
    root, ext = os.path.splitext(out)
    if ext.lower() not in (".hdf5", ".h5"):
        root, ext = out.rstrip("/"), ""
        match = re.search(r"-v\d+$", root)
        if match:
            root, ext = root[: match.start()], match.group()
    return [f"{root}-seed{s}{ext}" for s in seeds]


def _usage(message: str) -> None:
    from ..config import ConfigError

    raise ConfigError(message)


def _progress(total: int, seeds: int, quiet: bool):
    from ..logging import Progress

    return Progress(total, seeds, quiet=quiet)


def _summary(path: str, ds: Any, meta: dict[str, Any]) -> str:
    ends = int((ds.terminated | ds.truncated).sum())
    mean = meta.get("policy_return_mean")
    summary = {
        "out": path,
        "transitions": ds.size,
        "episodes": ends,
        "policy_episodes": meta.get("policy_episodes"),
        "policy_return_mean": None if mean is None else round(mean, 3),
    }
    if isinstance(meta.get("oracle"), dict):
        oracle = meta["oracle"]
        summary["oracle"] = {k: oracle.get(k) for k in ("horizon", "gamma", "truncated_episodes")}
    return json.dumps(summary)


def _check_oracle_args(args: argparse.Namespace) -> None:
    """--oracle-horizon/--oracle-gamma on their own (the horizon against the time limit comes later)."""
    if args.oracle_gamma is not None and args.oracle_horizon is None:
        _usage("--oracle-gamma needs --oracle-horizon H (the thesis: 2000)")
    if args.oracle_horizon is not None and args.oracle_horizon < 2:
        _usage(f"--oracle-horizon {args.oracle_horizon} must exceed the run's time limit (thesis: 2000)")
    if args.oracle_gamma is not None and not 0.0 <= args.oracle_gamma <= 1.0:
        _usage(f"--oracle-gamma {args.oracle_gamma:g} must be in [0, 1]")


def _generate_training(args: argparse.Namespace) -> int:
    from ..config import ConfigError
    from . import generate, io

    if args.run or args.num_envs is not None or args.policy_seed:
        _usage("--run/--num-envs/--policy-seed belong to --kind execution")
    if not args.env or not args.algo:
        _usage("--kind training needs --env ENV and --algo ALGO (ddpg-bcq or sac in the thesis)")
    sigma = None
    if args.sigma is not None:
        try:
            sigma = float(args.sigma)
        except ValueError:
            _usage(f"--sigma {args.sigma!r} is not a number (DDPG's exploration noise std, e.g. 0.5)")
        if not math.isfinite(sigma) or sigma < 0:
            _usage(f"--sigma {args.sigma}: must be a finite number >= 0 (DDPG's exploration noise std)")
    if args.steps < 1 or args.seeds < 1:
        _usage(f"--steps {args.steps} and --seeds {args.seeds} must be >= 1")
    _check_oracle_args(args)
    sets = [*args.set, *([f"train.seed={args.seed}"] if args.seed is not None else [])]
    cfg = generate.training_config(args.env, args.algo, args.steps, args.seeds, sigma, sets, args.config)
    gamma = generate.ORACLE_GAMMA if args.oracle_gamma is None else args.oracle_gamma
    if args.oracle_horizon is not None:  # the horizon against the run's time limit, before training
        generate.check_training_oracle(cfg, args.oracle_horizon, gamma)
    paths = output_paths(args.out, [cfg.train.seed + i for i in range(cfg.train.num_seeds)])
    for path in paths:  # refuse before hours of training, not after
        io.check_target(path, args.format, args.overwrite)
    from ..sweep import check_fits
    from ..trainer import entry_mesh

    mesh = entry_mesh(cfg.train.num_seeds, cfg.train.devices)  # its buffer holds every --steps transition
    try:
        check_fits(cfg, devices=1 if mesh is None else mesh.devices.size)
    except ConfigError as e:
        _usage(f"{e} (a training batch keeps every step: buffer.capacity = --steps)")
    progress = _progress(cfg.train.num_env_steps, cfg.train.num_seeds, args.quiet)
    if not args.quiet:
        oracle = (
            "" if args.oracle_horizon is None else f", cuts continued to {args.oracle_horizon} steps (oracle)"
        )
        print(
            f"mjxrl dataset: training {cfg.algo.name} on {cfg.env.name} for {cfg.train.num_env_steps:,} "
            f"steps{oracle}, {cfg.train.num_seeds} seed(s) -> {', '.join(paths)}",
            file=sys.stderr,
        )
    try:
        results = generate.generate_training(
            cfg, on_chunk=progress.chunk, oracle_horizon=args.oracle_horizon, oracle_gamma=gamma
        )
    finally:
        progress.finish()
    for path, (ds, meta) in zip(paths, results):
        saved = io.save(path, ds, meta, args.format, args.overwrite)
        print(_summary(saved, ds, meta))
    return 0


def _generate_execution(args: argparse.Namespace) -> int:
    from . import generate, io

    if args.env or args.algo or args.set or args.config:
        _usage(
            "--kind execution takes env, algo and config from --run RUN_DIR; drop --env/--algo/--set/--config"
        )
    if not args.run:
        _usage("--kind execution needs --run RUN_DIR (a `mjxrl train` run with a checkpoint)")
    if args.sigma not in ("0", "own"):
        _usage(f"--kind execution needs --sigma 0 (deterministic) or --sigma own (got {args.sigma!r})")
    if args.steps < 1 or args.seeds < 1:
        _usage(f"--steps {args.steps} and --seeds {args.seeds} must be >= 1")
    _check_oracle_args(args)
    first = 0 if args.seed is None else args.seed
    seeds = list(range(first, first + args.seeds))
    paths = output_paths(args.out, seeds)
    for path in paths:  # refuse before any rollout, not after
        io.check_target(path, args.format, args.overwrite)
    progress = _progress(args.steps * len(seeds), 1, args.quiet)
    offset = {"done": 0, "started": False}
    oracle = "" if args.oracle_horizon is None else f", continued to {args.oracle_horizon} steps (oracle)"

    def report(done: int, sps: float) -> None:
        if not (offset["started"] or args.quiet):  # after the first chunk: the policy has loaded
            print(
                f"mjxrl dataset: rolling out {args.run} (sigma {args.sigma}) for {args.steps:,} steps"
                f"{oracle}, {len(seeds)} seed(s) -> {', '.join(paths)}",
                file=sys.stderr,
            )
        offset["started"] = True
        progress.chunk(offset["done"] + done, sps)
        if done == args.steps:
            offset["done"] += done

    gamma = generate.ORACLE_GAMMA if args.oracle_gamma is None else args.oracle_gamma
    results = generate.iter_execution(
        args.run,
        args.steps,
        args.sigma,
        args.num_envs,
        seeds,
        args.policy_seed,
        on_chunk=report,
        oracle_horizon=args.oracle_horizon,
        oracle_gamma=gamma,
    )
    try:
        for path, (ds, meta) in zip(paths, results):  # each saved as soon as its rollout ends
            saved = io.save(path, ds, meta, args.format, args.overwrite)
            print(_summary(saved, ds, meta), flush=True)
    finally:
        progress.finish()
    return 0


def handle(args: argparse.Namespace) -> int:
    """Run the parsed ``mjxrl dataset ...`` command; clear errors exit with code 2."""
    from ..checkpoint import CheckpointError
    from ..config import ConfigError
    from . import io
    from .generate import GenerationError

    action = getattr(args, "dataset_command", None)
    if action is None:
        args.dataset_parser.print_help()
        return EXIT_USAGE
    try:
        if action == "generate":
            return _generate_training(args) if args.kind == "training" else _generate_execution(args)
        if action == "info":
            print(json.dumps(io.info(args.path), indent=1))
            return 0
        if action == "convert":
            print(io.convert(args.src, args.dst, args.overwrite))
            return 0
    except (ConfigError, io.DatasetError, GenerationError, CheckpointError) as e:
        print(f"mjxrl dataset {action}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("mjxrl dataset: interrupted; datasets written so far are kept", file=sys.stderr)
        return 130
    raise AssertionError(f"unknown dataset action {action}")


def main(argv: Sequence[str] | None = None) -> int:
    """``mjxrl dataset ARGS`` on its own (also what ``mjxrl.cli`` dispatches to)."""
    from ..config import ConfigError, check_numbers

    parser = argparse.ArgumentParser(prog="mjxrl")
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["dataset", *(sys.argv[1:] if argv is None else argv)])
    try:
        check_numbers(parser, args)  # (``mjxrl dataset`` checks them in mjxrl.cli.main)
    except ConfigError as e:
        print(f"mjxrl dataset {getattr(args, 'dataset_command', '')}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    return handle(args)


if __name__ == "__main__":
    sys.exit(main())
