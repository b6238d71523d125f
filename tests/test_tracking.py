"""W&B tracking (``--wandb PROJECT``) through a stand-in ``wandb`` module that records every call: the
run's config goes with it, every train.csv/eval.csv row is logged at its env step, a resume continues
the same W&B run, and a missing wandb is a clear error that leaves no half-made run."""

from __future__ import annotations

import csv
import json
import sys
import types

import pytest

from mjxrl.cli import main

TINY = [
    "--set",
    "algo.hidden_sizes=[16,16]",
    "--set",
    "train.eval_episodes=2",
    "--set",
    "train.log_interval=250",
]


class FakeRun:
    def __init__(self, calls, **kwargs):
        self.calls, self.kwargs = calls, kwargs
        calls.append(("init", kwargs))

    def log(self, data, step):
        self.calls.append(("log", step, dict(data)))

    def save(self, path, base_path=None, policy=None):
        self.calls.append(("save", path))

    def finish(self):
        self.calls.append(("finish",))


@pytest.fixture
def fake_wandb(monkeypatch):
    calls: list = []
    mod = types.ModuleType("wandb")
    mod.init = lambda **kw: FakeRun(calls, **kw)
    mod.util = types.SimpleNamespace(generate_id=lambda: "abc123")
    monkeypatch.setitem(sys.modules, "wandb", mod)
    return calls


def test_wandb_gets_config_rows_and_files_and_a_resume_continues_its_run(tmp_path, fake_wandb, capsys):
    out = tmp_path / "run"
    argv = ["train", "--env", "point", "--algo", "sac", "--seeds", "2", "--steps", "500", "--out", str(out)]
    assert main([*argv, "--quiet", *TINY, "--wandb", "proj", "--set", "train.wandb_mode=offline"]) == 0
    init = fake_wandb[0][1]
    assert init["project"] == "proj" and init["mode"] == "offline" and init["id"] == "abc123"
    assert init["config"]["algo"]["name"] == "sac" and init["config"]["train"]["wandb"] == "proj"
    assert init["resume"] is None
    logs = [c for c in fake_wandb if c[0] == "log"]
    evals = {step: d for _, step, d in logs if "eval/return_mean" in d}
    rows = list(csv.DictReader(open(out / "eval.csv")))
    assert sorted(evals) == sorted({int(r["env_steps"]) for r in rows}) == [500]
    per_seed = [evals[500][f"seed{r['seed']}/eval/return_mean"] for r in rows]
    assert per_seed == pytest.approx([float(r["return_mean"]) for r in rows], rel=1e-5)
    assert evals[500]["eval/return_mean"] == pytest.approx(sum(per_seed) / 2)
    train_rows = list(csv.DictReader(open(out / "train.csv")))
    trained = sorted({step for _, step, d in logs if "train/env_steps_per_s" in d})
    assert trained == sorted({int(r["env_steps"]) for r in train_rows}) == [250, 500]
    assert {c[1] for c in fake_wandb if c[0] == "save"} == {str(out / "config.json"), str(out / "run.json")}
    assert fake_wandb[-1] == ("finish",)
    assert (out / "wandb_id").read_text().strip() == "abc123"

    fake_wandb.clear()
    assert main(["train", "--resume", str(out), "--steps", "750", "--quiet"]) == 0
    init = fake_wandb[0][1]
    assert init["id"] == "abc123" and init["resume"] == "allow"  # the same W&B run goes on
    assert min(step for c in fake_wandb if c[0] == "log" for step in [c[1]]) == 750
    assert json.loads((out / "config.json").read_text())["train"]["wandb"] == "proj"


def test_missing_wandb_is_a_clear_error_before_any_training(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb -> ImportError
    out = tmp_path / "run"
    argv = ["train", "--env", "point", "--steps", "500", "--out", str(out), "--quiet", *TINY]
    assert main([*argv, "--wandb", "proj"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'mjxrl[wandb]'" in err and "train.wandb" in err
    assert not out.exists()  # refused before the run directory was made
