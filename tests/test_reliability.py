"""Reliability: stop on signal, NaN-safe physics, non-finite learners, warm starts, run metadata.

The bad-input table of docs/reliability.md points at the tests that check each row (here and in
test_cli.py / test_checkpoint.py / test_config.py).
"""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import checkpoint, config
from mjxrl import trainer as train
from mjxrl.cli import main

# The same tiny run as test_checkpoint.py (its compiled programs are in the shared compile cache).
ARGS = ["--env", "point", "--algo", "sop", "--seeds", "2", "--set", "algo.hidden_sizes=[16,16]", "--quiet"]


def _cli(*argv):
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
    env["JAX_PLATFORMS"] = "cpu"
    return [sys.executable, "-m", "mjxrl", *argv], env


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_stop_handler_asks_once_then_aborts():
    from mjxrl.session import StopOnSignal

    before = signal.getsignal(signal.SIGINT)
    with StopOnSignal() as stop:
        assert not stop.requested()
        os.kill(os.getpid(), signal.SIGINT)  # first Ctrl-C: a request, no exception
        time.sleep(0.01)
        assert stop.requested() and stop.signum == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):  # second: abort now
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
    assert signal.getsignal(signal.SIGINT) is before  # handlers restored


def test_sigterm_checkpoints_at_chunk_boundary_then_exits(tmp_path):
    sig = signal.SIGTERM
    out = tmp_path / "run"
    cmd, env = _cli(
        "train", *ARGS, "--steps", "400000", "--set", "train.checkpoint_interval=0", "--out", str(out)
    )
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        if (out / "train.csv").exists() and len((out / "train.csv").read_text().splitlines()) >= 5:
            break
        time.sleep(0.05)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 128 + sig, stderr
    assert f"mjxrl train --resume {out}" in stderr
    path = checkpoint.latest(str(out))
    assert path is not None, "no checkpoint written on the signal"
    steps = checkpoint.read_meta(path)["env_steps"]
    assert steps < 400_000  # it stopped early ...
    assert steps == max(int(r["env_steps"]) for r in _rows(out / "train.csv"))  # ... at a chunk boundary
    # and the stopped run continues from there.
    cmd, env = _cli("train", "--resume", str(out), "--steps", str(steps + 1000), "--quiet")
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=300)
    assert checkpoint.read_meta(checkpoint.latest(str(out)))["env_steps"] == steps + 1000


def _finite_rows(bstate) -> bool:
    """Every stored (valid) row of every seed's buffer is finite."""
    size = np.asarray(bstate.size)
    for leaf in jax.tree.leaves(bstate.data):
        leaf = np.asarray(leaf)
        for s in range(leaf.shape[0]):
            if not np.all(np.isfinite(leaf[s, : size[s]])):
                return False
    return True


def test_nonfinite_physics_is_reset_counted_and_never_stored():
    cfg = config.resolve(
        "point",
        "sac",
        sets=[
            "env.task.nan_above=0.8",  # blows up whenever |x| > 0.8: often under exploration
            "train.num_seeds=2",
            "train.num_env_steps=2000",
            "train.eval_interval=1000",
            "train.eval_episodes=2",
            "algo.hidden_sizes=[16,16]",
            "algo.warmup_steps=500",
            "algo.update_after=500",
        ],
    )
    rows = []
    state, _ = train.run(cfg, on_chunk=lambda steps, row, sps: rows.append(row))
    resets = sum(np.asarray(r["nonfinite_resets"]) for r in rows)
    assert np.all(resets > 0), resets  # the guard fired in every seed ...
    assert _finite_rows(state.buffer)  # ... its transitions never entered the buffer ...
    assert np.all(np.asarray(state.buffer.size) == 2000 - resets)  # (exactly those were skipped)
    for r in rows[1:]:  # ... so no loss ever saw them
        assert np.all(np.isfinite(r["critic_loss"])) and np.all(np.isfinite(r["actor_loss"]))
        assert np.all(r["learner_finite"] == 1)


def test_nonfinite_learner_stops_the_run_before_saving_it():
    cfg = config.resolve(
        "point", "sac", sets=["train.num_seeds=2", "train.num_env_steps=3000", "algo.hidden_sizes=[16]"]
    )
    prog = train.compile_program(cfg)
    state = prog.init(train.seed_keys(cfg))
    # Poison seed 1's critic: its first update makes every loss and parameter NaN.
    params = state.learner.critic
    poisoned = jax.tree.map(lambda x: x.at[1].set(jnp.nan), params)
    state = state._replace(learner=state.learner._replace(critic=poisoned))
    chunks, saved = [], []
    with pytest.raises(train.NonFiniteError, match=r"learner of seed 1 became non-finite .* critic_loss=nan"):
        train.run(
            cfg,
            program=prog,
            start=(state, 0),
            on_chunk=lambda steps, row, sps: chunks.append(row),
            on_checkpoint=lambda *a: saved.append(a),
        )
    assert len(chunks) == 1 and list(chunks[0]["learner_finite"]) == [1.0, 0.0]
    assert saved == []  # the bad state was never checkpointed


