"""The report: per-seed statistics of the run directories, the predeclared verdict rule, the
tables and figures of each comparison (one summary per comparison kind, ``SUMMARIES``) and the
Markdown report of a reproduction directory.

A run at ``--scale`` < 1, with fewer than ``THESIS_SEEDS`` seeds or a physics preset other than
``faithful`` is reported, but every verdict then reads "not comparable" with the reason.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import results
from .catalogue import COMPARISONS, FINAL_EVALS, Claim, Comparison, thesis_data, thesis_table
from .runner import (
    LEDGER_FILE,
    Job,
    Options,
    describe_options,
    envs_of,
    load_plan,
    offline_batches,
    offline_datasets,
    qbias_critics,
    read_json,
    table_row,
)


@dataclass
class Section:
    """What the report says about one comparison."""

    rows: list[dict[str, Any]] = field(default_factory=list)  # table rows (ours vs thesis)
    columns: list[str] = field(default_factory=list)
    verdicts: list[tuple[str, str, str]] = field(default_factory=list)  # (claim, verdict, evidence)
    figures: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)


# -------------------------------------------------------------------------------------- statistics


def verdict(a: np.ndarray, b: np.ndarray, relation: str = ">") -> tuple[str, str]:
    """The predeclared rule: compare per-seed values of ``a`` and ``b``.

    d = mean(a) - mean(b), se = sqrt(var(a)/n_a + var(b)/n_b) (sample variances, ddof=1). For
    ``>``: **confirmed** if d > 2 se, **contradicted** if d < -2 se, otherwise **inconclusive**.
    For ``~`` (about equal, an equivalence test with a 10% margin m = 0.1 max(|mean a|, |mean b|)):
    **confirmed** if |d| + 2 se <= m (the difference is shown to be within 10%), **contradicted**
    if |d| - 2 se > m (shown to be more than 10%), otherwise inconclusive. Fewer than 2 finite
    seeds on a side: **missing**. Returns (verdict, evidence text).
    """
    a = a[np.isfinite(a)]
    b = b[np.isfinite(b)]
    if a.size < 2 or b.size < 2:
        return "missing", f"{a.size} and {b.size} seeds with a value"
    d = float(a.mean() - b.mean())
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    ev = f"{a.mean():.4g} vs {b.mean():.4g}: d = {d:.4g}, 2 se = {2 * se:.3g} ({a.size}/{b.size} seeds)"
    if relation == ">":
        return ("confirmed" if d > 2 * se else "contradicted" if d < -2 * se else "inconclusive"), ev
    margin = 0.1 * max(abs(float(a.mean())), abs(float(b.mean())))
    ev += f", 10% margin = {margin:.3g}"
    if abs(d) + 2 * se <= margin:
        return "confirmed", ev
    return ("contradicted" if abs(d) - 2 * se > margin else "inconclusive"), ev


def _second_half_cells(run, metrics, env: str, label: str, values: dict, cells: dict) -> dict:
    """Each seed's mean of every metric over the second half of ``run``, into ``values`` (keyed
    (env, "label:metric"), for the claims) and ``cells`` (mean ± std over seeds, for the table)."""
    for m in metrics:
        v = _run_seed_values(run, m, None, frac=0.5)
        values[(env, f"{label}:{m}")] = v
        cells[m] = f"{np.nanmean(v):.3g} ± {np.nanstd(v):.2g}" if np.isfinite(v).any() else "—"
    return cells


def _pm(v: np.ndarray) -> str:
    v = v[np.isfinite(v)]
    return "—" if not v.size else f"{v.mean():.0f} ± {v.std():.0f} ({v.size})"


def _run_seed_values(run: results.Run, metric: str, at: float | None, frac: float = 0.0, last: int = 1):
    """Per seed of one run: mean of ``metric`` over the evaluations/chunks in the last ``frac`` of
    [0, at] (``frac`` = 0: the ``last`` finite values at or before ``at``)."""
    (c,) = results.curves([run], metric)
    end = c.steps.max() if at is None and c.steps.size else (at or 0)
    vals = []
    for s in range(c.values.shape[0]):
        ok = np.isfinite(c.values[s]) & (c.steps <= end)
        if frac > 0:
            ok &= c.steps > end * (1 - frac)
            v = c.values[s][ok]
        else:
            v = c.values[s][ok][-last:]
        vals.append(float(v.mean()) if v.size else math.nan)
    return np.array(vals)


# ----------------------------------------------------------------------------- reading the runs


def _job(js: list[Job], name: str) -> Job:
    """The planned job of that name, or an "unplanned" stand-in (left out by --algos) that has no
    results."""
    return next((j for j in js if j.name == name), Job(name, "unplanned", (), ""))


def _load(root: str, job: Job) -> list[results.Run] | None:
    """The job's runs (a sweep: one per point), or None while it has no eval.csv rows."""
    if job.kind == "unplanned":
        return None
    path = os.path.join(root, job.out)
    try:
        runs = results.load_sweep(path) if job.kind == "sweep" else [results.load_run(path)]
    except results.ResultsError:
        return None
    if any(r.eval is None or not len(r.eval["env_steps"]) for r in runs):
        return None
    return runs


