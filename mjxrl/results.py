"""Results of run directories: learning curves and the thesis' chapter-4 tables.

A *run* is one run directory (``config.json``, ``eval.csv``, ``train.csv``; one row per seed per
evaluation/chunk), of ``mjxrl train`` (x axis: ``env_steps``) or of ``mjxrl offline`` (x axis:
``epoch``; curves only, the tables are chapter 4's online ones). Runs are grouped by (env, algo,
sweep point): the sweep point is the set of config values that differ between runs of the same env
and algo (seeds, run length and logging knobs are not part of it), so ``mjxrl train --algo td3
--set algo.explore_sigma=0.2`` and the default td3 run become two curves, while two run
directories of one config with different ``train.seed`` pool their seeds into one.

Everything is aggregated over seeds at each ``env_steps`` (or ``epoch``): ``mean`` and ``std``
(population std, ddof=0, as the progress line prints) over the seeds that have a finite value there.

* efficiency table (thesis Table 4.1): the first ``env_steps`` at which the mean-over-seeds curve
  reaches ``threshold`` (``>=``), and the same per seed;
* early/late tables (Tables 4.2/4.3): the return at ``at`` env steps, taking per seed the nearest
  evaluation at or before ``at``, then mean +/- std over seeds;
* ratio columns against a baseline algo on the same env: ``value / baseline value``.

Tables are written as Markdown or CSV; curves are drawn with matplotlib's Agg canvas (no display)
as PNG or SVG.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

CONFIG_FILE = "config.json"
EVAL_FILE = "eval.csv"
TRAIN_FILE = "train.csv"
SWEEP_FILE = "sweep.json"

#: Config keys that never make two runs different sweep points (seeding, run length, logging).
NOT_SWEEP_KEYS = frozenset(
    {
        "train.seed",
        "train.num_seeds",
        "train.num_env_steps",
        "train.eval_interval",
        "train.eval_episodes",
        "train.qbias_episodes",
        "train.qbias_cutoff",
        "train.log_interval",
        "train.tensorboard",
        "train.devices",
        "train.checkpoint_interval",
        # mjxrl offline's run fields (config.json "offline" section)
        "offline.seed",
        "offline.seeds",
        "offline.epochs",
        "offline.eval_interval_epochs",
        "offline.eval_episodes",
        "offline.score_evals",
        "offline.out",
    }
)

#: The x column of a run's CSV files: env steps (mjxrl train) or epochs (mjxrl offline).
X_COLUMNS = ("env_steps", "epoch")
X_LABELS = {"env_steps": "env steps", "epoch": "epochs"}

#: Default ``--at`` of the early table: the thesis' early comparison point.
EARLY_AT = 100_000

TABLE_KINDS = ("early", "late", "efficiency")


class ResultsError(ValueError):
    """A run directory, metric or option cannot be used; the message names it and what to do."""


# ----------------------------------------------------------------------------------------- loading


@dataclass
class Run:
    """One run directory: its config and its CSV columns (``None`` when the file is absent)."""

    path: str
    config: dict[str, Any]
    eval: dict[str, np.ndarray] | None
    train: dict[str, np.ndarray] | None

    @property
    def env(self) -> str:
        return str(self.config.get("env", {}).get("name", "?"))

    @property
    def algo(self) -> str:
        return str(self.config.get("algo", {}).get("name", "?"))

    @property
    def x(self) -> str:
        """The x column: ``env_steps`` (online runs) or ``epoch`` (offline runs)."""
        for t in (self.eval, self.train):
            if t is not None:
                return "env_steps" if "env_steps" in t else "epoch"
        return "env_steps"

    def table(self, source: str) -> dict[str, np.ndarray]:
        """The columns of ``eval`` or ``train``; ResultsError naming the missing file otherwise."""
        data = self.eval if source == "eval" else self.train
        if data is None:
            name = EVAL_FILE if source == "eval" else TRAIN_FILE
            raise ResultsError(f"run directory {self.path} has no {name}")
        return data


def read_csv(path: str, skip: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Columns of a run CSV as float arrays (``nan`` cells allowed). ResultsError on a corrupt file.
    Columns named in ``skip`` (a sweep's label columns, which may hold text) are left out."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise ResultsError(f"cannot read {path}: {e}") from None
    if not rows or not rows[0]:
        raise ResultsError(f"{path} is empty (no header row)")
    header = [h.strip() for h in rows[0]]
    for required in ("seed", "env_steps or epoch"):
        if not any(c in header for c in required.split(" or ")):
            raise ResultsError(
                f"{path} is not an mjxrl run file: its header has no {required!r} column "
                f"(header: {', '.join(header)})"
            )
    body = [r for r in rows[1:] if r]
    values = np.full((len(body), len(header)), np.nan)
    for i, row in enumerate(body):
        if len(row) != len(header):
            raise ResultsError(
                f"{path} line {i + 2}: {len(row)} fields, expected {len(header)} (file corrupt or truncated)"
            )
        for j, cell in enumerate(row):
            if header[j] in skip:
                continue
            try:
                values[i, j] = float(cell) if cell.strip() else np.nan
            except ValueError:
                raise ResultsError(
                    f"{path} line {i + 2}: {header[j]}={cell!r} is not a number (file corrupt?)"
                ) from None
    return {h: values[:, j] for j, h in enumerate(header) if h not in skip}


def load_run(path: str) -> Run:
    """Read one run directory. Its ``config.json`` is required; the CSV files are read when present."""
    path = os.path.normpath(path)
    if not os.path.isdir(path):
        what = "is a file, not a directory" if os.path.exists(path) else "does not exist"
        raise ResultsError(f"run directory {path} {what} (pass directories written by `mjxrl train --out`)")
    cfg_path = os.path.join(path, CONFIG_FILE)
    if not os.path.exists(cfg_path):
        raise ResultsError(f"run directory {path} has no {CONFIG_FILE} (not an `mjxrl train` run directory?)")
    try:
        with open(cfg_path) as f:
            config = json.load(f)
    except (OSError, ValueError) as e:
        raise ResultsError(f"{cfg_path} is not valid JSON ({e})") from None
    if not isinstance(config, dict):
        raise ResultsError(f"{cfg_path} is not a resolved mjxrl config (expected a JSON object)")
    tables: dict[str, dict[str, np.ndarray] | None] = {}
    for key, name in (("eval", EVAL_FILE), ("train", TRAIN_FILE)):
        file = os.path.join(path, name)
        tables[key] = read_csv(file) if os.path.exists(file) else None
    return Run(path, config, tables["eval"], tables["train"])


def load_sweep(path: str) -> list[Run]:
    """A sweep directory (``mjxrl sweep``) as one Run per sweep point: that point's resolved config
    (from ``sweep.json``) and its rows of ``eval.csv`` / ``train.csv``."""
    path = os.path.normpath(path)
    info_path = os.path.join(path, SWEEP_FILE)
    try:
        with open(info_path) as f:
            info = json.load(f)
        grid, points = dict(info["grid"]), list(info["points"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ResultsError(f"{info_path} is not a valid sweep description ({e})") from None
    tables: dict[str, dict[str, np.ndarray] | None] = {}
    for key, name in (("eval", EVAL_FILE), ("train", TRAIN_FILE)):
        file = os.path.join(path, name)
        tables[key] = read_csv(file, skip=list(grid)) if os.path.exists(file) else None
        if tables[key] is not None and "point" not in tables[key]:
            raise ResultsError(f"{file} has no 'point' column (not written by `mjxrl sweep`?)")
    runs = []
    for p in points:
        i = int(p["point"])
        parts = {
            k: None if t is None else {c: v[t["point"] == i] for c, v in t.items() if c != "point"}
            for k, t in tables.items()
        }
        runs.append(Run(f"{path}#point{i}", p["config"], parts["eval"], parts["train"]))
    return runs


def load_runs(paths: Sequence[str]) -> list[Run]:
    """Read several run directories (at least one); a sweep directory gives one Run per point."""
    if not paths:
        raise ResultsError("no run directories given")
    runs: list[Run] = []
    for p in paths:
        runs += load_sweep(p) if os.path.exists(os.path.join(p, SWEEP_FILE)) else [load_run(p)]
    return runs


def metric_source(runs: Sequence[Run], metric: str) -> str:
    """``"eval"`` if ``metric`` is an eval.csv column of every run, else ``"train"`` if a train.csv one."""
    for source in ("eval", "train"):
        if all(r.eval if source == "eval" else r.train for r in runs) and all(
            metric in r.table(source) for r in runs
        ):
            return source
    for r in runs:  # say which run lacks what
        has = [name for name, t in ((EVAL_FILE, r.eval), (TRAIN_FILE, r.train)) if t and metric in t]
        if not has:
            files = [n for n, t in ((EVAL_FILE, r.eval), (TRAIN_FILE, r.train)) if t is not None]
            if not files:
                raise ResultsError(f"run directory {r.path} has no {EVAL_FILE} and no {TRAIN_FILE}")
            if r.eval is None:
                raise ResultsError(
                    f"run directory {r.path} has no {EVAL_FILE}, and {metric!r} is not a column of its "
                    f"{TRAIN_FILE}"
                )
            cols = sorted({c for t in (r.eval, r.train) if t for c in t} - {"seed", *X_COLUMNS})
            raise ResultsError(
                f"metric {metric!r} is not a column of {' or '.join(files)} in {r.path}; "
                f"available: {', '.join(cols)}"
            )
    raise ResultsError(
        f"metric {metric!r} is in {EVAL_FILE} of some runs and {TRAIN_FILE} of others; "
        "pass runs that log it in the same file"
    )


# -------------------------------------------------------------------------------------- grouping


def flatten(cfg: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists become tuples so that they compare and hash)."""
    out: dict[str, Any] = {}
    for k, v in cfg.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(flatten(v, key + "."))
        else:
            out[key] = tuple(v) if isinstance(v, list) else v
    return out


