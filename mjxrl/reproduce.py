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

``report`` reads the run directories and writes Markdown: the protocol and the exact commands,
our mean ± std over seeds next to the thesis' number, the figure (``mjxrl plot``), and a verdict
per claim by one predeclared rule (``verdict``). A run at ``--scale`` < 1, with fewer than
``THESIS_SEEDS`` seeds or a physics preset other than ``faithful`` is reported, but every verdict
then reads "not comparable" with the reason.
"""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from . import results

THESIS_SEEDS = 5
PLAN_FILE = "plan.json"
LEDGER_FILE = "ledger.json"
#: A job is not started with less than this many seconds of the budget left.
MIN_START_S = 30.0
#: After SIGTERM, how long a job may take to reach its chunk end and checkpoint before SIGKILL.
STOP_GRACE_S = 300.0


class ReproduceError(ValueError):
    """Bad options or an output directory planned differently; the message says what to do."""


# ------------------------------------------------------------------------------------------ thesis


@functools.cache
def thesis_data() -> dict[str, Any]:
    """``configs/reproduction/thesis.toml``: the thesis' tables and claims, with line numbers
    (read once per process; callers only read it)."""
    from importlib import resources

    text = resources.files("mjxrl.configs").joinpath("reproduction/thesis.toml").read_text()
    return tomllib.loads(text)


def thesis_table(data: dict[str, Any], table_id: str) -> dict[str, Any]:
    for t in data.get("table", []):
        if t["id"] == table_id:
            return t
    raise KeyError(f"thesis.toml has no table {table_id!r}")


def thesis_claim(data: dict[str, Any], claim_id: str) -> dict[str, Any] | None:
    return next((c for c in data.get("claim", []) if c["id"] == claim_id), None)


# -------------------------------------------------------------------------------------------- jobs


@dataclass(frozen=True)
class Options:
    """What a ``run`` was planned with; a resumed run must use the same."""

    scale: float = 1.0
    seeds: int = THESIS_SEEDS
    physics: str = "faithful"
    envs: tuple[str, ...] = ()  # empty: the comparison's own envs
    sets: tuple[str, ...] = ()  # extra --set for every online job
    algos: tuple[str, ...] = ()  # empty: all of the comparison's algos (online and offline learners)

    def steps(self, thesis_steps: int, unit: int = 1000) -> int:
        """``thesis_steps * scale`` rounded to a multiple of ``unit`` (at least 2 units)."""
        return max(2 * unit, int(round(thesis_steps * self.scale / unit)) * unit)

    def comparable(self) -> list[str]:
        """Why a run with these options cannot be compared with the thesis (empty: it can)."""
        why = []
        if self.scale != 1.0:
            why.append(f"run at --scale {self.scale:g} of the thesis' env steps")
        if self.seeds < THESIS_SEEDS:
            why.append(f"{self.seeds} seeds, the thesis uses {THESIS_SEEDS}")
        if self.physics != "faithful":
            why.append(f"physics preset {self.physics!r}, not the faithful one")
        if self.sets:
            why.append(f"extra overrides {' '.join(self.sets)}")
        return why


@dataclass(frozen=True)
class Job:
    """One mjxrl command line. ``out`` is relative to the reproduction directory."""

    name: str  # unique, also the log file name
    kind: str  # train | sweep | dataset | offline
    argv: tuple[str, ...]  # mjxrl arguments, without --out / --resume / --overwrite
    out: str
    env_steps: int = 0  # online env steps over all seeds (train / sweep / dataset), for `list`
    needs: tuple[str, ...] = ()  # names of jobs whose outputs this one reads

    def command(self, root: str = "OUT") -> str:
        return " ".join(["mjxrl", *self.argv, "--out", os.path.join(root, self.out)])


def _online_args(env: str, algo: str, steps: int, o: Options, eval_interval: int, extra: Sequence[str] = ()):
    return (
        "--env",
        env,
        "--algo",
        algo,
        "--seeds",
        str(o.seeds),
        "--steps",
        str(steps),
        "--quiet",
        "--set",
        f"env.physics_preset={o.physics}",
        "--set",
        f"train.eval_interval={eval_interval}",
        *[a for s in (*extra, *o.sets) for a in ("--set", s)],
    )


#: Evaluation intervals: chapter 3 every 5000 env steps (section 3.4.1); chapter 4 "after every
#: epoch" with the TQC paper's protocol (section 4.4.1), a 1000-step epoch in the TQC and REDQ code.
EVAL_EVERY_CH3, EVAL_EVERY_CH4 = 5000, 1000


def _eval_interval(steps: int, thesis: int = EVAL_EVERY_CH3) -> int:
    """The thesis' interval; a scaled-down run keeps >= 4 evaluations (and evaluates at most every 1000)."""
    return min(thesis, max(1000, (steps // 4) // 1000 * 1000))


def train_job(
    comp: str,
    env: str,
    algo: str,
    steps: int,
    o: Options,
    extra: Sequence[str] = (),
    tag: str = "",
    eval_every: int = EVAL_EVERY_CH3,
):
    name = f"{comp}/{env}-{algo}{tag}"
    argv = ("train", *_online_args(env, algo, steps, o, _eval_interval(steps, eval_every), extra))
    return Job(name, "train", argv, os.path.join("runs", name), env_steps=steps * o.seeds)


# ------------------------------------------------------------------------------------- comparisons


@dataclass(frozen=True)
class Claim:
    """``a`` is claimed better than (``>``) or about equal to (``~``) ``b`` on ``env``."""

    text: str
    env: str  # env (or batch) the values are keyed by
    a: str  # algo, or "setting:metric"
    b: str
    relation: str = ">"


@dataclass
class Comparison:
    id: str
    title: str
    where: str  # thesis section / table / figure
    envs: tuple[str, ...]
    jobs: Callable[[Options, tuple[str, ...]], list[Job]]
    summarize: Callable[[str, list[Job], Options, tuple[str, ...], dict], Section]
    note: str = ""


@dataclass
class Section:
    """What the report says about one comparison."""

    rows: list[dict[str, Any]] = field(default_factory=list)  # table rows (ours vs thesis)
    columns: list[str] = field(default_factory=list)
    verdicts: list[tuple[str, str, str]] = field(default_factory=list)  # (claim, verdict, evidence)
    figures: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)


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


# --- comparisons: returns at a thesis table's env steps (Tables 4.2 / 4.4 / 4.6)


def _table_comparison(cid, title, where, table_id, algos, envs, extra=None, note=""):
    """Each (env, algo) trained to the table's `at` for that env; cells compared at that step."""

    def at_of(data, env):
        return next((r for r in thesis_table(data, table_id)["row"] if r["env"] == env), None)

    def jobs(o: Options, use_envs):
        data = thesis_data()
        out = []
        for env in use_envs:
            row = at_of(data, env)
            if row is None:
                raise ReproduceError(
                    f"{cid}: thesis Table {table_id} has no row for {env!r}; valid: {', '.join(envs)}"
                )
            for algo in algos:
                extra_sets = (extra or {}).get(algo, ())
                steps = o.steps(row["at"])
                out.append(train_job(cid, env, algo, steps, o, extra_sets, eval_every=EVAL_EVERY_CH4))
        return out

    def summarize(root, js, o, use_envs, data):
        sec = Section(
            columns=["env", "at (ours)", *[f"{a} ours" for a in algos], *[f"{a} thesis" for a in algos]]
        )
        values: dict[tuple[str, str], np.ndarray] = {}
        runs_all = []
        for env in use_envs:
            row = at_of(data, env)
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
            tv = at_of(data, env)["values"]
            for other in algos:
                if other == "aqe":
                    continue
                hi, lo = ("aqe", other) if tv["aqe"] >= tv[other] else (other, "aqe")
                claims.append(
                    Claim(
                        f"{env}: {hi} > {lo} at {at_of(data, env)['at']:,} (thesis {tv[hi]:g} vs {tv[lo]:g})",
                        env,
                        hi,
                        lo,
                    )
                )
        _pair_verdicts(sec, claims, values)
        _plot(root, cid, runs_all, "return_mean", sec)
        return sec

    return Comparison(cid, title, where, tuple(envs), jobs, summarize, note)


# --- comparisons: the figure claims of chapter 3 (final return over the last evaluations)

FINAL_EVALS = 5  # the chapter-3 claims compare each seed's mean return over its last 5 evaluations


def _figure_comparison(cid, title, where, algos, envs, claims_of, horizon=300_000, note=""):
    def jobs(o: Options, use_envs):
        return [train_job(cid, env, algo, o.steps(horizon), o) for env in use_envs for algo in algos]

    def summarize(root, js, o, use_envs, data):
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
        _pair_verdicts(sec, [c for env in use_envs for c in claims_of(env)], values)
        _plot(root, cid, runs_all, "return_mean", sec)
        return sec

    return Comparison(cid, title, where, tuple(envs), jobs, summarize, note)


# --- section 3.2 / Figure 3.2: the squashing exploration problem


def _squash_comparison():
    # Figure 3.2 shows time steps 599,000-600,000 (and ten 1000-step windows, one per 100K)
    cid, algos, envs, horizon = "squash", ("sac-noentropy", "sac", "sop"), ("humanoid",), 600_000

    def jobs(o: Options, use_envs):
        return [train_job(cid, env, a, o.steps(horizon), o) for env in use_envs for a in algos]

    def summarize(root, js, o, use_envs, data):
        metrics = ("mu_abs_mean", "saturated_frac", "return_mean")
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
                # each seed's mean over the second half of training (300K-600K)
                sec.rows.append(_second_half_cells(runs[0], metrics, env, algo, values, cells))
        claims = []
        for env in use_envs:
            for other in ("sac", "sop"):
                claims.append(
                    Claim(
                        f"{env}: |mu_k| of SAC without entropy > {other}'s",
                        env,
                        "sac-noentropy:mu_abs_mean",
                        f"{other}:mu_abs_mean",
                    )
                )
                claims.append(
                    Claim(
                        f"{env}: saturated actions of SAC without entropy > {other}'s",
                        env,
                        "sac-noentropy:saturated_frac",
                        f"{other}:saturated_frac",
                    )
                )
        _pair_verdicts(sec, claims, values)
        _plot(root, cid, runs_all, "mu_abs_mean,saturated_frac,return_mean", sec)
        return sec

    return Comparison(
        cid,
        "Squashing exploration: |mu_k| and saturated actions, SAC without entropy vs SAC and SOP",
        "section 3.2, Figure 3.2",
        envs,
        jobs,
        summarize,
        "Statistic: each seed's mean over the second half of training of train.csv's mu_abs_mean (mean "
        "|mu_k| of the actor's pre-tanh output) and saturated_frac (fraction of |a_k| > 0.99 M).",
    )


# --- Figures 4.4-4.5: AQE's normalised Q bias as K and N vary

QBIAS_K = (4, 10, 16, 20)  # of N*h = 20 estimates
QBIAS_N = (2, 5, 10, 15)  # h = 2, K = 80% of N*h (the thesis keeps the kept percentage unchanged)


def _qbias_comparison():
    cid, horizon = "qbias", 300_000

    def jobs(o: Options, use_envs):
        out = []
        for env in use_envs:
            steps = o.steps(horizon)
            grid = "algo.keep_k=" + ",".join(map(str, QBIAS_K))
            every = _eval_interval(steps, EVAL_EVERY_CH4)
            argv = ("sweep", *_online_args(env, "aqe", steps, o, every), "--grid", grid)
            out.append(
                Job(
                    f"{cid}/{env}-keep_k",
                    "sweep",
                    argv,
                    os.path.join("runs", cid, f"{env}-keep_k"),
                    steps * o.seeds * len(QBIAS_K),
                )
            )
            for n in QBIAS_N:
                k = round(0.8 * n * 2)
                out.append(
                    train_job(
                        cid,
                        env,
                        "aqe",
                        steps,
                        o,
                        (f"algo.num_critics={n}", f"algo.keep_k={k}"),
                        tag=f"-N{n}",
                        eval_every=EVAL_EVERY_CH4,
                    )
                )
        return out

    def summarize(root, js, o, use_envs, data):
        metrics = ("q_bias_mean", "q_bias_std", "return_mean")
        sec = Section(columns=["env", "setting", *metrics])
        values, runs_all, claims = {}, [], []
        for env in use_envs:
            points = _runs_of(root, js, f"{cid}/{env}-keep_k", sec) or []
            by_k = {float(r.config["algo"]["keep_k"]): r for r in points}
            settings = [(f"K={k}", by_k.get(float(k))) for k in QBIAS_K]
            for n in QBIAS_N:
                runs = _runs_of(root, js, f"{cid}/{env}-aqe-N{n}", sec)
                settings.append((f"N={n}", None if runs is None else runs[0]))
            for label, run in settings:
                cells = {"env": env, "setting": label}
                if run is None:
                    sec.rows.append({**cells, **{m: "not run" for m in metrics}})
                    continue
                runs_all.append(run)
                sec.rows.append(_second_half_cells(run, metrics, env, label, values, cells))
            for hi, lo in zip(QBIAS_K[1:], QBIAS_K[:-1]):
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
                    f"{env}: a larger ensemble has a lower std of bias (N={QBIAS_N[0]} > N=10)",
                    env,
                    f"N={QBIAS_N[0]}:q_bias_std",
                    "N=10:q_bias_std",
                )
            )
        _pair_verdicts(sec, claims, values)
        _plot(root, cid, runs_all, "q_bias_mean,q_bias_std,return_mean", sec)
        return sec

    return Comparison(
        cid,
        "AQE ablation: normalised Q bias and its std as K and N vary",
        "section 4.5, Figures 4.4-4.5",
        ("hopper",),
        jobs,
        summarize,
        f"K in {QBIAS_K} of N*h = 20 (one vmapped sweep); N in {QBIAS_N} with h = 2 and K = round(0.8 N h). "
        "Statistic: each seed's mean over the second half of training of eval.csv's q_bias_mean / "
        "q_bias_std (REDQ's normalised bias, docs/algorithms/aqe.md). The thesis runs this on Ant to 1M "
        "(Figure 4.4) and on the other envs in Figure 4.5; we default to hopper at 300K.",
    )


