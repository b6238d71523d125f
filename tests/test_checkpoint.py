"""Checkpoint / resume: a run killed with SIGKILL and resumed writes exactly the uninterrupted run's rows."""

import csv
import os
import signal
import subprocess
import sys
import time

from mjxrl.cli import main

ARGS = ["--env", "point", "--algo", "sop", "--steps", "2000", "--seeds", "2"]
ARGS += ["--set", "train.checkpoint_interval=500", "--set", "algo.hidden_sizes=[16,16]", "--quiet"]
TIMING = {"wall_time_s", "env_steps_per_s"}


def _rows(path):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def _cli(*argv):
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
    env["JAX_PLATFORMS"] = "cpu"
    return [sys.executable, "-m", "mjxrl", *argv], env


def test_sigkill_then_resume_matches_uninterrupted_run(tmp_path):
    full, killed = tmp_path / "full", tmp_path / "killed"
    cmd, env = _cli("train", *ARGS, "--out", str(full))
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=600)

    cmd, env = _cli("train", *ARGS, "--out", str(killed))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    target = killed / "checkpoints" / "step_000000001000" / "meta.json"
    deadline = time.time() + 300
    while not target.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert target.exists(), "the run never reached its second checkpoint"
    # The kill left a run with fewer rows than the full one (it may be a few rows past the checkpoint).
    assert len(_rows(killed / "eval.csv")) < len(_rows(full / "eval.csv"))

    cmd, env = _cli("train", "--resume", str(killed), "--quiet")
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=600)
    assert _rows(killed / "eval.csv") == _rows(full / "eval.csv")  # no duplicated or missing rows
    assert _rows(killed / "train.csv") == _rows(full / "train.csv")


def test_resume_errors_exit_2(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "--resume", str(empty)]) == 2
    assert "no complete checkpoint" in capsys.readouterr().err

    run = tmp_path / "run"
    tiny = ["--env", "point", "--steps", "1000", "--set", "algo.hidden_sizes=[16]", "--quiet"]
    assert main(["train", *tiny, "--out", str(run)]) == 0
    assert main(["train", "--resume", str(run), "--set", "algo.gamma=0.9"]) == 2
    assert "cannot change algo.gamma" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--env", "hopper"]) == 2
    assert "with its own config: leave out --env" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--overwrite"]) == 2  # would be silently ignored
    err = capsys.readouterr().err
    assert "leave out --overwrite" in err and "train.checkpoint_interval" in err, err
    # A corrupt checkpoint is named; the run's files are untouched.
    (ckpt,) = (run / "checkpoints").iterdir()
    (ckpt / "state.npz").write_bytes(b"not a zip")
    before = (run / "eval.csv").read_text()
    assert main(["train", "--resume", str(run), "--steps", "2000"]) == 2
    assert "state.npz is missing or corrupt" in capsys.readouterr().err
    assert (run / "eval.csv").read_text() == before