@dataclass
class Group:
    """Runs of one (env, algo, sweep point); their seeds are pooled."""

    env: str
    algo: str
    sweep: dict[str, Any]
    runs: list[Run] = field(default_factory=list)

    @property
    def label(self) -> str:
        if not self.sweep:
            return self.algo
        return f"{self.algo} ({', '.join(f'{k}={_short(v)}' for k, v in sorted(self.sweep.items()))})"

    def seeds(self, source: str) -> list[tuple[int, float]]:
        """(run index, seed) of every seed with rows in ``source``."""
        out = []
        for i, r in enumerate(self.runs):
            out += [(i, s) for s in _unique(r.table(source)["seed"])]
        return out


def _short(v: Any) -> str:
    if isinstance(v, tuple):
        return ",".join(map(str, v))
    return str(v)


def _unique(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.unique(x[np.isfinite(x)])]


def group_runs(runs: Sequence[Run]) -> list[Group]:
    """Group runs by (env, algo, sweep point), in order of first appearance."""
    flat = [{k: v for k, v in flatten(r.config).items() if k not in NOT_SWEEP_KEYS} for r in runs]
    groups: list[Group] = []
    by_key: dict[tuple, Group] = {}
    for i, r in enumerate(runs):
        peers = [flat[j] for j, q in enumerate(runs) if (q.env, q.algo) == (r.env, r.algo)]
        keys = sorted({k for f in peers for k in f})
        varying = [k for k in keys if len({repr(f.get(k)) for f in peers}) > 1]
        sweep = {k: flat[i].get(k) for k in varying}
        key = (r.env, r.algo, repr(sorted(sweep.items())))
        if key not in by_key:
            by_key[key] = Group(r.env, r.algo, sweep)
            groups.append(by_key[key])
        by_key[key].runs.append(r)
    return groups