# --- Table 5.1: BAIL vs BC vs BCQ on generated training batches

OFFLINE_BATCHES = (
    ("ddpg-sigma0.1", "ddpg-bcq", "0.1"),
    ("ddpg-sigma0.5", "ddpg-bcq", "0.5"),
    ("sac", "sac", ""),
)  # the BCQ authors' DDPG, as thesis section 5.3.1 says (configs/algo/ddpg-bcq.toml)
OFFLINE_ALGOS = ("bail", "bcq", "bc")


def _offline_comparison():
    cid, envs, thesis_steps = "offline", ("hopper", "walker2d"), 1_000_000

    def datasets(env):
        for batch, algo, sigma in OFFLINE_BATCHES:
            yield batch, algo, sigma, f"data/{env}-{batch}-v0"

    def jobs(o: Options, use_envs):
        out = []
        steps = o.steps(thesis_steps)
        epochs = max(2, round(100 * min(1.0, o.scale)))
        for env in use_envs:
            for batch, algo, sigma, path in datasets(env):
                argv = [
                    "dataset",
                    "generate",
                    "--kind",
                    "training",
                    "--env",
                    env,
                    "--algo",
                    algo,
                    "--seeds",
                    "2",
                    "--steps",
                    str(steps),
                    "--quiet",
                    "--set",
                    f"env.physics_preset={o.physics}",
                ]
                if sigma:
                    argv += ["--sigma", sigma]
                argv += [a for x in o.sets for a in ("--set", x)]
                gen = f"{cid}/{env}-{batch}"
                out.append(Job(gen, "dataset", tuple(argv), path, env_steps=2 * steps))
                for b in (1, 2):
                    data = f"{path[: -len('-v0')]}-seed{b - 1}-v0"  # B1, B2: the generation's seeds 0, 1
                    for a in OFFLINE_ALGOS:
                        argv = (
                            "offline",
                            "--dataset",
                            data,
                            "--algo",
                            a,
                            "--seeds",
                            str(o.seeds),
                            "--epochs",
                            str(epochs),
                            "--quiet",
                        )
                        if a == "bail" and epochs != 100:  # the thesis' 50 envelope epochs of 100, scaled
                            argv += ("--set", f"algo.envelope_epochs={epochs / 2:g}")
                        out.append(
                            Job(
                                f"{cid}/{env}-{batch}-B{b}-{a}",
                                "offline",
                                argv,
                                os.path.join("runs", cid, f"{env}-{batch}-B{b}-{a}"),
                                needs=(gen,),
                            )
                        )
        return out

    def summarize(root, js, o, use_envs, data):
        table = thesis_table(data, "5.1")
        sec = Section(
            columns=["batch", *[f"{a} ours" for a in OFFLINE_ALGOS], *[f"{a} thesis" for a in OFFLINE_ALGOS]]
        )
        values, claims = {}, []
        for env in use_envs:
            for batch, _, _, _ in datasets(env):
                for b in (1, 2):
                    row = next(
                        (r for r in table["row"] if (r["batch"], r["env"], r["b"]) == (batch, env, b)), None
                    )
                    key = f"{batch} {env} B{b}"
                    cells = {"batch": key}
                    for a in OFFLINE_ALGOS:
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
                    tv = {a: row["values"][a][0] for a in OFFLINE_ALGOS}
                    for other in OFFLINE_ALGOS[1:]:
                        hi, lo = ("bail", other) if tv["bail"] >= tv[other] else (other, "bail")
                        claims.append(
                            Claim(f"{key}: {hi} > {lo} (thesis {tv[hi]:g} vs {tv[lo]:g})", key, hi, lo)
                        )
        _pair_verdicts(sec, claims, values)
        return sec

    return Comparison(
        cid,
        "BAIL vs BCQ vs BC on DDPG (sigma 0.1, 0.5) and SAC training batches",
        "section 5.4, Table 5.1 (subset)",
        envs,
        jobs,
        summarize,
        "Two batches (B1, B2 = seeds 0 and 1 of one vmapped generation) per (env, behaviour): the whole "
        "replay stream of a 1M-step DDPG or SAC run. Score: score.json's per-seed mean of the last 10 "
        "evaluations (docs/datasets.md), 5 seeds per algorithm, 100 epochs.",
    )


