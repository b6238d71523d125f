"""Sessions of ``mjxrl train`` and ``mjxrl sweep``: everything a command does around the host loop.

A session prepares the run directory, restores or warm-starts the state, connects the writers,
progress line and checkpoints to the host loop (``trainer.run`` -> ``mjxrl.loop.run``), stops at a chunk
boundary on SIGINT/SIGTERM (``StopOnSignal``), and cleans up after a failure. The CLI (``mjxrl.cli``)
only parses and validates its flags, calls ``train`` or ``plan_sweep`` + ``sweep`` here, and turns the
returned ``Outcome`` into its exit code.

- resume: ``resume_config`` (what ``--resume RUN_DIR`` continues: ``Resume``), ``restore_intact``
  (the newest checkpoint that restores), ``edited_note``, ``finished_message``;
- warm start: ``warm_start`` (``--init-from``);
- a new run that failed before its first checkpoint: ``before_first_checkpoint``.

Messages go to stderr, as the CLI prints them.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

#: Fields a resumed run may change: they do not alter what the run has computed so far.
RESUMABLE_FIELDS = {
    "train.num_env_steps",
    "train.checkpoint_interval",
    "train.tensorboard",
    "train.devices",
    "train.wandb",
    "train.wandb_mode",
    "train.video_interval",
}


class Outcome(NamedTuple):
    """How a session ended."""

    out: str  # the run (or sweep) directory
    signum: int | None = None  # stopped by this signal at a checkpoint (continue with --resume)
    unsafe: bool = False  # stopped by an ``UnsafeStateError`` (reported; earlier checkpoints kept)
    state: Any = None  # ``train``: the final TrainState (leading axis = seed); None if nothing ran
    evals: list | None = None  # ``train``: this session's evaluations (``trainer.run``'s rows)
    error: BaseException | None = None  # the ``UnsafeStateError`` of an unsafe stop


class Resume:
    """What ``--resume RUN_DIR`` continues: the config, the checkpoints to try (newest readable first;
    older ones are the fall-backs past a damaged one), the newest's meta, and notes to print."""

    def __init__(self, run_dir, cfg, candidates, meta, damaged, edited):
        self.run_dir = run_dir  # as the user gave it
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
    from .config import without_other_learners_defaults

    on_disk = without_other_learners_defaults(on_disk)  # (an earlier version's union of learners)
    plain = lambda x: _flat_config(json.loads(json.dumps(x, default=str)))
    disk, ckpt, now = plain(on_disk), plain(saved), plain(used)
    # (a field missing from the file was added to mjxrl after the run was written: not an edit)
    keys = sorted(set(disk))
    return [
        (k, disk.get(k), now.get(k)) for k in keys if disk.get(k) != ckpt.get(k) and disk.get(k) != now.get(k)
    ]


def resume_config(run_dir: str, sets: Sequence[str] = ()) -> Resume:
    """What ``--resume run_dir`` continues, with the ``--set`` items ``sets`` (``--steps`` as
    ``train.num_env_steps=N``) on top of its checkpoint's config; ConfigError on any mismatch."""
    from . import checkpoint
    from .config import ConfigError, merge, parse_set, resolve, to_dict
    from .logging import unfinished_note

    candidates = checkpoint.complete(run_dir)
    if not candidates:
        note = unfinished_note(os.path.abspath(run_dir))
        note = (
            f": it holds a run {note}; run the same `mjxrl train` command again with --overwrite to "
            "start it afresh"
            if note
            else ""
        )
        raise ConfigError(f"--resume {run_dir}: no complete checkpoint in {run_dir}/checkpoints{note}")
    damaged, meta = [], None
    for path in candidates:  # the newest checkpoint whose meta.json reads
        try:
            meta = checkpoint.read_meta(path)
            break
        except checkpoint.DamagedCheckpointError as e:
            damaged.append((path, e))
        except checkpoint.CheckpointError as e:
            raise ConfigError(f"--resume {run_dir}: {e}") from None
    if meta is None:
        raise ConfigError(
            f"--resume {run_dir}: every checkpoint is damaged ({'; '.join(str(e) for _, e in damaged)})"
        )
    try:
        saved = resolve(extra=meta["config"])
    except (ConfigError, KeyError) as e:
        raise ConfigError(f"--resume {run_dir}: checkpoint {candidates[len(damaged)]}: {e}") from None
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
            f"--resume {run_dir}: cannot change {', '.join(bad)} of a checkpointed run; "
            f"a resume may change only {', '.join(sorted(RESUMABLE_FIELDS))}"
        )
    if cfg.train.num_env_steps < meta["env_steps"]:
        raise ConfigError(
            f"--resume: train.num_env_steps={cfg.train.num_env_steps} is below the checkpoint's "
            f"{meta['env_steps']}"
        )
    edited = _edited_fields(run_dir, to_dict(saved), to_dict(cfg))
    return Resume(run_dir, cfg, candidates[len(damaged) :], meta, damaged, edited)