# ----------------------------------------------------------------------------------- aggregation


@dataclass
class Curve:
    """A metric over env steps (or epochs): per-seed values [S, T] (nan where a seed has none) and
    their stats."""

    label: str
    env: str
    algo: str
    metric: str
    steps: np.ndarray  # [T]
    values: np.ndarray  # [S, T]
    seeds: list[tuple[int, float]]
    x: str = "env_steps"  # what ``steps`` counts (X_COLUMNS)

    @property
    def n(self) -> np.ndarray:
        return np.sum(np.isfinite(self.values), axis=0)

    @property
    def mean(self) -> np.ndarray:
        return _nan_stat(np.nanmean, self.values)

    @property
    def std(self) -> np.ndarray:
        return _nan_stat(np.nanstd, self.values)


def _nan_stat(fn, values: np.ndarray) -> np.ndarray:
    out = np.full(values.shape[1], np.nan)
    ok = np.any(np.isfinite(values), axis=0)
    if ok.any():
        out[ok] = fn(values[:, ok], axis=0)
    return out


def curve(group: Group, metric: str, source: str) -> Curve:
    """Per-seed values of ``metric`` on the union of the group's env_steps or epochs (last row wins on
    repeats)."""
    per_seed: list[dict[float, float]] = []
    x = group.runs[0].x
    for r in group.runs:
        t = r.table(source)
        if metric not in t:
            raise ResultsError(f"metric {metric!r} is not a column of {r.path}/{source}.csv")
        for s in _unique(t["seed"]):
            rows = t["seed"] == s
            per_seed.append(dict(zip(t[x][rows].tolist(), t[metric][rows].tolist())))
    steps = np.array(sorted({k for d in per_seed for k in d if math.isfinite(k)}), dtype=np.float64)
    values = np.array([[d.get(k, np.nan) for k in steps] for d in per_seed], dtype=np.float64)
    values = values.reshape(len(per_seed), len(steps))
    return Curve(group.label, group.env, group.algo, metric, steps, values, group.seeds(source), x)