# ---------------------------------------------------------------------------------------- registry


def _c3(env, a, b, relation=">"):
    word = "about equal to" if relation == "~" else "better than"
    return Claim(f"{env}: {a} {word} {b}", env, a, b, relation)


MUJOCO = ("hopper", "walker2d", "halfcheetah", "ant", "humanoid")
C3_ENVS = ("hopper", "walker2d", "halfcheetah")

COMPARISONS: dict[str, Comparison] = {
    c.id: c
    for c in (
        _figure_comparison(
            "sop",
            "SOP and SOP_IG vs SAC vs TD3+",
            "section 3.4.1, Figure 3.4",
            ("sop", "sop-ig", "sac", "td3plus"),
            C3_ENVS,
            lambda env: [_c3(env, "sop", "sac", "~"), _c3(env, "sop-ig", "sac", "~")],
            note="Thesis: 'SAC and SOP have similar sample efficiency and robustness across all "
            "environments' (10 seeds, 5 evaluation episodes every 5000 steps, to 3M). "
            "Here: 300K steps by default.",
        ),
        _figure_comparison(
            "ere",
            "SOP+ERE and SAC+ERE vs SAC",
            "section 3.4.2, Figure 3.5",
            ("sac", "sac-ere", "sop-ere"),
            C3_ENVS,
            lambda env: [_c3(env, "sop-ere", "sac"), _c3(env, "sac-ere", "sac")],
            note="Thesis: 'ERE gives a significant boost to all three algorithms, surpassing SAC'.",
        ),
        _figure_comparison(
            "per-exp",
            "SOP with ERE, EXP and PER sampling",
            "section 3.4.3, Figure 3.8",
            ("sop", "sop-ere", "sop-exp", "sop-per"),
            C3_ENVS,
            lambda env: [
                _c3(env, "sop-exp", "sop"),
                _c3(env, "sop-ere", "sop-exp"),
                _c3(env, "sop-per", "sop", "~"),
            ],
            note="Thesis: EXP boosts SOP, 'although not as good as ERE'; PER 'does not give a significant "
            "performance boost to SOP (if any boost at all)'.",
        ),
        _squash_comparison(),
        _table_comparison(
            "aqe-mujoco",
            "AQE vs SAC, REDQ, TQC on MuJoCo (per-env K and TQC drop, configs/tuned)",
            "section 4.4.1, Table 4.2",
            "4.2",
            ("sac", "tqc", "redq", "aqe"),
            MUJOCO,
            note="Returns at 100K (Hopper, Walker2d, HalfCheetah) and 250K (Ant, Humanoid) env steps.",
        ),
        _table_comparison(
            "aqe-dmc",
            "AQE vs SAC on DeepMind Control at 100K (fixed hyper-parameters)",
            "section 4.4.2, Table 4.6 (subset)",
            "4.6",
            ("sac", "aqe"),
            (
                "cheetah-run",
                "walker-run",
                "hopper-hop",
                "fish-swim",
                "quadruped-walk",
                "quadruped-run",
                "humanoid-stand",
                "humanoid-walk",
                "humanoid-run",
            ),
            extra={"aqe": ("algo.keep_k=16",)},
        ),
        _qbias_comparison(),
        _offline_comparison(),
    )
}
#: The envs a comparison runs when --envs is not given (aqe-dmc: the four cheapest of Table 4.6).
DEFAULT_ENVS = {"aqe-dmc": ("cheetah-run", "walker-run", "hopper-hop", "fish-swim")}