def test_diverging_run_exits_3_and_keeps_last_good_checkpoint(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--env", "point", "--algo", "sac", "--steps", "3000", "--quiet", "--out", str(out)]
    argv += ["--set", "algo.hidden_sizes=[16]", "--set", "train.checkpoint_interval=1000"]
    argv += ["--set", "algo.update_after=1500", "--set", "algo.warmup_steps=1000"]
    argv += ["--set", "algo.critic_lr=1e36"]  # diverges at its first updates (chunk 2)
    assert main(argv) == 3
    err = capsys.readouterr().err
    assert "became non-finite" in err and "last good checkpoint" in err, err
    path = checkpoint.latest(str(out))
    assert checkpoint.read_meta(path)["env_steps"] == 1000
    with np.load(os.path.join(path, "state.npz")) as data:
        assert all(np.all(np.isfinite(data[k])) for k in data.files if data[k].dtype.kind == "f")
    # Chunks of 500 steps (configs/env/point.toml): the failing chunk's row is logged for diagnosis.
    assert [r["env_steps"] for r in _rows(out / "train.csv")] == ["500", "1000", "1500", "2000"]


def test_init_from_warm_starts_the_learner(tmp_path, capsys):
    src, dst = tmp_path / "src", tmp_path / "dst"
    tiny = [
        "--env",
        "point",
        "--algo",
        "sac",
        "--steps",
        "1000",
        "--quiet",
        "--set",
        "algo.hidden_sizes=[16]",
    ]
    assert main(["train", *tiny, "--out", str(src)]) == 0
    cfg = config.resolve("point", "sac", sets=["algo.hidden_sizes=[16]", "train.num_seeds=3"])
    prog = train.compile_program(cfg)
    from mjxrl.session import warm_start

    state, path = warm_start(prog, cfg, str(src))
    with np.load(os.path.join(path, "state.npz")) as data:
        saved = checkpoint.read_meta(path)["paths"]
        actor_leaf = saved.index(next(p for p in saved if p.startswith(".learner.actor")))
        expected = data[f"arr_{actor_leaf}"]
    got = jax.tree.leaves(state.learner.actor)[0]
    np.testing.assert_array_equal(np.asarray(got), np.broadcast_to(expected, got.shape))  # 1 seed -> 3
    assert int(np.asarray(state.env_steps).max()) == 0 and int(np.asarray(state.buffer.size).max()) == 0

    assert main(["train", *tiny, "--init-from", str(src), "--out", str(dst)]) == 0
    sessions = json.loads((dst / "run.json").read_text())["sessions"]
    assert sessions[0]["init_from"].startswith(str(src))
    # Another network is refused with the reason; nothing is created for the refused run.
    bad = tmp_path / "bad"
    argv = ["train", "--env", "point", "--algo", "sac", "--steps", "1000", "--set", "algo.hidden_sizes=[32]"]
    assert main([*argv, "--init-from", str(src), "--out", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"--init-from {src}" in err and "this config needs float32[2, 32]" not in err, err
    assert "per seed, this config needs" in err, err
    assert not (bad / "eval.csv").exists()


def test_run_metadata_is_recorded_per_session(tmp_path):
    out = tmp_path / "run"
    tiny = ["--env", "point", "--steps", "1000", "--quiet", "--set", "algo.hidden_sizes=[16]"]
    assert main(["train", *tiny, "--out", str(out)]) == 0
    assert main(["train", "--resume", str(out), "--steps", "2000", "--quiet"]) == 0
    sessions = json.loads((out / "run.json").read_text())["sessions"]
    assert [s["start_env_steps"] for s in sessions] == [0, 1000]
    for key in ("jax", "mujoco", "mujoco_mjx", "device", "cpu_cores", "backend"):
        assert sessions[0][key] == sessions[1][key] and sessions[0][key] is not None, key


def test_foreign_checkpoint_and_structural_resume_exit_2(tmp_path, capsys):
    foreign = tmp_path / "foreign" / "checkpoints" / "step_000000001000"
    foreign.mkdir(parents=True)
    (foreign / "meta.json").write_text(json.dumps({"format": 99, "note": "someone else's"}))
    assert main(["train", "--resume", str(tmp_path / "foreign")]) == 2
    assert "is not an mjxrl checkpoint" in capsys.readouterr().err

    run = tmp_path / "run"
    tiny = ["--env", "point", "--steps", "1000", "--quiet", "--set", "algo.hidden_sizes=[16]"]
    assert main(["train", *tiny, "--out", str(run)]) == 0
    before = {f: (run / f).read_text() for f in ("eval.csv", "train.csv", "config.json")}
    assert main(["train", "--resume", str(run), "--set", "algo.hidden_sizes=[32]"]) == 2
    assert "cannot change algo.hidden_sizes" in capsys.readouterr().err
    assert {f: (run / f).read_text() for f in before} == before  # nothing written is lost