def curves(runs: Sequence[Run], metric: str, source: str | None = None) -> list[Curve]:
    """One curve per (env, algo, sweep point) group of ``runs`` (``source``: eval, train or auto)."""
    if len({r.x for r in runs}) > 1:
        online = [r.path for r in runs if r.x == "env_steps"]
        offline = [r.path for r in runs if r.x == "epoch"]
        raise ResultsError(
            "cannot put online runs (x: env steps; e.g. "
            f"{online[0]}) and offline runs (x: epochs; e.g. {offline[0]}) on one axis: pass one kind"
        )
    if source is None:
        source = metric_source(runs, metric)
    else:
        for r in runs:
            if metric not in r.table(source):
                cols = sorted(set(r.table(source)) - {"seed", *X_COLUMNS})
                raise ResultsError(
                    f"metric {metric!r} is not a column of {os.path.join(r.path, source + '.csv')}; "
                    f"available: {', '.join(cols)}"
                )
    name = EVAL_FILE if source == "eval" else TRAIN_FILE
    for r in runs:
        if not len(r.table(source)[r.x]):
            raise ResultsError(
                f"{name} of run directory {r.path} has no rows yet (no evaluation/chunk logged)"
            )
    return [curve(g, metric, source) for g in group_runs(runs)]


def first_reach(steps: np.ndarray, values: np.ndarray, threshold: float) -> float:
    """First step whose value is ``>= threshold`` (nan if never)."""
    hit = np.flatnonzero(np.isfinite(values) & (values >= threshold))
    return float(steps[hit[0]]) if hit.size else math.nan


def value_at(steps: np.ndarray, values: np.ndarray, at: float) -> tuple[float, float]:
    """(value, step) of the nearest finite value at or before ``at``; (nan, nan) if none."""
    ok = np.flatnonzero(np.isfinite(values) & (steps <= at))
    if not ok.size:
        return math.nan, math.nan
    return float(values[ok[-1]]), float(steps[ok[-1]])


# ---------------------------------------------------------------------------------------- tables


@dataclass
class Column:
    """A table column: Markdown header, CSV name and cell kind (text, int, float, ratio, pm, steps)."""

    header: str
    name: str
    kind: str = "text"


@dataclass
class Table:
    title: str
    columns: list[Column]
    rows: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)


def _baseline_of(rows_env: list[tuple[Curve, Any]], baseline: str, env: str) -> Any:
    """The value of the baseline group on ``env`` (matched by algo name or full label)."""
    matches = [(c, v) for c, v in rows_env if c.label == baseline] or [
        (c, v) for c, v in rows_env if c.algo == baseline
    ]
    if not matches:
        return None
    if len(matches) > 1:
        labels = "; ".join(c.label for c, _ in matches)
        raise ResultsError(
            f"--baseline {baseline!r} matches {len(matches)} sweep points on {env} ({labels}); "
            "pass one of those labels"
        )
    return matches[0][1]


def _ratio(value: float, base: float | None) -> float:
    if base is None or not math.isfinite(value) or not math.isfinite(base) or base == 0:
        return math.nan
    return value / base


def _check_baseline(cs: Sequence[Curve], baseline: str | None) -> None:
    if baseline and not any(baseline in (c.algo, c.label) for c in cs):
        have = ", ".join(sorted({c.algo for c in cs}))
        raise ResultsError(f"--baseline {baseline!r} is not among the runs' algos ({have})")


