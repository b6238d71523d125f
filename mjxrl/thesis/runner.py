"""The runner: a comparison's jobs (``mjxrl`` command lines), the plan and ledger files of a
reproduction directory, and the subprocess runner with its time budget and resume.

* ``plan`` turns comparisons of the catalogue into ``Job``\\ s, one planner per comparison kind
  (``PLANNERS``);
* ``record_plan`` / ``load_plan`` keep ``OUT/plan.json``: the options and comparisons a directory
  was planned with (a later ``run`` must use the same options);
* ``run`` executes each job as its own ``python -m mjxrl ...`` process (output in
  ``OUT/logs/<job>.log``), stops the running one with SIGTERM at the ``--budget-s`` deadline (a
  ``train``/``sweep`` then checkpoints; the next ``run`` resumes it with ``--resume``) and records
  per job its status, attempts, wall seconds and device in ``OUT/ledger.json``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from .catalogue import COMPARISONS, THESIS_SEEDS, Comparison, thesis_data, thesis_table

PLAN_FILE = "plan.json"
LEDGER_FILE = "ledger.json"
#: A job is not started with less than this many seconds of the budget left.
MIN_START_S = 30.0
#: After SIGTERM, how long a job may take to reach its chunk end and checkpoint before SIGKILL.
STOP_GRACE_S = 300.0


class ReproduceError(ValueError):
    """Bad options or an output directory planned differently; the message says what to do."""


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
        """The job's command line, writing under ``root``."""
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


def eval_interval(steps: int, thesis: int) -> int:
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
    eval_every: int = 5000,
) -> Job:
    """The ``mjxrl train`` job ``<comp>/<env>-<algo><tag>``: ``steps`` env steps per seed,
    evaluated every ``eval_every`` (fewer when scaled down: ``eval_interval``)."""
    name = f"{comp}/{env}-{algo}{tag}"
    argv = ("train", *_online_args(env, algo, steps, o, eval_interval(steps, eval_every), extra))
    return Job(name, "train", argv, os.path.join("runs", name), env_steps=steps * o.seeds)


# ---------------------------------------------------------------------------- planners, per kind


def table_row(comp: Comparison, data: dict[str, Any], env: str) -> dict[str, Any] | None:
    """The row of ``comp``'s thesis table for ``env`` (its ``at`` and ``values``), or None."""
    return next((r for r in thesis_table(data, comp.table)["row"] if r["env"] == env), None)


def _table_jobs(comp: Comparison, o: Options, use_envs: tuple[str, ...]) -> list[Job]:
    """Each (env, algo) trained to the table's ``at`` for that env."""
    data = thesis_data()
    out = []
    for env in use_envs:
        row = table_row(comp, data, env)
        if row is None:
            raise ReproduceError(
                f"{comp.id}: thesis Table {comp.table} has no row for {env!r}; valid: {', '.join(comp.envs)}"
            )
        for algo in comp.algos:
            steps = o.steps(row["at"])
            out.append(
                train_job(comp.id, env, algo, steps, o, comp.extra.get(algo, ()), eval_every=comp.eval_every)
            )
    return out


def _train_jobs(comp: Comparison, o: Options, use_envs: tuple[str, ...]) -> list[Job]:
    """Each (env, algo) trained for the comparison's ``steps`` (scaled)."""
    return [
        train_job(
            comp.id, env, algo, o.steps(comp.steps), o, comp.extra.get(algo, ()), eval_every=comp.eval_every
        )
        for env in use_envs
        for algo in comp.algos
    ]


def qbias_critics(comp: Comparison) -> list[tuple[int, int]]:
    """The (N, K) of the qbias comparison's ensemble-size runs: K = round(keep_frac N h)."""
    s = comp.settings
    return [(n, round(s["keep_frac"] * n * s["critic_heads"])) for n in s["num_critics"]]


def _qbias_jobs(comp: Comparison, o: Options, use_envs: tuple[str, ...]) -> list[Job]:
    """Per env one ``mjxrl sweep`` over ``keep_k`` and one train job per ``num_critics``."""
    (algo,) = comp.algos
    keep_k = comp.settings["keep_k"]
    out = []
    for env in use_envs:
        steps = o.steps(comp.steps)
        grid = "algo.keep_k=" + ",".join(map(str, keep_k))
        every = eval_interval(steps, comp.eval_every)
        argv = ("sweep", *_online_args(env, algo, steps, o, every), "--grid", grid)
        out.append(
            Job(
                f"{comp.id}/{env}-keep_k",
                "sweep",
                argv,
                os.path.join("runs", comp.id, f"{env}-keep_k"),
                steps * o.seeds * len(keep_k),
            )
        )
        for n, k in qbias_critics(comp):
            out.append(
                train_job(
                    comp.id,
                    env,
                    algo,
                    steps,
                    o,
                    (f"algo.num_critics={n}", f"algo.keep_k={k}"),
                    tag=f"-N{n}",
                    eval_every=comp.eval_every,
                )
            )
    return out