def _runs_of(root: str, js: list[Job], name: str, sec: Section) -> list[results.Run] | None:
    """The runs of job ``name`` (None, noted in ``sec.missing``, while it has none)."""
    runs = _load(root, _job(js, name))
    if runs is None:
        sec.missing.append(name)
    return runs


def _score(root: str, job: Job) -> np.ndarray | None:
    if job.kind == "unplanned":
        return None
    try:
        with open(os.path.join(root, job.out, "score.json")) as f:
            return np.array(json.load(f)["per_seed"], dtype=float)
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _pair_verdicts(sec: Section, claims: Sequence[Claim], values: dict[tuple[str, str], np.ndarray]) -> None:
    for c in claims:
        a, b = values.get((c.env, c.a)), values.get((c.env, c.b))
        if a is None or b is None:
            sec.verdicts.append((c.text, "missing", "not run yet"))
            continue
        v, ev = verdict(a, b, c.relation)
        sec.verdicts.append((c.text, v, ev))


def _plot(root: str, comp: str, runs: list[results.Run], metrics: str, sec: Section) -> None:
    if not runs:
        return
    rel = os.path.join("figures", f"{comp}.png")
    try:
        results.plot(runs, metrics.split(","), os.path.join(root, rel), title=comp)
    except results.ResultsError as e:  # no matplotlib, or nothing to draw yet
        sec.missing.append(f"figure {rel}: {e}")
        return
    sec.figures.append(rel)


def _against_reference(key: str, ref: str, others: Sequence[str], tv: dict[str, float], at: str = ""):
    """A claim per other algo against ``ref``, in the direction of the thesis values ``tv``."""
    claims = []
    for other in others:
        if other == ref:
            continue
        hi, lo = (ref, other) if tv[ref] >= tv[other] else (other, ref)
        claims.append(Claim(f"{key}: {hi} > {lo}{at} (thesis {tv[hi]:g} vs {tv[lo]:g})", key, hi, lo))
    return claims


# ---------------------------------------------------------------------------- summaries, per kind


def _table_summary(comp: Comparison, root: str, js: list[Job], o: Options, use_envs, data) -> Section:
    """Returns at a thesis table's env steps (Tables 4.2 / 4.4 / 4.6): ours vs the thesis per
    (env, algo), one claim per algo against the reference."""
    cid, algos = comp.id, comp.algos
    sec = Section(
        columns=["env", "at (ours)", *[f"{a} ours" for a in algos], *[f"{a} thesis" for a in algos]]
    )
    values: dict[tuple[str, str], np.ndarray] = {}
    runs_all = []
    for env in use_envs:
        row = table_row(comp, data, env)
        at = o.steps(row["at"])
        cells: dict[str, Any] = {"env": env, "at (ours)": f"{at:,}"}
        for algo in algos:
            runs = _runs_of(root, js, f"{cid}/{env}-{algo}", sec)
            if runs is None:
                cells[f"{algo} ours"] = "not run"
            else:
                runs_all += runs
                v = _run_seed_values(runs[0], "return_mean", at)
                values[(env, algo)] = v
                cells[f"{algo} ours"] = _pm(v)
            cells[f"{algo} thesis"] = f"{row['values'][algo]:g}"
        sec.rows.append(cells)
    claims = []
    for env in use_envs:
        row = table_row(comp, data, env)
        claims += _against_reference(env, comp.reference, algos, row["values"], f" at {row['at']:,}")
    _pair_verdicts(sec, claims, values)
    _plot(root, cid, runs_all, "return_mean", sec)
    return sec


def _final_return_summary(comp: Comparison, root: str, js: list[Job], o: Options, use_envs, data) -> Section:
    """The figure claims of chapter 3: each seed's mean return over its last ``FINAL_EVALS``
    evaluations."""
    cid, algos = comp.id, comp.algos
    sec = Section(columns=["env", *[f"{a}" for a in algos]])
    values, runs_all = {}, []
    for env in use_envs:
        cells = {"env": env}
        for algo in algos:
            runs = _runs_of(root, js, f"{cid}/{env}-{algo}", sec)
            if runs is None:
                cells[algo] = "not run"
                continue
            runs_all += runs
            values[(env, algo)] = v = _run_seed_values(runs[0], "return_mean", None, last=FINAL_EVALS)
            cells[algo] = _pm(v)
        sec.rows.append(cells)
    _pair_verdicts(sec, [c.for_env(env) for env in use_envs for c in comp.claims], values)
    _plot(root, cid, runs_all, "return_mean", sec)
    return sec