def efficiency_table(
    runs: Sequence[Run], threshold: float, baseline: str | None = None, metric: str = "return_mean"
) -> Table:
    """Thesis Table 4.1: env steps until ``metric`` first reaches ``threshold``.

    ``steps`` is the first evaluation at which the mean-over-seeds curve is ``>= threshold``;
    ``per seed`` the same for each seed's own curve. The ratio is ``steps / baseline steps``
    (below 1: fewer env steps than the baseline).
    """
    cs = curves(runs, metric, "eval")
    _check_baseline(cs, baseline)
    stats = []
    for c in cs:
        per_seed = [first_reach(c.steps, v, threshold) for v in c.values]
        stats.append((c, (first_reach(c.steps, c.mean, threshold), per_seed)))
    columns = [
        Column("env", "env"),
        Column("algo", "algo"),
        Column("seeds", "seeds", "int"),
        Column(f"env steps to {metric} ≥ {threshold:g} (mean curve)", "steps_mean_curve", "steps"),
        Column("per seed", "steps_per_seed", "steps_list"),
        Column("seeds reached", "seeds_reached", "text"),
    ]
    if baseline:
        columns.append(Column(f"ratio vs {baseline}", f"ratio_vs_{baseline}", "ratio"))
    rows = []
    for c, (steps, per_seed) in stats:
        row = {
            "env": c.env,
            "algo": c.label,
            "seeds": len(c.seeds),
            "steps_mean_curve": steps,
            "steps_per_seed": per_seed,
            "seeds_reached": f"{sum(math.isfinite(s) for s in per_seed)}/{len(per_seed)}",
        }
        if baseline:
            same_env = [(d, v[0]) for d, v in stats if d.env == c.env]
            row[f"ratio_vs_{baseline}"] = _ratio(steps, _baseline_of(same_env, baseline, c.env))
        rows.append(row)
    notes = ["— : not reached within the run."]
    if baseline:
        notes.append(f"ratio = env steps / env steps of {baseline} on the same env (< 1: sooner).")
    title = f"Env steps to reach {metric} ≥ {threshold:g}"
    return Table(title, columns, _sorted_rows(rows, baseline), notes)


def return_table(
    runs: Sequence[Run],
    kind: str = "late",
    at: float | None = None,
    baseline: str | None = None,
    metric: str = "return_mean",
) -> Table:
    """Thesis Tables 4.2 (early) / 4.3 (late): ``metric`` at ``at`` env steps, mean +/- std over seeds.

    Per seed the nearest evaluation at or before ``at`` is used. ``at`` defaults to 100,000 for
    ``early`` and, for ``late``, to the last evaluation step that every seed of every run reached.
    The ratio is ``mean / baseline mean`` (meaningful for positive returns).
    """
    if kind not in ("early", "late"):
        raise ResultsError(f"table kind {kind!r}; valid: {', '.join(TABLE_KINDS)}")
    cs = curves(runs, metric, "eval")
    _check_baseline(cs, baseline)
    if at is None:
        if kind == "early":
            at = EARLY_AT
        else:
            last = [
                float(np.max(c.steps[np.isfinite(v)])) for c in cs for v in c.values if np.isfinite(v).any()
            ]
            at = min(last)
    notes: list[str] = []
    stats = []
    for c in cs:
        picked = [value_at(c.steps, v, at) for v in c.values]
        vals = np.array([p[0] for p in picked])
        used = sorted({p[1] for p in picked if math.isfinite(p[1])})
        ok = np.isfinite(vals)
        mean = float(vals[ok].mean()) if ok.any() else math.nan
        std = float(vals[ok].std()) if ok.any() else math.nan
        stats.append((c, (mean, std, int(ok.sum()), used)))
        if ok.sum() < len(vals):
            notes.append(
                f"{c.label} on {c.env}: {len(vals) - int(ok.sum())} of {len(vals)} seeds have no "
                f"evaluation at or before {at:,.0f} env steps (left out)."
            )
        if used and used[-1] < at and float(np.max(c.steps)) < at:
            notes.append(
                f"{c.label} on {c.env}: the run ends at {float(np.max(c.steps)):,.0f} env steps, "
                f"before {at:,.0f}; its last evaluation is used."
            )
    columns = [
        Column("env", "env"),
        Column("algo", "algo"),
        Column("seeds", "seeds", "int"),
        Column("eval at env steps", "eval_env_steps", "text"),
        Column(f"{metric} (mean ± std over seeds)", metric, "pm"),
    ]
    if baseline:
        columns.append(Column(f"ratio vs {baseline}", f"ratio_vs_{baseline}", "ratio"))
    rows = []
    for c, (mean, std, n, used) in stats:
        row = {
            "env": c.env,
            "algo": c.label,
            "seeds": n,
            "eval_env_steps": _step_range(used),
            metric: (mean, std),
        }
        if baseline:
            same_env = [(d, v[0]) for d, v in stats if d.env == c.env]
            row[f"ratio_vs_{baseline}"] = _ratio(mean, _baseline_of(same_env, baseline, c.env))
        rows.append(row)
    if baseline:
        notes.append(f"ratio = mean / mean of {baseline} on the same env.")
    title = f"{metric} at {at:,.0f} env steps ({kind})"
    return Table(title, columns, _sorted_rows(rows, baseline), notes)


