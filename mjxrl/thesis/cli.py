"""``mjxrl reproduce``: the thesis' comparisons as runnable, resumable protocols, and their report.

A *comparison* (``COMPARISONS``) is one claim group of the thesis (a table or a figure): the jobs
that produce our numbers (``mjxrl train`` / ``sweep`` / ``dataset generate`` / ``offline`` command
lines, nothing else), where the thesis' numbers are (``configs/reproduction/thesis.toml``), and the
claims to check. ``run`` executes the jobs of some comparisons into one directory:

* every job runs as its own ``python -m mjxrl ...`` process (device memory is freed between jobs;
  the job's output goes to ``OUT/logs/<job>.log``);
* ``--budget-s`` bounds the wall time of one invocation: at the deadline the running job gets
  SIGTERM, which makes ``train``/``sweep`` checkpoint at the end of their chunk; the next
  ``run`` with the same options resumes it (``train --resume`` / ``sweep --resume``). Dataset
  generation and offline training have no checkpoints: an interrupted one starts over;
* ``OUT/ledger.json`` records per job its status, attempts, wall seconds and the device, so the
  report can say how much accelerator time each comparison took.

``report`` reads the run directories and writes Markdown (``mjxrl.thesis.report``). This module
is the command line only: ``add_parser`` adds ``reproduce list|run|report`` to ``mjxrl``'s parser,
``handle`` runs it. The first three paragraphs above are its ``--help`` description.
"""

from __future__ import annotations

import sys

from .catalogue import COMPARISONS, THESIS_SEEDS
from .runner import Options, ReproduceError, describe_plan, run

EPILOG = """\
examples:
  mjxrl reproduce list
  mjxrl reproduce run aqe-mujoco --out runs/repro --budget-s 540   (again to continue)
  mjxrl reproduce run all --out runs/repro-smoke --scale 0.01 --seeds 2 --envs hopper
  mjxrl reproduce report runs/repro --md docs/reproduction.md

comparisons (ids):
""" + "\n".join(f"  {c.id:<11} {c.where}: {c.title}" for c in COMPARISONS.values())


def _options_args(p, ids: str = "+") -> None:
    from ..config import Number

    p.add_argument("ids", nargs=ids, metavar="ID", help="comparison ids (see below), or all")
    p.add_argument(
        "--scale",
        type=Number(float, maximum=1, above=0),
        default=1.0,
        help="fraction of the thesis' env steps (default 1)",
    )
    p.add_argument(
        "--seeds", type=Number(int), default=THESIS_SEEDS, help=f"seeds per run (default {THESIS_SEEDS})"
    )
    p.add_argument("--physics", default="faithful", help="env.physics_preset of every job (default faithful)")
    p.add_argument("--envs", default="", help="comma-separated subset of the comparisons' envs")
    p.add_argument(
        "--algos", default="", help="comma-separated subset of the comparisons' algos / offline learners"
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="extra override for every online job"
    )


def _description() -> str:
    """The module docstring's first three paragraphs as plain text for ``--help``."""
    text = "\n\n".join(__doc__.split("\n\n")[:3]).replace(" (``COMPARISONS``)", "")
    return text.replace("``", "`").replace("*comparison*", "comparison")


def add_parser(sub) -> None:
    """Add ``reproduce`` with its subcommands ``list``, ``run`` and ``report`` to ``sub`` (the
    subparsers of ``mjxrl``'s parser)."""
    import argparse

    from ..config import Number

    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser(
        "reproduce",
        help="run the thesis' comparisons (resumable, time-budgeted) and write the report",
        description=_description(),
        formatter_class=fmt,
        epilog=EPILOG,
    )
    rs = p.add_subparsers(dest="reproduce_command", metavar="SUBCOMMAND")
    lst = rs.add_parser(
        "list", help="the comparisons, their jobs and env steps", epilog=EPILOG, formatter_class=fmt
    )
    _options_args(lst, ids="*")
    lst.add_argument("--commands", action="store_true", help="also print every job's command line")
    r = rs.add_parser(
        "run",
        help="run the jobs (skips finished ones, resumes interrupted ones)",
        epilog=EPILOG,
        formatter_class=fmt,
    )
    _options_args(r)
    r.add_argument(
        "--out", required=True, help="reproduction directory (plan.json, ledger.json, runs/, logs/)"
    )
    r.add_argument(
        "--budget-s",
        type=Number(float, above=0),
        help="wall seconds for this invocation (default: no limit)",
    )
    r.add_argument("--retry-failed", action="store_true", help="run failed jobs again")
    r.add_argument("--dry-run", action="store_true", help="print the plan and the commands, run nothing")
    rep = rs.add_parser("report", help="Markdown report: ours vs the thesis, verdicts, figures")
    rep.add_argument("root", metavar="DIR", help="reproduction directory written by `reproduce run`")
    rep.add_argument("--md", help="also write the report to this Markdown file")
    rep.add_argument("--commit", default="", help="commit to name in the report")


def _options(args) -> tuple[list[str], Options]:
    ids = list(COMPARISONS) if not args.ids or "all" in args.ids else list(dict.fromkeys(args.ids))
    envs = tuple(e for e in args.envs.split(",") if e)
    algos = tuple(a for a in args.algos.split(",") if a)
    return ids, Options(args.scale, args.seeds, args.physics, envs, tuple(args.set), algos)


def handle(args) -> int:
    """Run ``mjxrl reproduce`` with the parsed ``args``; the exit status (2 on bad options)."""
    from ..config import PHYSICS_PRESETS

    cmd = args.reproduce_command
    if cmd is None:
        print("mjxrl reproduce: give a subcommand: list, run or report (see --help)", file=sys.stderr)
        return 2
    try:
        if cmd == "report":
            from .report import report

            print(report(args.root, args.md, args.commit))
            return 0
        ids, o = _options(args)
        if o.physics not in PHYSICS_PRESETS:
            raise ReproduceError(f"--physics {o.physics!r}; valid: {', '.join(PHYSICS_PRESETS)}")
        if cmd == "list" or args.dry_run:
            print(describe_plan(ids, o, commands=getattr(args, "commands", False) or cmd == "run"))
            return 0
        return run(args.out, ids, o, args.budget_s, args.retry_failed)
    except ReproduceError as e:
        print(f"mjxrl reproduce: error: {e}", file=sys.stderr)
        return 2