def _second_half_summary(comp: Comparison, root: str, js: list[Job], o: Options, use_envs, data) -> Section:
    """Per (env, algo) each seed's mean of the comparison's metrics over the second half of
    training (section 3.2, Figure 3.2: |mu_k| and saturated actions)."""
    cid, algos, metrics = comp.id, comp.algos, tuple(comp.settings["metrics"])
    sec = Section(columns=["env", "algo", *metrics])
    values, runs_all = {}, []
    for env in use_envs:
        for algo in algos:
            runs = _runs_of(root, js, f"{cid}/{env}-{algo}", sec)
            cells = {"env": env, "algo": algo}
            if runs is None:
                sec.rows.append({**cells, **{m: "not run" for m in metrics}})
                continue
            runs_all += runs
            sec.rows.append(_second_half_cells(runs[0], metrics, env, algo, values, cells))
    _pair_verdicts(sec, [c.for_env(env) for env in use_envs for c in comp.claims], values)
    _plot(root, cid, runs_all, ",".join(metrics), sec)
    return sec


def _qbias_summary(comp: Comparison, root: str, js: list[Job], o: Options, use_envs, data) -> Section:
    """Figures 4.4-4.5: AQE's normalised Q bias (second-half means) per K of the sweep and per N."""
    cid, metrics = comp.id, tuple(comp.settings["metrics"])
    keep_k, (n_lo, n_hi) = comp.settings["keep_k"], comp.settings["std_claim"]
    (algo,) = comp.algos
    sec = Section(columns=["env", "setting", *metrics])
    values, runs_all, claims = {}, [], []
    for env in use_envs:
        points = _runs_of(root, js, f"{cid}/{env}-keep_k", sec) or []
        by_k = {float(r.config["algo"]["keep_k"]): r for r in points}
        settings = [(f"K={k}", by_k.get(float(k))) for k in keep_k]
        for n, _ in qbias_critics(comp):
            runs = _runs_of(root, js, f"{cid}/{env}-{algo}-N{n}", sec)
            settings.append((f"N={n}", None if runs is None else runs[0]))
        for label, run in settings:
            cells = {"env": env, "setting": label}
            if run is None:
                sec.rows.append({**cells, **{m: "not run" for m in metrics}})
                continue
            runs_all.append(run)
            sec.rows.append(_second_half_cells(run, metrics, env, label, values, cells))
        for hi, lo in zip(keep_k[1:], keep_k[:-1]):
            claims.append(
                Claim(
                    f"{env}: mean normalised bias falls as K falls (K={hi} > K={lo})",
                    env,
                    f"K={hi}:q_bias_mean",
                    f"K={lo}:q_bias_mean",
                )
            )
        claims.append(
            Claim(
                f"{env}: a larger ensemble has a lower std of bias (N={n_lo} > N={n_hi})",
                env,
                f"N={n_lo}:q_bias_std",
                f"N={n_hi}:q_bias_std",
            )
        )
    _pair_verdicts(sec, claims, values)
    _plot(root, cid, runs_all, ",".join(metrics), sec)
    return sec


def _offline_summary(comp: Comparison, root: str, js: list[Job], o: Options, use_envs, data) -> Section:
    """Table 5.1: score.json's per-seed scores of each offline learner per batch, ours vs the
    thesis, one claim per learner against the reference (BAIL)."""
    cid, algos = comp.id, comp.algos
    table = thesis_table(data, comp.table)
    sec = Section(columns=["batch", *[f"{a} ours" for a in algos], *[f"{a} thesis" for a in algos]])
    values, claims = {}, []
    for env in use_envs:
        for batch, _, _, _ in offline_datasets(comp, env):
            for b in offline_batches(comp):
                row = next(
                    (r for r in table["row"] if (r["batch"], r["env"], r["b"]) == (batch, env, b)), None
                )
                key = f"{batch} {env} B{b}"
                cells = {"batch": key}
                for a in algos:
                    job = _job(js, f"{cid}/{env}-{batch}-B{b}-{a}")
                    v = _score(root, job)
                    if v is None:
                        sec.missing.append(job.name)
                        cells[f"{a} ours"] = "not run"
                    else:
                        values[(key, a)] = v
                        cells[f"{a} ours"] = _pm(v)
                    cells[f"{a} thesis"] = "—" if row is None else "{:g} ± {:g}".format(*row["values"][a])
                sec.rows.append(cells)
                if row is None:
                    continue
                tv = {a: row["values"][a][0] for a in algos}
                claims += _against_reference(key, comp.reference, algos, tv)
    _pair_verdicts(sec, claims, values)
    return sec