def envs_of(comp: Comparison, o: Options) -> tuple[str, ...]:
    if not o.envs:
        return DEFAULT_ENVS.get(comp.id, comp.envs)
    use = tuple(e for e in o.envs if e in comp.envs)
    return use


def plan(ids: Sequence[str], o: Options) -> dict[str, list[Job]]:
    """The jobs of each comparison (ReproduceError on an unknown id or env)."""
    unknown = [i for i in ids if i not in COMPARISONS]
    if unknown:
        raise ReproduceError(f"unknown comparison {', '.join(unknown)}; valid: {', '.join(COMPARISONS)}, all")
    if o.envs:
        known = {e for i in ids for e in COMPARISONS[i].envs}
        bad = [e for e in o.envs if e not in known]
        if bad:
            raise ReproduceError(
                f"--envs {','.join(bad)}: not an env of {', '.join(ids)}; valid: {', '.join(sorted(known))}"
            )
    if not 0 < o.scale <= 1:  # (NaN too)
        raise ReproduceError(f"--scale {o.scale:g}: must be in (0, 1] (1 = the thesis' env steps)")
    if o.seeds < 2:
        raise ReproduceError(
            f"--seeds {o.seeds}: at least 2 are needed for a mean ± std (thesis: {THESIS_SEEDS})"
        )
    out = {i: COMPARISONS[i].jobs(o, envs_of(COMPARISONS[i], o)) for i in ids}
    if o.algos:
        known = {_algo_of(j) for js in out.values() for j in js} - {None}
        bad = [a for a in o.algos if a not in known]
        if bad:
            raise ReproduceError(
                f"--algos {','.join(bad)}: not an algo of {', '.join(ids)}; valid: {', '.join(sorted(known))}"
            )
        out = {i: [j for j in js if _algo_of(j) in (None, *o.algos)] for i, js in out.items()}
    return out


