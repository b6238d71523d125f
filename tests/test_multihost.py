"""Two processes joined by jax.distributed (CPU, gloo) run one `mjxrl train` whose seeds are split
between them: the run directory equals a single-process run's, and it resumes across processes."""

import csv
import os
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest

from mjxrl.config import resolve
from mjxrl.trainer import run

_DEFAULT_CACHE = os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
CACHE = os.path.abspath(os.environ.get("MJXRL_TEST_JAX_CACHE", _DEFAULT_CACHE))
SETS = ["algo.hidden_sizes=[16,16]", "train.eval_episodes=2", "train.checkpoint_interval=500"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _launch(args: list[str]) -> None:
    """The same command in 2 processes (1 CPU device each), as the launch recipe in docs/scaling.md."""
    port, procs = _port(), []
    for pid in range(2):
        env = dict(os.environ, JAX_PLATFORMS="cpu", MJXRL_COORDINATOR=f"localhost:{port}")
        env.update(MJXRL_NUM_PROCESSES="2", MJXRL_PROCESS_ID=str(pid), JAX_COMPILATION_CACHE_DIR=CACHE)
        cmd = [sys.executable, "-m", "mjxrl", "train", *args, "--quiet"]
        pipe = subprocess.PIPE
        procs.append(subprocess.Popen(cmd, env=env, stdout=pipe, stderr=pipe, text=True))
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]


def _returns(path) -> dict[tuple[int, int], float]:
    with open(path) as f:
        return {(int(r["seed"]), int(r["env_steps"])): float(r["return_mean"]) for r in csv.DictReader(f)}


@pytest.fixture(scope="module")
def multi_run(tmp_path_factory):  # (slow: two processes, ~55 s on 2 cores; run with -m slow)
    out = tmp_path_factory.mktemp("multihost") / "run"
    args = ["--env", "point", "--algo", "sac", "--seeds", "2", "--steps", "1000", "--out", str(out)]
    _launch([*args, *sum((["--set", s] for s in SETS), [])])
    return out


@pytest.mark.slow
def test_two_processes_equal_one(multi_run):
    cfg = resolve("point", "sac", sets=[*SETS, "train.num_seeds=2", "train.num_env_steps=1000"])
    _, evals = run(cfg)
    alone = np.asarray(evals[-1]["returns"]).mean(axis=1)
    multi = _returns(multi_run / "eval.csv")
    assert sorted(multi) == [(0, 1000), (1, 1000)]  # process 0 wrote every seed's rows, once
    np.testing.assert_allclose([multi[(0, 1000)], multi[(1, 1000)]], alone, rtol=1e-4, atol=1e-3)
    assert sorted(os.listdir(multi_run / "checkpoints")) == ["step_000000000500", "step_000000001000"]


@pytest.mark.slow
@pytest.mark.slow
def test_two_processes_resume(multi_run):
    """Resume from the 500-step checkpoint (gathered from both hosts, written by process 0)."""
    multi = _returns(multi_run / "eval.csv")
    shutil.rmtree(multi_run / "checkpoints" / "step_000000001000")
    _launch(["--resume", str(multi_run)])
    resumed = _returns(multi_run / "eval.csv")
    assert sorted(resumed) == sorted(multi)
    keys = sorted(multi)
    np.testing.assert_allclose([resumed[k] for k in keys], [multi[k] for k in keys], rtol=1e-5)