def make_table(
    runs: Sequence[Run],
    kind: str,
    at: float | None = None,
    threshold: float | None = None,
    baseline: str | None = None,
    metric: str = "return_mean",
) -> Table:
    """The table ``kind`` (early, late or efficiency) of ``runs``."""
    offline = [r.path for r in runs if r.x == "epoch"]
    if offline:
        raise ResultsError(
            f"{offline[0]} is an `mjxrl offline` run: the tables are chapter 4's online comparisons at "
            "env steps; an offline run's protocol score (thesis 5.3.2) is its score.json, and "
            "`mjxrl reproduce report` writes chapter 5's tables"
        )
    if at is not None and not 0 < at < math.inf:  # (NaN too)
        raise ResultsError(f"--at {at:g}: must be a finite number of env steps > 0")
    if threshold is not None and not math.isfinite(threshold):
        raise ResultsError(f"--threshold {threshold:g}: must be a finite return")
    if kind == "efficiency":
        if threshold is None:
            raise ResultsError("--kind efficiency needs --threshold (the return to reach, e.g. 3000)")
        return efficiency_table(runs, threshold, baseline, metric)
    if kind in ("early", "late"):
        return return_table(runs, kind, at, baseline, metric)
    raise ResultsError(f"table kind {kind!r}; valid: {', '.join(TABLE_KINDS)}")


def _step_range(used: list[float]) -> str:
    if not used:
        return ""
    return f"{used[0]:.0f}" if len(used) == 1 else f"{used[0]:.0f}-{used[-1]:.0f}"


def _sorted_rows(rows: list[dict[str, Any]], baseline: str | None) -> list[dict[str, Any]]:
    """By env, baseline first, then in the order the runs were given."""
    order = {id(r): i for i, r in enumerate(rows)}
    is_base = lambda r: (
        baseline is not None and (r["algo"] == baseline or r["algo"].split(" (")[0] == baseline)
    )
    return sorted(rows, key=lambda r: (r["env"], not is_base(r), order[id(r)]))


def _md_cell(value: Any, kind: str) -> str:
    if kind == "pm":
        mean, std = value
        return "—" if not math.isfinite(mean) else f"{mean:.1f} ± {std:.1f}"
    if kind == "steps":
        return "—" if not math.isfinite(value) else f"{value:,.0f}"
    if kind == "steps_list":
        return ", ".join("—" if not math.isfinite(v) else f"{v:,.0f}" for v in value)
    if kind == "ratio":
        return "—" if not math.isfinite(value) else f"{value:.2f}"
    if kind == "float":
        return "—" if not math.isfinite(value) else f"{value:.4g}"
    return str(value).replace("|", "\\|")


def to_markdown(table: Table) -> str:
    """The table as GitHub Markdown (a title line, the table, its notes)."""
    lines = [f"**{table.title}**", ""]
    lines.append("| " + " | ".join(c.header for c in table.columns) + " |")
    lines.append(
        "|"
        + "|".join("---" if c.kind == "text" and c.name in ("env", "algo") else "--:" for c in table.columns)
        + "|"
    )
    for row in table.rows:
        lines.append("| " + " | ".join(_md_cell(row[c.name], c.kind) for c in table.columns) + " |")
    if table.notes:
        lines.append("")
        lines.append(" ".join(table.notes))
    return "\n".join(lines) + "\n"


def _csv_cells(value: Any, kind: str) -> list[str]:
    num = lambda v: "" if not math.isfinite(v) else f"{v:.10g}"
    if kind == "pm":
        return [num(value[0]), num(value[1])]
    if kind in ("steps", "ratio", "float"):
        return [num(value)]
    if kind == "steps_list":
        return [";".join(num(v) for v in value)]
    return [str(value)]