def _algo_of(job: Job) -> str | None:
    """The algo (or offline learner) a job trains; None for dataset generation, which --algos keeps."""
    if job.kind == "dataset" or "--algo" not in job.argv:
        return None
    return job.argv[job.argv.index("--algo") + 1]


# ------------------------------------------------------------------------------------------ runner


def _read_json(path: str, default: Any) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        return default
    except (OSError, ValueError) as e:
        raise ReproduceError(
            f"{path} is unreadable ({e}); move it away to start that directory over"
        ) from None


def _write_json(path: str, obj: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def _options_from(d: dict[str, Any]) -> Options:
    return Options(
        float(d["scale"]),
        int(d["seeds"]),
        str(d["physics"]),
        tuple(d["envs"]),
        tuple(d["sets"]),
        tuple(d.get("algos", ())),
    )


def record_plan(root: str, ids: Sequence[str], o: Options) -> dict[str, list[Job]]:
    """Plan ``ids`` into ``root``: write/extend plan.json, or refuse when ``root`` was planned with
    other options (nothing is written then)."""
    plan(ids, o)  # validates before anything is written
    path = os.path.join(root, PLAN_FILE)
    old = _read_json(path, None)
    if old is not None:
        prev = _options_from(old["options"])
        if prev != o:
            raise ReproduceError(
                f"{root} was planned with {_describe(prev)}; this run asks for {_describe(o)}. Use the same "
                "options to continue it, or another --out"
            )
        ids = list(dict.fromkeys([*old["comparisons"], *ids]))
    os.makedirs(root, exist_ok=True)
    _write_json(path, {"options": asdict(o), "comparisons": list(ids)})
    return plan(ids, o)


def load_plan(root: str) -> tuple[Options, dict[str, list[Job]]]:
    old = _read_json(os.path.join(root, PLAN_FILE), None)
    if old is None:
        raise ReproduceError(f"{root} has no {PLAN_FILE}: not a directory written by `mjxrl reproduce run`")
    o = _options_from(old["options"])
    return o, plan(old["comparisons"], o)


def _describe(o: Options) -> str:
    parts = [f"--scale {o.scale:g}", f"--seeds {o.seeds}", f"--physics {o.physics}"]
    if o.envs:
        parts.append(f"--envs {','.join(o.envs)}")
    if o.algos:
        parts.append(f"--algos {','.join(o.algos)}")
    parts += [f"--set {s}" for s in o.sets]
    return " ".join(parts)


def _resume_argv(root: str, job: Job) -> list[str]:
    from . import checkpoint

    out = job.out
    if job.kind == "train" and checkpoint.latest(os.path.join(root, out)):
        return ["train", "--resume", out, "--quiet"]
    if job.kind == "sweep" and os.path.exists(os.path.join(root, out, results.SWEEP_FILE)):
        return [*job.argv, "--out", out, "--resume"]
    return [*job.argv, "--out", out, "--overwrite"]


def device_name() -> str:
    """The accelerator jobs run on, asked of a separate process (this one never touches jax)."""
    code = (
        "import jax; d = jax.devices()[0]; k = d.device_kind; "
        "print((k if k.lower() == d.platform else f'{d.platform} {k}') + f' x{jax.device_count()}')"
    )
    try:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        return p.stdout.strip().splitlines()[-1] if p.returncode == 0 and p.stdout.strip() else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run(
    root: str,
    ids: Sequence[str],
    o: Options,
    budget_s: float | None = None,
    retry_failed: bool = False,
    log: Callable[[str], None] = print,
) -> int:
    """Run the planned jobs of ``ids`` in order until done or out of budget. Returns 0 when every
    job is done, 75 when the budget ran out (run again to continue), 1 when some job failed,
    128+signal when stopped by a signal."""
    if budget_s is not None and not 0 < budget_s < math.inf:  # before the directory is made
        raise ReproduceError(f"--budget-s {budget_s:g}: must be a finite number of seconds > 0")
    jobs = [j for js in record_plan(root, ids, o).values() for j in js if j.name.split("/")[0] in ids]
    ledger_path = os.path.join(root, LEDGER_FILE)
    ledger = _read_json(ledger_path, {"jobs": {}})
    os.makedirs(os.path.join(root, "logs"), exist_ok=True)
    deadline = math.inf if budget_s is None else time.monotonic() + budget_s
    device = device_name()
    log(f"mjxrl reproduce: {len(jobs)} jobs of {', '.join(ids)} in {root} on {device}")
    stop = {"sig": 0}
    child: dict[str, subprocess.Popen | None] = {"p": None}

    def on_signal(signum, frame):
        stop["sig"] = signum
        if child["p"] is not None and child["p"].poll() is None:
            child["p"].send_signal(signal.SIGTERM)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    failed = out_of_budget = False
    try:
        for n, job in enumerate(jobs, 1):
            entry = ledger["jobs"].setdefault(job.name, {"status": "pending", "attempts": 0, "wall_s": 0.0})
            if entry["status"] == "done" or (entry["status"] == "failed" and not retry_failed):
                failed |= entry["status"] == "failed"
                continue
            blocked = [d for d in job.needs if ledger["jobs"].get(d, {}).get("status") != "done"]
            if blocked:
                log(f"[{n}/{len(jobs)}] {job.name}: waits for {', '.join(blocked)}")
                continue
            left = deadline - time.monotonic()
            if left < MIN_START_S:
                out_of_budget = True
                break
            argv = _resume_argv(root, job)
            log_rel = os.path.join("logs", job.name.replace("/", "__") + ".log")
            log(f"[{n}/{len(jobs)}] {job.name}: mjxrl {' '.join(argv)}")
            t0 = time.monotonic()
            with open(os.path.join(root, log_rel), "a") as f:
                f.write(f"\n$ mjxrl {' '.join(argv)}\n")
                f.flush()
                p = subprocess.Popen(
                    [sys.executable, "-m", "mjxrl", *argv],
                    cwd=root,
                    stdout=f,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
                child["p"] = p
                try:
                    rc = p.wait(timeout=None if math.isinf(left) else left)
                except subprocess.TimeoutExpired:
                    out_of_budget = True
                    p.send_signal(signal.SIGTERM)
                    try:
                        rc = p.wait(timeout=STOP_GRACE_S)
                    except subprocess.TimeoutExpired:
                        p.kill()
                        rc = p.wait()
                child["p"] = None
            wall = time.monotonic() - t0
            entry["attempts"] += 1
            entry["wall_s"] = round(entry["wall_s"] + wall, 1)
            entry.setdefault("devices", [])
            if device not in entry["devices"]:
                entry["devices"].append(device)
            entry["log"] = log_rel
            entry["rc"] = rc
            if rc == 0:
                entry["status"] = "done"
            elif rc in (128 + signal.SIGTERM, 128 + signal.SIGINT, -signal.SIGKILL, -signal.SIGTERM):
                entry["status"] = "partial" if job.kind in ("train", "sweep") else "pending"
            else:
                entry["status"] = "failed"
                failed = True
            _write_json(ledger_path, ledger)
            log(
                f"[{n}/{len(jobs)}] {job.name}: {entry['status']} (rc {rc}) after {wall:.0f} s; log {log_rel}"
            )
            if stop["sig"] or out_of_budget:
                break
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _write_json(ledger_path, ledger)
    if stop["sig"]:
        log(f"mjxrl reproduce: stopped by signal {stop['sig']}; the same command continues")
        return 128 + stop["sig"]
    if out_of_budget:
        log("mjxrl reproduce: budget used up; the same command continues where this one stopped")
        return 75
    return 1 if failed else 0


# ------------------------------------------------------------------------------------------ report


def _md_table(columns: list[str], rows: list[dict[str, Any]]) -> list[str]:
    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    out += ["| " + " | ".join(str(r.get(c, "")) for c in columns) + " |" for r in rows]
    return out


def report(root: str, md: str | None = None, commit: str = "") -> str:
    """The reproduction report of ``root`` as Markdown (also written to ``md`` when given; figure
    paths are then made relative to it)."""
    o, jobs = load_plan(root)
    ledger = _read_json(os.path.join(root, LEDGER_FILE), {"jobs": {}})["jobs"]
    data = thesis_data()
    why = o.comparable()
    base = os.path.dirname(os.path.abspath(md)) if md else os.path.abspath(root)
    lines = [
        "<!-- written by `mjxrl reproduce report`; edit the protocol in mjxrl/reproduce.py -->",
        "# Reproduction of the thesis' comparisons",
        "",
        f"Directory: `{root}`, options: `{_describe(o)}`" + (f", commit `{commit}`" if commit else "") + ".",
        "",
        "Verdict rule (predeclared, `mjxrl.reproduce.verdict`): per-seed values a, b; d = mean(a) - mean(b), "
        "se = sqrt(var(a)/n_a + var(b)/n_b). 'a > b' is **confirmed** if d > 2 se, **contradicted** if "
        "d < -2 se, else **inconclusive**; 'a about equal to b' (m = 10% of the larger |mean|) is "
        "confirmed if |d| + 2 se <= m, contradicted if |d| - 2 se > m, else inconclusive.",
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
        sec = comp.summarize(root, js, o, use_envs, data)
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


def describe_plan(ids: Sequence[str], o: Options, commands: bool = False) -> str:
    """What `reproduce list` / `run --dry-run` print: per comparison, its jobs and env steps
    (and, with ``commands``, every job's command line after the summary)."""
    planned = plan(ids, o)
    out = []
    for cid, js in planned.items():
        comp = COMPARISONS[cid]
        steps = sum(j.env_steps for j in js)
        out.append(f"{cid}: {comp.title} ({comp.where})")
        out.append(
            f"  envs {', '.join(envs_of(comp, o))}; {len(js)} jobs; {steps:,} online env steps over all seeds"
        )
    if commands:
        out += ["  " + j.command(".") for js in planned.values() for j in js]
    return "\n".join(out)


# --------------------------------------------------------------------------------------------- CLI

EPILOG = """\
examples:
  mjxrl reproduce list
  mjxrl reproduce run aqe-mujoco --out runs/repro --budget-s 540   (again to continue)
  mjxrl reproduce run all --out runs/repro-smoke --scale 0.01 --seeds 2 --envs hopper
  mjxrl reproduce report runs/repro --md docs/reproduction.md

comparisons (ids):
""" + "\n".join(f"  {c.id:<11} {c.where}: {c.title}" for c in COMPARISONS.values())


def _options_args(p, ids: str = "+") -> None:
    from .config import Number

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
    import argparse

    from .config import Number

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
    from .config import PHYSICS_PRESETS

    cmd = args.reproduce_command
    if cmd is None:
        print("mjxrl reproduce: give a subcommand: list, run or report (see --help)", file=sys.stderr)
        return 2
    try:
        if cmd == "report":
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