#: How each kind of comparison (``Comparison.kind``) is summarised from its run directories:
#: ``summary(comp, root, jobs, options, envs, thesis_data())``.
SUMMARIES: dict[str, Callable[..., Section]] = {
    "table": _table_summary,
    "final-return": _final_return_summary,
    "second-half": _second_half_summary,
    "qbias": _qbias_summary,
    "offline": _offline_summary,
}


# ---------------------------------------------------------------------------------------- Markdown


def _md_table(columns: list[str], rows: list[dict[str, Any]]) -> list[str]:
    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    out += ["| " + " | ".join(str(r.get(c, "")) for c in columns) + " |" for r in rows]
    return out


def summarize(comp: Comparison, root: str, js: list[Job], o: Options, use_envs: tuple[str, ...]) -> Section:
    """The report section of ``comp`` from the run directories of its jobs ``js`` under ``root``."""
    return SUMMARIES[comp.kind](comp, root, js, o, use_envs, thesis_data())


def report(root: str, md: str | None = None, commit: str = "") -> str:
    """The reproduction report of ``root`` as Markdown (also written to ``md`` when given; figure
    paths are then made relative to it)."""
    o, jobs = load_plan(root)
    ledger = read_json(os.path.join(root, LEDGER_FILE), {"jobs": {}})["jobs"]
    why = o.comparable()
    base = os.path.dirname(os.path.abspath(md)) if md else os.path.abspath(root)
    lines = [
        "<!-- written by `mjxrl reproduce report`; edit the protocol in "
        "configs/reproduction/comparisons.toml -->",
        "# Reproduction of the thesis' comparisons",
        "",
        f"Directory: `{root}`, options: `{describe_options(o)}`"
        + (f", commit `{commit}`" if commit else "")
        + ".",
        "",
        "Verdict rule (predeclared, `mjxrl.thesis.report.verdict`): per-seed values a, b; "
        "d = mean(a) - mean(b), se = sqrt(var(a)/n_a + var(b)/n_b). 'a > b' is **confirmed** if "
        "d > 2 se, **contradicted** if d < -2 se, else **inconclusive**; 'a about equal to b' (m = 10% "
        "of the larger |mean|) is confirmed if |d| + 2 se <= m, contradicted if |d| - 2 se > m, else "
        "inconclusive.",
        "",
    ]
    if why:
        lines += [
            f"**Not comparable with the thesis**: {'; '.join(why)}. The statistics below are real but "
            "every verdict reads 'not comparable'.",
            "",
        ]
    for cid, js in jobs.items():
        comp = COMPARISONS[cid]
        use_envs = envs_of(comp, o)
        sec = summarize(comp, root, js, o, use_envs)
        wall = sum(ledger.get(j.name, {}).get("wall_s", 0.0) for j in js)
        devices = sorted({d for j in js for d in ledger.get(j.name, {}).get("devices", [])})
        done = sum(ledger.get(j.name, {}).get("status") == "done" for j in js)
        lines += [f"## {comp.title}", "", f"Thesis: {comp.where}. Envs: {', '.join(use_envs)}.", ""]
        if comp.note:
            lines += [comp.note, ""]
        lines += [
            f"Jobs done: {done} of {len(js)}; wall time {wall:,.0f} s on "
            f"{', '.join(devices) or 'no device yet'}.",
            "",
            "| claim | verdict | evidence |",
            "|---|---|---|",
        ]
        for text, v, ev in sec.verdicts:
            shown = "not comparable" if why and v not in ("missing",) else v
            lines.append(f"| {text} | {shown} | {ev} |")
        lines += ["", *_md_table(sec.columns, sec.rows), ""]
        if sec.missing:
            lines += [f"Not run yet or unreadable: {', '.join(sec.missing)}.", ""]
        for fig in sec.figures:
            lines += [f"![{cid}]({os.path.relpath(os.path.join(os.path.abspath(root), fig), base)})", ""]
        lines += ["<details><summary>commands (run in the reproduction directory)</summary>", "", "```bash"]
        lines += [j.command(".") for j in js]
        lines += ["```", "</details>", ""]
    text = "\n".join(lines)
    if md:
        with open(md, "w") as f:
            f.write(text)
    return text