def edited_note(run_dir: str, edited: list[tuple[str, Any, Any]]) -> str:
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


class StopOnSignal:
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


def warm_start(program, cfg, source: str):
    """Initial state of a new run whose learner comes from ``source``'s newest checkpoint; returns
    (state, that checkpoint's folder)."""
    import jax

    from . import checkpoint
    from .config import ConfigError
    from .trainer import seed_keys

    path = checkpoint.latest(source)
    if path is None:
        raise ConfigError(f"--init-from {source}: no complete checkpoint in {source}/checkpoints")
    state = program.init(seed_keys(cfg))
    try:
        learner = checkpoint.restore_part(path, jax.eval_shape(lambda: state.learner), ".learner")
    except checkpoint.CheckpointError as e:
        raise ConfigError(f"--init-from {source}: {e}") from None
    return state._replace(learner=learner), path


class NullWriter:
    """The run writer of the non-writing processes of a multi-host run."""

    def train_row(self, *args: Any) -> None:
        pass

    def eval_row(self, env_steps: int, result: dict) -> list[dict[str, float]]:
        return []

    def close(self) -> None:
        pass


def restore_intact(res: Resume, template):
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
            raise ConfigError(f"--resume {res.run_dir}: {e}") from None
        for bad, e in damaged:
            kept = checkpoint.set_aside(bad)
            print(
                f"mjxrl: warning: {e}; resuming from the newest intact checkpoint, {path} "
                f"({int(meta['env_steps']):,} env steps per seed); the damaged one is kept as {kept}",
                file=sys.stderr,
            )
        return state, meta, path
    raise ConfigError(
        f"--resume {res.run_dir}: no intact checkpoint ({'; '.join(str(e) for _, e in damaged)}); the "
        "run's files are untouched"
    )


def finished_message(out: str, cfg, meta) -> str:
    """What a ``--resume`` of a finished run says (it changes nothing)."""
    steps, log = int(meta["env_steps"]), cfg.train.log_interval
    return (
        f"mjxrl train: {out} is finished: its checkpoint is at {steps:,} env steps per seed, its "
        f"train.num_env_steps; nothing to do (nothing was changed). To train it further: mjxrl train "
        f"--resume {out} --steps N with N > {steps:,}, a multiple of train.log_interval={log:,} "
        f"(e.g. --steps {2 * steps})"
    )


def before_first_checkpoint(out: str, overwrite: bool) -> str:
    """Clean-up of a NEW run that failed before its first checkpoint: with ``overwrite``, the run it
    was replacing is put back; otherwise its files are kept (for the error's diagnosis) and the
    returned note says the directory cannot be resumed, only overwritten."""
    from .logging import undo_overwrite

    if overwrite and undo_overwrite(out):
        return f"no checkpoint had been written, so the run {out} held before --overwrite is back in place"
    return (
        f"no checkpoint had been written, so {out} cannot be resumed; once the cause is fixed, run the "
        "same command again with --overwrite (it replaces these files)"
    )


