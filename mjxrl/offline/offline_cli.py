"""``mjxrl offline``: train an offline learner on a dataset file (thesis chapter 5 protocol).

Hooked into ``mjxrl.cli`` by ``offline_cli.add_parser(sub)`` in ``build_parser`` and
``if args.command == "offline": return offline_cli.cmd_offline(args)`` in ``main`` (errors raised
here are ``ConfigError`` / ``OutputDirError``, which ``main`` turns into exit code 2).
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
import time

#: Placeholder the help formatter replaces by the learners' config fields (imported only for --help).
_FIELDS_MARK = "@@OFFLINE_FIELDS@@"


def _fields_help() -> str:
    from ..config import describe
    from .config import OfflineConfig
    from .registry import get, list_offline_algos

    lines = ["run fields (--set KEY=VALUE):"]
    for key, default, text in describe(OfflineConfig):
        lines.append(f"  {key} = {default}")
        lines += ["      " + t for t in textwrap.wrap(text, 90)]
    for name in list_offline_algos():
        try:
            cls = get(name).config_cls
        except (ImportError, AttributeError) as e:
            lines.append(f"\n--algo {name}: (not available: {e})")
            continue
        lines.append(f"\n--algo {name} learner fields (--set algo.KEY=VALUE):")
        for key, default, text in describe(cls, "algo."):
            lines.append(f"  {key} = {default}")
            lines += ["      " + t for t in textwrap.wrap(text, 90)]
    return "\n".join(lines)


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Renders the learners' fields only when --help is printed (keeps `mjxrl` start-up light)."""

    def add_text(self, text):
        if text == _FIELDS_MARK:
            text = _fields_help()
        super().add_text(text)


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``offline`` subcommand to ``mjxrl``'s subparsers; returns its parser."""
    from ..config import Number

    p = subparsers.add_parser(
        "offline",
        help="train an offline learner (bail, pbail, bc, marwil, bcq, bear) on a dataset file",
        description=(
            "Train an offline learner on a fixed dataset, seeds vmapped on the device, evaluating the "
            "policy every 0.5 epoch (10 episodes) in the env the dataset was made in. Writes config.json, "
            "eval.csv, train.csv and score.json (mean of each seed's last 10 evaluations, then mean ± std "
            "over seeds; thesis section 5.3.2) into --out."
        ),
        formatter_class=_HelpFormatter,
        epilog=_FIELDS_MARK,
    )
    p.add_argument("--dataset", required=True, metavar="PATH", help="dataset file (Minari or D4RL HDF5)")
    p.add_argument("--algo", default=None, help="bail | pbail | bc | marwil | bcq | bear (default bail)")
    p.add_argument(
        "--env",
        help="env the dataset was collected in, for the evaluations (see `mjxrl list`): needed for a "
        "file without mjxrl's metadata (e.g. a D4RL HDF5 file); its observation and action sizes must "
        "match the dataset's; must agree with the env a dataset's metadata names",
    )
    p.add_argument(
        "--seeds",
        type=Number(int, 1),
        help="number of seeds vmapped in one program (default 1; thesis 5)",
    )
    p.add_argument(
        "--epochs", type=Number(float, above=0), help="epochs of dataset.size samples each (default 100)"
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a run field, or algo.FIELD=VALUE"
    )
    p.add_argument("--out", help="run directory (default runs/offline-ALGO-TIMESTAMP)")
    p.add_argument("--overwrite", action="store_true", help="replace the files of a run already in --out")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--dry-run", action="store_true", help="print the resolved config as JSON and exit")
    return p


def cmd_offline(args: argparse.Namespace) -> int:
    """Run ``mjxrl offline`` from parsed arguments; prints the run directory last."""
    import json

    from ..config import ConfigError
    from .config import resolve, run_config_dict

    cfg, algo_cfg = resolve(
        args.algo,
        args.set,
        dataset=args.dataset,
        seeds=args.seeds,
        epochs=args.epochs,
        out=args.out,
        env=args.env,
    )
    if args.dry_run:
        print(json.dumps(run_config_dict(cfg, algo_cfg), indent=2, sort_keys=True))
        return 0
    if not os.path.exists(cfg.dataset):
        raise ConfigError(
            f"--dataset {cfg.dataset}: no such file (expected a Minari dataset directory or a D4RL-layout "
            ".hdf5/.h5 file, e.g. from `mjxrl dataset generate`)"
        )
    from ..logging import check_out_dir
    from . import io
    from .loop import run_offline

    out = cfg.out or os.path.join("runs", f"offline-{cfg.algo}-{time.strftime('%Y%m%d-%H%M%S')}")
    check_out_dir(out, overwrite=args.overwrite)  # refuse before loading the dataset
    try:
        dataset, meta = io.load(cfg.dataset)
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"--dataset {cfg.dataset}: cannot load ({e})") from None
    result = run_offline(cfg, dataset, meta, out, algo_cfg, overwrite=args.overwrite, quiet=args.quiet)
    print(result.out_dir)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m mjxrl.offline.offline_cli ...``) with the same error handling."""
    from ..config import ConfigError, check_numbers
    from ..logging import OutputDirError

    parser = argparse.ArgumentParser(prog="mjxrl")
    sub = parser.add_subparsers(dest="command")
    add_parser(sub)
    args = parser.parse_args(["offline", *(sys.argv[1:] if argv is None else argv)])
    try:
        check_numbers(parser, args)  # (``mjxrl offline`` checks them in mjxrl.cli.main)
        return cmd_offline(args)
    except (ConfigError, OutputDirError) as e:
        print(f"mjxrl offline: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