def to_csv(table: Table) -> str:
    """The table as CSV: ``mean ± std`` cells become ``NAME_mean, NAME_std``; not reached is empty."""
    import io

    header: list[str] = []
    for c in table.columns:
        header += [f"{c.name}_mean", f"{c.name}_std"] if c.kind == "pm" else [c.name]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in table.rows:
        w.writerow([cell for c in table.columns for cell in _csv_cells(row[c.name], c.kind)])
    return buf.getvalue()


def write_table(table: Table, out: str | None) -> str:
    """Markdown (``.md``) or CSV (``.csv``) at ``out``; with ``out=None`` return the Markdown text."""
    if out is None:
        return to_markdown(table)
    ext = os.path.splitext(out)[1].lower()
    if ext not in (".md", ".csv"):
        raise ResultsError(f"--out {out}: unknown table format {ext or '(none)'!r}; use .md or .csv")
    text = to_csv(table) if ext == ".csv" else to_markdown(table)
    _write(out, text)
    return text


def _write(path: str, text: str) -> None:
    try:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            f.write(text)
    except OSError as e:
        raise ResultsError(f"--out {path}: cannot write ({e.strerror})") from None


# -------------------------------------------------------------------------------------- plotting

PLOT_FORMATS = (".png", ".svg")

#: Axis labels of the common metrics (others are labelled with their column name).
LABELS = {
    "return_mean": "evaluation return",
    "train_return_mean": "training episode return",
    "alpha": "temperature alpha",
    "entropy": "policy entropy",
    "mu_abs_mean": "mean |mu| (pre-squash)",
    "saturated_frac": "saturated-action fraction",
    "q_bias_mean": "normalised Q bias (mean)",
    "q_bias_std": "normalised Q bias (std)",
}


def plot(
    runs: Sequence[Run], metrics: Iterable[str], out: str, title: str | None = None, dpi: int = 100
) -> str:
    """Learning curves: one panel per (metric, env), one line per group (mean) with a ±std band.

    Drawn on matplotlib's Agg canvas (no display needed); the format follows ``out``'s extension
    (.png or .svg). Returns ``out``.
    """
    metrics = list(metrics)
    if not metrics:
        raise ResultsError("no metric given")
    ext = os.path.splitext(out)[1].lower()
    if ext not in PLOT_FORMATS:
        raise ResultsError(f"--out {out}: unknown figure format {ext or '(none)'!r}; use .png or .svg")
    try:
        import matplotlib
        from matplotlib.figure import Figure
        from matplotlib.ticker import EngFormatter
    except ImportError:
        raise ResultsError("plotting needs matplotlib: pip install 'mjxrl[results]'") from None

    per_metric = [curves(runs, m) for m in metrics]
    envs = list(dict.fromkeys(c.env for cs in per_metric for c in cs))
    labels = list(dict.fromkeys(c.label for cs in per_metric for c in cs))
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    color = {lab: colors[i % len(colors)] for i, lab in enumerate(labels)}

    fig = Figure(figsize=(4.6 * len(envs), 3.2 * len(metrics)), layout="constrained")
    axes = fig.subplots(len(metrics), len(envs), squeeze=False)
    for i, (metric, cs) in enumerate(zip(metrics, per_metric)):
        for j, env in enumerate(envs):
            ax = axes[i][j]
            for c in (c for c in cs if c.env == env):
                mean, std = c.mean, c.std
                ok = np.isfinite(mean)
                n = len(c.seeds)
                ax.plot(c.steps[ok], mean[ok], color=color[c.label], lw=1.6, label=f"{c.label} ({n} seeds)")
                band = ok & np.isfinite(std)
                ax.fill_between(
                    c.steps[band],
                    (mean - std)[band],
                    (mean + std)[band],
                    color=color[c.label],
                    alpha=0.2,
                    lw=0,
                )
            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
            ax.grid(alpha=0.3)
            ax.set_xlabel(X_LABELS[cs[0].x] if cs else "env steps")
            ax.set_ylabel(LABELS.get(metric, metric))
            if i == 0:
                ax.set_title(env)
            ax.legend(fontsize="small", frameon=False)
    if title:
        fig.suptitle(title)
    try:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        metadata = {"Date": None} if ext == ".svg" else {"Software": None}
        fig.savefig(out, dpi=dpi, metadata=metadata)
    except OSError as e:
        raise ResultsError(f"--out {out}: cannot write ({e.strerror})") from None
    return out
