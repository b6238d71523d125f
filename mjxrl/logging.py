"""Host-side sinks: run directory files (config.json, eval.csv, train.csv), progress, TensorBoard.

``RunWriter`` writes the files of every kind of run (``mjxrl train``, ``sweep``, ``offline``); a
``Layout`` names the columns that differ between them.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import sys
import time
from typing import Any, NamedTuple, TextIO

import numpy as np

from .config import Config, to_dict, to_json

EVAL_COLUMNS = [
    "seed",
    "env_steps",
    "return_mean",
    "return_std",
    "return_min",
    "return_max",
    "length_mean",
    "q_bias_mean",
    "q_bias_std",
    "wall_time_s",
]


class OutputDirError(ValueError):
    """The output directory cannot be used; the message says why and what to do."""


#: What mjxrl writes into a run or sweep directory. ``--overwrite`` removes exactly these (nothing else
#: in the directory): an old run's checkpoints left beside a new run would win over the new run's in
#: ``--resume``, ``render``, ``--init-from`` and ``dataset generate --run``, and an old ``score.json``
#: would stand beside the new run's config until the new run ends.
RUN_FILES = (
    "config.json",
    "eval.csv",
    "train.csv",
    "run.json",
    "score.json",
    "sweep.json",
    "summary.csv",
    "summary.md",
)
RUN_DIRS = ("checkpoints", "tb", "programs")


#: Where ``prepare_out_dir(overwrite=True)`` moves the previous run's outputs: they are deleted once
#: the new run has proven itself (``finish_overwrite``: its first checkpoint, or an offline run's
#: end), and put back if it fails before that (``undo_overwrite``).
REPLACED_DIR = ".replaced-run"


def _existing_outputs(path: str) -> list[str]:
    return [f for f in RUN_FILES + RUN_DIRS if os.path.exists(os.path.join(path, f))]


def has_checkpoint(path: str) -> bool:
    """Whether the run (or sweep) directory ``path`` holds a complete checkpoint to resume from."""
    roots = [os.path.join(path, "checkpoints")]
    programs = os.path.join(path, "programs")
    if os.path.isdir(programs):
        roots += [os.path.join(programs, p, "checkpoints") for p in os.listdir(programs)]
    return any(
        os.path.isdir(r)
        and any(
            d.startswith("step_") and os.path.exists(os.path.join(r, d, "meta.json")) for d in os.listdir(r)
        )
        for r in roots
    )


def unfinished_note(path: str) -> str:
    """For a directory holding a run that stopped before its first checkpoint (no ``checkpoints/``,
    no ``score.json``, no ``summary.md``): ``"(FILES), which has no checkpoint ..."``, saying it
    cannot be resumed (and where a run it was replacing is kept); else ""."""
    existing = _existing_outputs(path)
    if not existing or has_checkpoint(path) or {"score.json", "summary.md"} & set(existing):
        return ""
    note = (
        f"({', '.join(existing)}) that has no checkpoint (it stopped before its first one), so it cannot "
        "be resumed"
    )
    replaced = os.path.join(path, REPLACED_DIR)
    if os.path.isdir(replaced):
        note += (
            f"; the run it was replacing is kept in {replaced} (--overwrite keeps it there until the new "
            "run's first checkpoint; move its files back into the directory to restore it)"
        )
    return note


def check_out_dir(path: str, overwrite: bool = False) -> str:
    """Refuse ``path`` if it holds a run and ``overwrite`` is off; changes nothing (call before any work)."""
    path = os.path.abspath(path)
    existing = _existing_outputs(path)
    if existing and not overwrite:
        note = unfinished_note(path) or f"({', '.join(existing)})"
        raise OutputDirError(
            f"--out {path} already holds a run {note}; choose another --out or pass --overwrite to replace it"
        )
    if os.path.exists(path) and not os.path.isdir(path):
        raise OutputDirError(f"--out {path} is a file, not a directory; choose a directory")
    return path


def make_temp_dir(parent: str, prefix: str) -> str:
    """A new, uniquely named directory in ``parent`` whose mode honours the umask (0777 & ~umask), as
    ``os.makedirs`` would make it; ``tempfile.mkdtemp`` forces 0700, which the checkpoint or dataset
    renamed from it would keep. (The compile cache is 0700 on purpose: it is not made here.)"""
    import secrets

    for _ in range(100):
        path = os.path.join(parent, prefix + secrets.token_hex(4))
        try:
            os.mkdir(path)  # mode 0o777, less the umask
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name {prefix}* in {parent}")


def prepare_out_dir(path: str, overwrite: bool = False) -> str:
    """Create ``path`` for a new run. One that holds results is refused, or with ``overwrite`` cleared
    of the previous run's outputs (``RUN_FILES``, ``RUN_DIRS``; other files stay): they are MOVED to
    ``path/.replaced-run`` and deleted only by ``finish_overwrite`` (once the new run has written its
    first checkpoint), or put back by ``undo_overwrite`` (it failed before). If ``.replaced-run``
    already exists (an earlier overwrite died before its first checkpoint), it is kept as it is, the
    run it holds being the last one that finished a checkpoint, and the outputs of that failed attempt
    (which has none) are deleted."""
    path = check_out_dir(path, overwrite)
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, ".write-test")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
        existing = _existing_outputs(path)
        replaced = os.path.join(path, REPLACED_DIR)
        if existing and overwrite:
            if os.path.isdir(replaced) and has_checkpoint(path):  # that overwrite had proven itself
                shutil.rmtree(replaced)
            if not os.path.isdir(replaced):
                os.makedirs(replaced)
                for name in existing:
                    os.replace(os.path.join(path, name), os.path.join(replaced, name))
        for name in _existing_outputs(path):  # an attempt that never checkpointed (see above)
            _remove(os.path.join(path, name))
    except OSError as e:
        raise OutputDirError(
            f"--out {path} is not writable ({e.strerror}); choose a writable directory"
        ) from None
    return path


def _remove(target: str) -> None:
    if os.path.isdir(target) and not os.path.islink(target):
        shutil.rmtree(target)
    else:
        os.remove(target)


def finish_overwrite(path: str) -> bool:
    """Delete the previous run that ``prepare_out_dir(overwrite=True)`` kept in ``path/.replaced-run``
    (call once the new run has written its first checkpoint). Returns whether there was one."""
    replaced = os.path.join(path, REPLACED_DIR)
    if not os.path.isdir(replaced):
        return False
    shutil.rmtree(replaced, ignore_errors=True)
    return True


def undo_overwrite(path: str) -> bool:
    """Put the previous run kept in ``path/.replaced-run`` back in place of the outputs of a new run
    that failed before its first checkpoint. Returns whether there was one to put back."""
    replaced = os.path.join(path, REPLACED_DIR)
    if not os.path.isdir(replaced):
        return False
    for name in _existing_outputs(path):
        _remove(os.path.join(path, name))
    for name in os.listdir(replaced):
        os.replace(os.path.join(replaced, name), os.path.join(path, name))
    os.rmdir(replaced)
    return True


class Layout(NamedTuple):
    """The columns of a run's eval.csv and train.csv beside each entry's labels (seed, sweep point ...).

    eval.csv: labels, ``at``, ``eval_stats``, wall_time_s; train.csv: labels, ``at``, the chunk
    summary's metrics (sorted), ``rate``, wall_time_s.
    """

    at: tuple[str, ...]  # where in the run a row is (online: env steps per seed)
    eval_stats: tuple[str, ...]  # statistics of an evaluation's returns/lengths, and its own columns
    rate: str  # train.csv's throughput column (over all entries)


#: ``mjxrl train`` and ``mjxrl sweep`` runs.
ONLINE_LAYOUT = Layout(("env_steps",), tuple(EVAL_COLUMNS[2:-1]), "env_steps_per_s")
#: ``mjxrl offline`` runs: no env steps and no critic to diagnose, the x axis in epochs (and updates).
OFFLINE_LAYOUT = Layout(("epoch", "updates"), tuple(EVAL_COLUMNS[2:7]), "updates_per_s")


class RunWriter:
    """Writes a run's files as rows arrive (flushed each time, so a killed run keeps its rows): online
    runs, sweeps and offline runs alike (``layout``)."""

    def __init__(
        self,
        out_dir: str,
        cfg: Config | None = None,
        tensorboard: bool = False,
        resume_at: int | None = None,
        labels: list[dict[str, Any]] | None = None,
        append: bool = False,
        *,
        config: dict[str, Any] | None = None,
        layout: Layout = ONLINE_LAYOUT,
        wandb: str = "",
        wandb_mode: str = "online",
    ):
        """``cfg``: the run's config (config.json; its seeds are the default labels); or ``config``, a
        JSON-able dict written instead (an offline run's).

        ``resume_at``: continue a run whose checkpoint is at that env step: rows written after it
        (by the killed process) are dropped, earlier rows are kept, new rows are appended.

        ``labels``: the leading columns of each vmapped entry's rows (default ``{"seed": s}`` per
        seed; a sweep adds its point index and swept values). ``append``: add rows to the files a
        previous writer of the same directory made (a sweep's next program). ``wandb``: a W&B project
        to log the rows to as well (``mjxrl.tracking``; ``wandb_mode`` online or offline)."""
        self.out_dir = out_dir
        self.start = time.time()
        self.layout = layout
        self.labels = labels or [{"seed": cfg.train.seed + i} for i in range(cfg.train.num_seeds)]
        self.label_cols = list(self.labels[0])
        self.eval_cols = [*self.label_cols, *layout.at, *layout.eval_stats, "wall_time_s"]
        if not append:
            with open(os.path.join(out_dir, "config.json"), "w") as f:
                f.write(
                    (to_json(cfg) if cfg is not None else json.dumps(config, indent=2, sort_keys=True)) + "\n"
                )
        eval_path = os.path.join(out_dir, "eval.csv")
        train_path = os.path.join(out_dir, "train.csv")
        self._train: TextIO | None = None
        self._train_csv: Any = None
        self._train_cols: list[str] = []
        if resume_at is None and not append:
            self._eval = open(eval_path, "w", newline="")
            self._eval_csv = csv.writer(self._eval)
            self._eval_csv.writerow(self.eval_cols)
        else:
            if resume_at is not None:
                _, wall = _truncate(eval_path, resume_at, layout.at[0])
                cols, train_wall = _truncate(train_path, resume_at, layout.at[0])
                self.start -= max(wall, train_wall)  # wall_time_s continues where the run stopped
            else:
                cols = _header(train_path)
            self._eval = open(eval_path, "a", newline="")
            self._eval_csv = csv.writer(self._eval)
            if cols:
                self._train_cols = cols
                self._train = open(train_path, "a", newline="")
                self._train_csv = csv.writer(self._train)
        self._tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                raise OutputDirError(
                    "train.tensorboard=true needs tensorboardX: pip install 'mjxrl[tensorboard]'"
                ) from None
            names = ["_".join(f"{k}{v}" for k, v in lab.items()) for lab in self.labels]
            self._tb = [SummaryWriter(os.path.join(out_dir, "tb", n)) for n in names]
        self._wandb = None
        if wandb:
            from .tracking import TrackingError, WandbTracker

            try:
                tracked = to_dict(cfg) if cfg is not None else config
                self._wandb = WandbTracker(
                    out_dir, wandb, tracked, self.labels, wandb_mode, resume=resume_at is not None
                )
            except TrackingError as e:
                raise OutputDirError(str(e)) from None

    def _at(self, at: Any) -> tuple:
        """``at`` (env steps, or a tuple with one value per ``layout.at`` column) as a tuple."""
        return tuple(at) if isinstance(at, (tuple, list)) else (at,)

    def train_row(self, at: Any, row: dict[str, np.ndarray], rate: float) -> None:
        """One train.csv row per entry from a chunk summary (arrays with a leading entry axis); ``at``:
        the run's env steps (online), or one value per ``layout.at`` column; ``rate``: throughput."""
        at = self._at(at)
        if self._train is None:
            self._train_cols = [
                *self.label_cols,
                *self.layout.at,
                *sorted(row),
                self.layout.rate,
                "wall_time_s",
            ]
            self._train = open(os.path.join(self.out_dir, "train.csv"), "w", newline="")
            self._train_csv = csv.writer(self._train)
            self._train_csv.writerow(self._train_cols)
        wall = time.time() - self.start
        metric_cols = self._train_cols[len(self.label_cols) + len(at) : -2]
        at_values = [_fmt(v) if isinstance(v, float) else v for v in at]
        nan = np.full(len(self.labels), np.nan)
        for i, label in enumerate(self.labels):
            values = [_fmt(np.asarray(row.get(k, nan))[i]) for k in metric_cols]
            self._train_csv.writerow([*label.values(), *at_values, *values, f"{rate:.1f}", f"{wall:.1f}"])
            if self._tb:
                for k in row:
                    v = float(np.asarray(row[k])[i])
                    if math.isfinite(v):
                        self._tb[i].add_scalar(f"train/{k}", v, at[-1])
        self._train.flush()
        if self._wandb:
            self._wandb.log_train(at[-1], row, rate, self.layout.rate)

    def eval_row(self, at: Any, result: dict[str, np.ndarray]) -> list[dict[str, float]]:
        """eval.csv rows (one per entry) from returns/lengths [S, E] (and the result's own
        ``layout.eval_stats`` columns, e.g. q_bias_mean [S]); returns them as dicts."""
        at = self._at(at)
        wall = time.time() - self.start
        rows = []
        for i, label in enumerate(self.labels):
            ret = np.asarray(result["returns"][i], np.float64)
            length = np.asarray(result["lengths"][i], np.float64)
            stats = {
                "return_mean": ret.mean(),
                "return_std": ret.std(),
                "return_min": ret.min(),
                "return_max": ret.max(),
                "length_mean": length.mean(),
            }
            r = {
                **label,
                **dict(zip(self.layout.at, at)),
                **{
                    k: stats[k] if k in stats else float(np.asarray(result[k])[i])
                    for k in self.layout.eval_stats
                },
                "wall_time_s": wall,
            }
            rows.append(r)
            self._eval_csv.writerow([_fmt(r[c]) if isinstance(r[c], float) else r[c] for c in self.eval_cols])
            if self._tb:
                for k in ("return_mean", "q_bias_mean", "q_bias_std"):
                    if k in r:
                        self._tb[i].add_scalar(f"eval/{k}", r[k], at[-1])
        self._eval.flush()
        if self._wandb:
            self._wandb.log_eval(at[-1], rows, self.layout.eval_stats)
        return rows

    def write_json(self, name: str, data: dict[str, Any]) -> None:
        """``out_dir/name``: ``data`` as indented JSON (an offline run's score.json)."""
        with open(os.path.join(self.out_dir, name), "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")

    def close(self) -> None:
        for f in (self._eval, self._train):
            if f:
                f.close()
        for w in self._tb or []:
            w.close()
        self._tb = None  # (closing twice is harmless)
        if self._wandb:
            self._wandb.close()
            self._wandb = None


def _header(path: str) -> list[str]:
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return next(csv.reader(f), [])


def _truncate(path: str, last_env_steps: int, column: str = "env_steps") -> tuple[list[str], float]:
    """Keep the header and the rows with ``column`` <= last_env_steps; (header, last wall_time_s)."""
    if not os.path.exists(path):
        return [], 0.0
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return [], 0.0
    header, body = rows[0], rows[1:]
    step_col, wall_col = header.index(column), header.index("wall_time_s")
    kept = [r for r in body if len(r) == len(header) and int(r[step_col]) <= last_env_steps]
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows([header, *kept])
    os.replace(tmp, path)
    return header, max((float(r[wall_col]) for r in kept), default=0.0)


def _fmt(v: Any) -> str:
    v = float(v)
    return "nan" if math.isnan(v) else f"{v:.6g}"


class Progress:
    """One status line per chunk on stderr: env steps, throughput, latest eval return, ETA."""

    def __init__(
        self,
        total_env_steps: int,
        num_seeds: int,
        stream: TextIO | None = None,
        quiet: bool = False,
        start_env_steps: int = 0,
    ):
        """``start_env_steps``: where a resumed run starts (the ETA uses this session's steps only)."""
        self.total = total_env_steps
        self.start_steps = int(start_env_steps)
        self.num_seeds = num_seeds
        self.stream = stream if stream is not None else sys.stderr
        self.quiet = quiet
        self.start = time.time()
        self.last_eval = ""
        self.last_means: np.ndarray | None = None  # the last evaluation's return_mean per seed
        self.env_steps = self.start_steps  # per seed, as of the last chunk
        self._newline_next = False
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def eval(self, rows: list[dict[str, float]]) -> None:
        if not rows:
            return
        means = np.array([r["return_mean"] for r in rows])
        self.last_means = means
        self.last_eval = f"eval return {means.mean():.1f} ± {means.std():.1f} (over seeds)"
        self._newline_next = True

    def chunk(self, env_steps: int, steps_per_second: float) -> None:
        self.env_steps = int(env_steps)
        self._line(env_steps, steps_per_second, force_newline=self._newline_next)
        self._newline_next = False

    def _line(self, env_steps: int, sps: float | None, force_newline: bool = False) -> None:
        if self.quiet:
            return
        elapsed = time.time() - self.start
        rate = (env_steps - self.start_steps) / elapsed if elapsed > 0 else 0.0
        eta = (self.total - env_steps) / rate if rate > 0 else float("nan")
        parts = [f"{env_steps:>10,}/{self.total:,} env steps per seed"]
        if sps is not None:
            parts.append(f"{sps:,.0f} env-steps/s (all {self.num_seeds} seeds)")
        if self.last_eval:
            parts.append(self.last_eval)
        parts.append(f"elapsed {hms(elapsed)} ETA {hms(eta)}")
        text = " | ".join(parts)
        end = "\n" if (force_newline or not self.tty) else "\r"
        self.stream.write(("\r" if self.tty else "") + text + end)
        self.stream.flush()

    def finish(self) -> None:
        if self.tty and not self.quiet:
            self.stream.write("\n")

    def summary(self, out: str) -> str:
        """The one line ``mjxrl train`` ends with: final return (mean ± std over seeds of the last
        evaluation), this session's wall time and env-steps/s (all seeds, compile included), the run
        directory and the command that plots it."""
        import shlex

        elapsed = time.time() - self.start
        steps = (self.env_steps - self.start_steps) * self.num_seeds
        rate = steps / elapsed if elapsed > 0 else 0.0
        if self.last_means is not None:
            ret = f"final eval return {self.last_means.mean():.1f} ± {self.last_means.std():.1f}"
        else:
            ret = "no evaluation"
        return (
            f"mjxrl: done: {ret} (over {self.num_seeds} seed(s)) at {self.env_steps:,} env steps per "
            f"seed | wall {hms(elapsed)} | {rate:,.0f} env-steps/s (all seeds, compile included) | "
            f"{out} | look at it: mjxrl plot {shlex.quote(out)}"
        )


def hms(seconds: float) -> str:
    """``seconds`` as ``H:MM:SS`` ("?" if not finite), for progress lines."""
    if not math.isfinite(seconds):
        return "?"
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


#: Keys of the run metadata whose change between sessions of one run is worth a warning (results of a
#: resumed run are exact only on the same backend, versions and device).
_COMPARED = (
    "jax",
    "jaxlib",
    "mujoco",
    "mujoco_mjx",
    "mjxrl",
    "backend",
    "device",
    "device_count",
    "faithful_contacts",  # a run from before issue 31 resumes with C's plane-capsule frame (envs/contacts.py)
)


def run_metadata() -> dict[str, Any]:
    """Versions, device, core count and source commit of this process (written beside each run)."""
    import importlib.metadata
    import platform
    import subprocess

    import jax

    def version(dist: str) -> str | None:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return None

    commit = None
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        res = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        commit = res.stdout.strip() or None if res.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    dev = jax.devices()[0]
    dists = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax")
    meta: dict[str, Any] = {d.replace("-", "_"): version(d) for d in dists}
    meta.update(
        mjxrl=version("mjxrl"),
        flax=version("flax"),
        optax=version("optax"),
        python=platform.python_version(),
        backend=jax.default_backend(),
        device=getattr(dev, "device_kind", str(dev)),
        device_count=jax.device_count(),
        cpu_cores=os.cpu_count(),
        host=platform.node(),
        commit=commit,
        started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    )
    return meta


def record_session(out_dir: str, env_steps: int, extra: dict[str, Any] | None = None) -> list[str]:
    """Append this process's metadata to ``out_dir/run.json`` (one entry per session of the run).

    Returns warnings for every compared key (versions, backend, device) that differs from the run's
    previous session: a resumed run is bit-exact only where they agree.
    """
    path = os.path.join(out_dir, "run.json")
    sessions: list[dict[str, Any]] = []
    if os.path.exists(path):
        try:
            with open(path) as f:
                sessions = json.load(f).get("sessions", [])
        except (OSError, ValueError, AttributeError):
            sessions = []
    current = {**run_metadata(), "start_env_steps": env_steps, **(extra or {})}
    warnings = []
    if sessions:
        prev = sessions[-1]
        for k in _COMPARED:
            if prev.get(k) != current.get(k):
                warnings.append(f"{k} was {prev.get(k)} and is now {current.get(k)}")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump({"sessions": [*sessions, current]}, f, indent=1)
    os.replace(tmp, path)
    return warnings