def offline_datasets(comp: Comparison, env: str):
    """(batch, behaviour algo, sigma, dataset path) of each training batch generated on ``env``."""
    for b in comp.settings["batches"]:
        yield b["name"], b["algo"], b["sigma"], f"data/{env}-{b['name']}-v0"


def offline_batches(comp: Comparison) -> range:
    """The batch numbers B1, B2, ...: seeds 0, 1, ... of one generation."""
    return range(1, comp.settings["generation_seeds"] + 1)


def _offline_jobs(comp: Comparison, o: Options, use_envs: tuple[str, ...]) -> list[Job]:
    """Per (env, behaviour) one dataset generation, then each offline learner on each of its batches."""
    s = comp.settings
    out = []
    steps = o.steps(comp.steps)
    thesis_epochs = s["epochs"]
    epochs = max(2, round(thesis_epochs * min(1.0, o.scale)))
    for env in use_envs:
        for batch, algo, sigma, path in offline_datasets(comp, env):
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
                str(s["generation_seeds"]),
                "--steps",
                str(steps),
                "--quiet",
                "--set",
                f"env.physics_preset={o.physics}",
            ]
            if sigma:
                argv += ["--sigma", sigma]
            argv += [a for x in o.sets for a in ("--set", x)]
            gen = f"{comp.id}/{env}-{batch}"
            out.append(Job(gen, "dataset", tuple(argv), path, env_steps=s["generation_seeds"] * steps))
            for b in offline_batches(comp):
                data = f"{path[: -len('-v0')]}-seed{b - 1}-v0"  # B1, B2: the generation's seeds 0, 1
                for a in comp.algos:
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
                    if a == "bail" and epochs != thesis_epochs:  # the thesis' envelope epochs, scaled
                        argv += (
                            "--set",
                            f"algo.envelope_epochs={epochs * s['envelope_epochs'] / thesis_epochs:g}",
                        )
                    out.append(
                        Job(
                            f"{comp.id}/{env}-{batch}-B{b}-{a}",
                            "offline",
                            argv,
                            os.path.join("runs", comp.id, f"{env}-{batch}-B{b}-{a}"),
                            needs=(gen,),
                        )
                    )
    return out


#: How each kind of comparison (``Comparison.kind``) becomes jobs: ``planner(comp, options, envs)``.
PLANNERS: dict[str, Callable[[Comparison, Options, tuple[str, ...]], list[Job]]] = {
    "table": _table_jobs,
    "final-return": _train_jobs,
    "second-half": _train_jobs,
    "qbias": _qbias_jobs,
    "offline": _offline_jobs,
}


def envs_of(comp: Comparison, o: Options) -> tuple[str, ...]:
    """The envs ``comp`` runs with options ``o``: its default envs, or those of ``--envs`` it has."""
    if not o.envs:
        return comp.default_envs or comp.envs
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
    out = {}
    for i in ids:
        comp = COMPARISONS[i]
        out[i] = PLANNERS[comp.kind](comp, o, envs_of(comp, o))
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


# ----------------------------------------------------------------------------- plan, ledger files


def read_json(path: str, default: Any) -> Any:
    """A JSON file of the reproduction directory (``default`` if absent; ReproduceError if unreadable)."""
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
    old = read_json(path, None)
    if old is not None:
        prev = _options_from(old["options"])
        if prev != o:
            raise ReproduceError(
                f"{root} was planned with {describe_options(prev)}; this run asks for "
                f"{describe_options(o)}. Use the same options to continue it, or another --out"
            )
        ids = list(dict.fromkeys([*old["comparisons"], *ids]))
    os.makedirs(root, exist_ok=True)
    _write_json(path, {"options": asdict(o), "comparisons": list(ids)})
    return plan(ids, o)


def load_plan(root: str) -> tuple[Options, dict[str, list[Job]]]:
    """The options and the jobs (per comparison) that ``root``'s plan.json was planned with."""
    old = read_json(os.path.join(root, PLAN_FILE), None)
    if old is None:
        raise ReproduceError(f"{root} has no {PLAN_FILE}: not a directory written by `mjxrl reproduce run`")
    o = _options_from(old["options"])
    return o, plan(old["comparisons"], o)


def describe_options(o: Options) -> str:
    """``o`` as the command-line options that give it."""
    parts = [f"--scale {o.scale:g}", f"--seeds {o.seeds}", f"--physics {o.physics}"]
    if o.envs:
        parts.append(f"--envs {','.join(o.envs)}")
    if o.algos:
        parts.append(f"--algos {','.join(o.algos)}")
    parts += [f"--set {s}" for s in o.sets]
    return " ".join(parts)


# ------------------------------------------------------------------------------------------ runner


def _resume_argv(root: str, job: Job) -> list[str]:
    from .. import checkpoint, results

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
    ledger = read_json(ledger_path, {"jobs": {}})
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