def train(
    cfg,
    out: str | None = None,
    *,
    resume: Resume | None = None,
    init_from: str | None = None,
    overwrite: bool = False,
    quiet: bool = False,
    callbacks: Sequence[Any] = (),
) -> Outcome:
    """One session of ``mjxrl train``: a new run of ``cfg`` into ``out`` (default
    ``runs/ENV-ALGO-TIMESTAMP``; warm-started from ``init_from``'s learner), or the continuation of
    ``resume`` (``resume_config``; ``cfg`` is its config). Refuses an occupied ``out`` before compiling;
    checkpoints every ``train.checkpoint_interval``, at the end and on SIGINT/SIGTERM. ``callbacks``:
    objects with ``on_chunk(env_steps, row, steps_per_s)`` and/or ``on_eval(env_steps, result)``
    (``mjxrl.api``), called after the run's own writers."""
    from . import checkpoint
    from .config import short_run_warnings
    from .distributed import is_main
    from .logging import Progress, RunWriter, check_out_dir, finish_overwrite, prepare_out_dir, record_session
    from .loop import UnsafeStateError
    from .sweep import check_fits
    from .trainer import build, compile_program, entry_mesh, run, seed_keys

    start, resume_at, init_path = None, None, None
    if cfg.train.wandb and is_main():
        from .config import ConfigError
        from .tracking import TrackingError, require_wandb

        try:
            require_wandb(cfg.train.wandb)
        except TrackingError as e:
            raise ConfigError(str(e)) from None
    if resume is not None:
        out = os.path.abspath(resume.run_dir)
        if resume.finished:  # nothing to run: no compile, no new session in run.json
            if resume.edited:
                print(f"mjxrl: warning: {edited_note(out, resume.edited)}", file=sys.stderr)
            print(finished_message(out, cfg, resume.meta), file=sys.stderr)
            return Outcome(out)
    else:
        out = out or os.path.join(
            "runs", f"{cfg.env.name.replace(':', '-')}-{cfg.algo.name}-{time.strftime('%Y%m%d-%H%M%S')}"
        )
        if is_main():
            check_out_dir(out, overwrite=overwrite)  # refuse before compiling or warm-starting
    components = build(cfg)
    mesh = entry_mesh(cfg.train.num_seeds, cfg.train.devices)
    check_fits(cfg, devices=1 if mesh is None else mesh.devices.size, components=components)
    if is_main():
        for w in short_run_warnings(cfg) if resume is None else []:
            print(f"mjxrl: warning: {w}", file=sys.stderr)
        if resume is not None and resume.edited:
            print(f"mjxrl: warning: {edited_note(out, resume.edited)}", file=sys.stderr)
    program = compile_program(cfg, components=components)
    if resume is not None:
        import jax

        template = jax.eval_shape(program.init, seed_keys(cfg))
        state, meta, _ = restore_intact(resume, template)
        start = (state, int(meta["chunk"]))
        resume_at = int(meta["env_steps"])
    else:
        if init_from:
            state, init_path = warm_start(program, cfg, init_from)
            start = (state, 0)
        if is_main():
            out = prepare_out_dir(out, overwrite=overwrite)
    fresh = is_main() and resume is None  # a failure before its first checkpoint is cleaned up
    saved = {"env_steps": None}
    writer: Any = NullWriter()
    try:
        if is_main():
            writer = RunWriter(
                out,
                cfg,
                tensorboard=cfg.train.tensorboard,
                resume_at=resume_at,
                wandb=cfg.train.wandb,
                wandb_mode=cfg.train.wandb_mode,
            )
            env = program.components.env
            # C MuJoCo's plane-capsule contact frame (envs/contacts.py; impl=c is C MuJoCo itself)
            faithful = env.physics.faithful_contacts or env.impl == "c"
            extra = {"physics_impl": env.impl, "faithful_contacts": faithful}
            if init_path:
                extra["init_from"] = os.path.abspath(init_path)
            warnings = record_session(out, resume_at or 0, extra)
        else:  # another host of a multi-host run: computes its entries, process 0 writes the files
            warnings, quiet = [], True
        progress = Progress(
            cfg.train.num_env_steps, cfg.train.num_seeds, quiet=quiet, start_env_steps=resume_at or 0
        )
        for w in warnings:
            print(
                f"mjxrl: warning: since the last session of this run, {w}; the resumed run may not "
                "repeat the uninterrupted one bit for bit",
                file=sys.stderr,
            )
        if not quiet:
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
            for cb in callbacks:
                if hasattr(cb, "on_chunk"):
                    cb.on_chunk(env_steps, row, sps)

        def on_eval(env_steps, result):
            progress.eval(writer.eval_row(env_steps, result))
            for cb in callbacks:
                if hasattr(cb, "on_eval"):
                    cb.on_eval(env_steps, result)

        def on_checkpoint(state, chunks_done, env_steps):
            checkpoint.save(out, state, cfg, chunks_done, env_steps)
            if saved["env_steps"] is None and fresh and overwrite:
                finish_overwrite(out)  # the new run has proven itself: the replaced one goes now
            saved["env_steps"] = env_steps

        videos = None
        if cfg.train.video_interval and is_main():
            from .videos import TrainingVideos

            videos = TrainingVideos(cfg, out, program.components)
        stopper = StopOnSignal()
        try:
            with stopper:
                final, evals = run(
                    cfg,
                    on_chunk=on_chunk,
                    on_eval=on_eval,
                    program=program,
                    on_checkpoint=on_checkpoint,
                    start=start,
                    should_stop=stopper.requested,
                    on_state=videos if videos is not None and videos.enabled else None,
                )
        finally:
            progress.finish()
    except UnsafeStateError as e:
        writer.close()
        if fresh and saved["env_steps"] is None:
            kept = before_first_checkpoint(out, overwrite)
        else:
            last = checkpoint.latest(out)
            kept = f"the last good checkpoint is {last}; files written so far are kept"
        print(f"\nmjxrl train: error: {e} {kept}", file=sys.stderr)
        return Outcome(out, unsafe=True, error=e)
    except BaseException:
        writer.close()
        if fresh and saved["env_steps"] is None:
            print(f"mjxrl train: {before_first_checkpoint(out, overwrite)}", file=sys.stderr)
        raise
    finally:
        writer.close()
    if stopper.signum is not None:
        print(
            f"mjxrl: stopped by signal {stopper.signum} after {saved['env_steps']:,} env steps per seed; "
            f"continue with: mjxrl train --resume {out}",
            file=sys.stderr,
        )
        return Outcome(out, signum=stopper.signum, state=final, evals=evals)
    if is_main():
        print(progress.summary(out), file=sys.stderr)
    return Outcome(out, state=final, evals=evals)


def plan_sweep(
    env: str,
    algo: str | None,
    grid: dict[str, list[Any]],
    seeds: int,
    files: Sequence[str] = (),
    sets: Sequence[str] = (),
    memory_fraction: float = 0.8,
    resume_out: str | None = None,
):
    """The sweep's ``Plan`` and, to continue the sweep in ``resume_out``, each program's
    ``ProgramStatus`` (else None). A resume is checked against that sweep before anything in it is
    written, and keeps the split of the points into programs that it ran with."""
    from .sweep import check_resume, plan, resume_status

    p = plan(env, algo, grid, seeds, files, sets, memory_fraction=memory_fraction)
    if resume_out is None:
        return p, None
    out = os.path.abspath(resume_out)
    partition = check_resume(out, p)
    if partition != [q.points for q in p.programs]:  # keep the split the sweep ran with
        p = plan(env, algo, grid, seeds, files, sets, memory_fraction=memory_fraction, partition=partition)
    return p, resume_status(out, p)


def sweep(
    p,
    out: str | None = None,
    *,
    status: list | None = None,
    overwrite: bool = False,
    quiet: bool = False,
    early_at: int | None = None,
    resume_command: Callable[[str], str] = lambda out: f"mjxrl sweep ... --out {out} --resume",
) -> Outcome:
    """One session of ``mjxrl sweep``: run the plan ``p`` into ``out`` (default
    ``runs/sweep-ENV-ALGO-TIMESTAMP``), or continue the sweep there (``status`` from ``plan_sweep``).
    A signal checkpoints the running program; ``resume_command(out)`` is the command line the stop
    message offers to continue it."""
    from .config import short_run_warnings
    from .logging import (
        Progress,
        finish_overwrite,
        has_checkpoint,
        prepare_out_dir,
        record_session,
        undo_overwrite,
    )
    from .loop import UnsafeStateError
    from .sweep import describe_plan, run_sweep

    cfg0 = p.configs[0]
    seeds = cfg0.train.num_seeds
    info = describe_plan(p)
    if status is None:
        for w in dict.fromkeys(w for c in p.configs for w in short_run_warnings(c)):
            print(f"mjxrl: warning: {w}", file=sys.stderr)
        out = out or os.path.join(
            "runs",
            f"sweep-{cfg0.env.name.replace(':', '-')}-{cfg0.algo.name}-{time.strftime('%Y%m%d-%H%M%S')}",
        )
        out = prepare_out_dir(out, overwrite=overwrite)
    else:
        out = os.path.abspath(out)
    extra: dict[str, Any] = {"sweep": {k: info[k] for k in ("grid", "vmapped_keys", "structural_keys")}}
    if status is not None:
        extra["resumed"] = [{"program": n, "env_steps": s.env_steps} for n, s in enumerate(status)]
    warnings = record_session(out, 0, extra)
    log = (lambda msg: None) if quiet else (lambda msg: print(f"mjxrl: {msg}", file=sys.stderr))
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
            prog.cfg.train.num_env_steps, len(prog.points) * seeds, quiet=quiet, start_env_steps=at
        )

    replacing = {"on": bool(overwrite)}  # --overwrite: the old sweep stays until a checkpoint

    def on_chunk(steps, row, sps):
        progress["p"].chunk(steps, sps)
        if replacing["on"] and has_checkpoint(out):
            finish_overwrite(out)
            replacing["on"] = False

    stopper = StopOnSignal()
    try:
        with stopper:
            rows = run_sweep(
                p,
                out,
                on_program=on_program,
                on_chunk=on_chunk,
                on_eval=lambda steps, rows: progress["p"].eval(rows),
                on_program_end=lambda n: progress["p"].finish(),
                early_at=early_at,
                resume=status is not None,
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
        return Outcome(out, unsafe=True)
    if replacing["on"]:  # stopped by a signal right after its first checkpoint, or before any
        if rows is not None or has_checkpoint(out):
            finish_overwrite(out)
        else:
            undo_overwrite(out)
    if rows is None:
        signum = stopper.signum or 0
        print(
            f"mjxrl: stopped by signal {signum}; the running program checkpointed at the end of its chunk; "
            f"continue with: {resume_command(out)}",
            file=sys.stderr,
        )
        return Outcome(out, signum=signum)
    if not quiet and rows:
        with open(os.path.join(out, "summary.md")) as f:
            print(f.read(), file=sys.stderr, end="")
    return Outcome(out)
