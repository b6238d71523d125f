"""Sweeps: grid parsing, grouping by structural keys, the memory planner, that a vmapped sweep
point trains exactly like a run of its own config, and --resume of an interrupted sweep."""

import csv
import json
import os
import re
import shutil
import signal
import time

import jax
import numpy as np
import pytest

from mjxrl import checkpoint, results, sweep
from mjxrl import trainer as train
from mjxrl.cli import main
from mjxrl.config import ConfigError, resolve
from mjxrl.trainer import compile_program, run

TINY = ["algo.hidden_sizes=[16,16]", "train.eval_episodes=2", "train.num_env_steps=1000"]
LRS = [1e-3, 1e-4]


def test_parse_grid_values_brackets_and_toml(tmp_path):
    grid = sweep.parse_grid(["algo.critic_lr=1e-3, 3e-4", "algo.hidden_sizes=[64,64],[128,128]"])
    assert grid == {"algo.critic_lr": [1e-3, 3e-4], "algo.hidden_sizes": [[64, 64], [128, 128]]}
    f = tmp_path / "grid.toml"
    f.write_text('[grid]\n"algo.tau" = [0.005, 0.01]\n')
    assert sweep.parse_grid(["algo.gamma=0.98,0.99"], str(f)) == {
        "algo.tau": [0.005, 0.01],
        "algo.gamma": [0.98, 0.99],
    }


@pytest.mark.parametrize(
    "items, message",
    [
        ([], "at least one --grid"),
        (["algo.tau"], "expected KEY=V1,V2"),
        (["train.num_env_steps=1000,2000"], "train.* cannot be swept"),
        (["env.name=hopper,ant"], "cannot be swept"),
        (["algo.tau=0.01,0.01"], "repeated values"),
        (["algo.tau=0.01,,0.02"], "an empty value"),
        (["algo.tau="], "no values"),
    ],
)
def test_parse_grid_errors(items, message):
    with pytest.raises(ConfigError, match=message):
        sweep.parse_grid(items)


def test_grid_file_errors_name_the_flag(tmp_path):
    with pytest.raises(ConfigError, match="--grid-file .*nope.toml: no such file"):
        sweep.parse_grid([], str(tmp_path / "nope.toml"))


def test_plan_refuses_a_section_as_a_grid_key():
    with pytest.raises(ConfigError, match="algo is a section"):
        sweep.plan("point", "sac", sweep.parse_grid(["algo=1,2"]), 1, sets=TINY, budget_bytes=2**40)


def test_plan_groups_structural_keys_and_validates_every_point():
    grid = sweep.parse_grid(["algo.critic_lr=1e-3,1e-4", "algo.hidden_sizes=[16,16],[32,32]"])
    p = sweep.plan("point", "sac", grid, 3, sets=TINY, budget_bytes=2**40)
    assert p.vmapped_keys == ["algo.critic_lr"] and p.structural_keys == ["algo.hidden_sizes"]
    assert len(p.points) == 4 and len(p.programs) == 2
    for prog in p.programs:  # one program per width, both learning rates inside it
        widths = {tuple(p.points[i]["algo.hidden_sizes"]) for i in prog.points}
        assert len(widths) == 1 and tuple(prog.cfg.algo.hidden_sizes) in widths
        assert sorted(h["algo.critic_lr"] for h in prog.hparams) == pytest.approx(sorted(LRS))
        assert prog.cfg.train.num_seeds == 3
    with pytest.raises(ConfigError, match=r"sweep point \{'algo.keep_k': 50\}.*keep_k=50 exceeds"):
        sweep.plan("point", "aqe", {"algo.keep_k": [8, 50]}, 1, sets=TINY, budget_bytes=2**40)
    with pytest.raises(ConfigError, match="algo.tau='abc' is not a number"):
        sweep.plan("point", "sac", sweep.parse_grid(["algo.tau=0.01,abc"]), 1, sets=TINY)


def test_planner_splits_refuses_and_matches_the_measured_buffer():
    grid = {"algo.critic_lr": [1e-3, 3e-4, 1e-4]}
    sets = [*TINY, "buffer.capacity=5000"]
    p = sweep.plan("point", "sac", grid, 2, sets=sets, budget_bytes=2**40)
    assert len(p.programs) == 1 and p.programs[0].points == [0, 1, 2]
    # Measured: the replay buffer leaves of the actual vmapped state (shapes only, nothing compiled).
    prog = compile_program(p.programs[0].cfg, p.programs[0].hparams)
    state = jax.eval_shape(prog.init, prog.keys())
    measured = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state.buffer))
    cfg = p.programs[0].cfg
    estimate = sweep.buffer_bytes(cfg) * prog.num_entries
    assert prog.num_entries == 6
    assert 0.8 <= estimate / measured <= 1.25, (estimate, measured)  # the factor docs/sweeps.md states
    # The learner part: exactly its leaves, plus one copy of the actor's and critics' parameters
    # (the gradients); an entry's estimate is the sum.
    nbytes = lambda tree: sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))
    learner = state.learner
    assert sweep.learner_bytes(cfg) * prog.num_entries == nbytes(learner) + nbytes(
        [learner.actor, learner.critic]
    )
    assert p.bytes_per_entry == sweep.buffer_bytes(cfg) + sweep.learner_bytes(cfg)
    # A budget for two (point, seed x 2) groups splits the three points into programs of 2 and 1.
    small = sweep.plan("point", "sac", grid, 2, sets=sets, budget_bytes=2 * 2 * p.bytes_per_entry)
    assert [q.points for q in small.programs] == [[0, 1], [2]]
    with pytest.raises(ConfigError, match="lower buffer.capacity or --seeds"):
        sweep.plan("point", "sac", grid, 2, sets=sets, budget_bytes=p.bytes_per_entry)
    # A resumed sweep keeps the split it ran with (partition=), if every program still fits.
    kept = sweep.plan("point", "sac", grid, 2, sets=sets, budget_bytes=2**40, partition=[[0, 1], [2]])
    assert [q.points for q in kept.programs] == [[0, 1], [2]]
    with pytest.raises(ConfigError, match=r"program 0 \(3 points x 2 seeds\).*raise --memory-fraction"):
        sweep.plan(
            "point", "sac", grid, 2, sets=sets, budget_bytes=4 * p.bytes_per_entry, partition=[[0, 1, 2]]
        )
    with pytest.raises(ConfigError, match="do not split the 3 points"):
        sweep.plan("point", "sac", grid, 2, sets=sets, budget_bytes=2**40, partition=[[0, 1]])


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """A 2-value x 2-seed sweep of the critic learning rate: ONE compiled program."""
    out = tmp_path_factory.mktemp("sweep")
    p = sweep.plan("point", "sac", {"algo.critic_lr": LRS}, 2, sets=TINY, budget_bytes=2**40)
    assert len(p.programs) == 1
    rows = sweep.run_sweep(p, str(out))
    return out, p, rows


def test_sweep_point_equals_the_run_of_its_config(swept):
    out, p, rows = swept
    with open(out / "eval.csv") as f:
        header = f.readline().strip().split(",")
    assert header[:3] == ["point", "algo.critic_lr", "seed"]
    runs = results.load_runs([str(out)])  # one Run per point, configs from sweep.json
    assert [r.config["algo"]["critic_lr"] for r in runs] == LRS
    # The last entries are where a point-major layout bug would show: compare point 1 with its run.
    for lr, swept_run in list(zip(LRS, runs))[1:]:
        cfg = resolve("point", "sac", sets=[*TINY, "train.num_seeds=2", f"algo.critic_lr={lr}"])
        _, evals = run(cfg)
        alone = np.asarray(evals[-1]["returns"]).mean(axis=1)  # [seeds]
        final = swept_run.eval["env_steps"] == cfg.train.num_env_steps
        np.testing.assert_allclose(swept_run.eval["return_mean"][final], alone, rtol=1e-3, atol=1e-2)
    # The two learning rates really trained differently (the swept value reached the learner).
    a, b = (r.eval["return_mean"][r.eval["env_steps"] == 1000] for r in runs)
    assert not np.allclose(a, b)


def test_sweep_summary_and_plot_grouping(swept):
    out, p, rows = swept
    assert [r["algo.critic_lr"] for r in rows] == LRS and all(r["final_seeds"] == 2 for r in rows)
    runs = results.load_runs([str(out)])
    final = [r.eval["return_mean"][r.eval["env_steps"] == 1000] for r in runs]
    for row, values in zip(rows, final):
        assert row["final_mean"] == pytest.approx(values.mean(), rel=1e-4)
        assert row["final_std"] == pytest.approx(values.std(), rel=1e-3, abs=1e-4)
    groups = results.group_runs(runs)
    assert len(groups) == 2 and all("critic_lr" in g.label for g in groups)
    assert "| point | algo.critic_lr |" in (out / "summary.md").read_text()
    info = json.loads((out / "sweep.json").read_text())
    assert info["vmapped_keys"] == ["algo.critic_lr"] and len(info["points"]) == 2


def test_cli_dry_run_and_errors(tmp_path, capsys):
    argv = ["sweep", "--env", "point", "--seeds", "2", "--dry-run", *sum((["--set", s] for s in TINY), [])]
    assert main([*argv, "--grid", "algo.tau=0.005,0.01", "--grid", "algo.utd_ratio=1,2"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["vmapped_keys"] == ["algo.tau"] and info["structural_keys"] == ["algo.utd_ratio"]
    assert [len(g["points"]) for g in info["programs"]] == [2, 2] and info["num_points"] == 4
    assert main([*argv, "--grid", "algo.nope=1,2"]) == 2
    assert "unknown config key(s) algo.nope" in capsys.readouterr().err
    assert main([*argv, "--grid", "algo.tau=0.01", "--memory-fraction", "0"]) == 2
    assert "--memory-fraction" in capsys.readouterr().err
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "eval.csv").write_text("keep me")
    assert main([*argv, "--grid", "algo.tau=0.01", "--out", str(tmp_path / "taken")]) == 0  # the plan ...
    assert "already holds a run" in json.loads(capsys.readouterr().out)["out_error"]  # ... and the refusal
    argv = [a for a in argv if a != "--dry-run"]
    assert main([*argv, "--grid", "algo.tau=0.01", "--out", str(tmp_path / "taken")]) == 2
    assert (tmp_path / "taken" / "eval.csv").read_text() == "keep me"


# Resuming: two programs (one per width) x two vmapped learning rates x two seeds, 400 steps in
# chunks of 100, an evaluation after every chunk, checkpoints every 200.
RESUME_ARGS = ["sweep", "--env", "point", "--algo", "sac", "--seeds", "2", "--steps", "400", "--quiet"]
RESUME_ARGS += ["--grid", "algo.hidden_sizes=[16,16],[32,32]", "--grid", "algo.critic_lr=1e-3,1e-4"]
for _s in ("train.log_interval=100", "train.eval_interval=100", "train.checkpoint_interval=200"):
    RESUME_ARGS += ["--set", _s]
for _s in ("train.eval_episodes=2", "algo.warmup_steps=100", "algo.update_after=100"):
    RESUME_ARGS += ["--set", _s]
TIMING = {"wall_time_s", "env_steps_per_s"}


def _rows(path):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def _hook_run(monkeypatch, fire):
    """Wrap train.run (which run_sweep calls): record (width, first chunk) of each program run and
    call ``fire(width, env_steps)`` after every chunk has been logged."""
    calls = []

    def hooked(cfg, on_chunk=None, start=None, **kw):
        width = cfg.algo.hidden_sizes[0]
        calls.append((width, start[1] if start else 0))

        def chunk(steps, row, sps):
            on_chunk(steps, row, sps)
            fire(width, steps)

        return run(cfg, on_chunk=chunk, start=start, **kw)  # the real train.run

    monkeypatch.setattr(train, "run", hooked)
    return calls


def test_interrupted_sweep_resumes_to_the_uninterrupted_files(tmp_path, monkeypatch, capsys):
    full, cut = tmp_path / "full", tmp_path / "cut"

    # The uninterrupted sweep. A copy of its directory taken right after program 1 logged its 300-step
    # chunk is what a SIGKILL at that moment leaves: program 0 finished, program 1 checkpointed at 200
    # env steps and its eval.csv / train.csv rows at 300 past that checkpoint.
    def kill_here(width, steps):
        if width == 32 and steps == 300:
            shutil.copytree(full, cut)

    calls = _hook_run(monkeypatch, kill_here)
    assert main([*RESUME_ARGS, "--out", str(full)]) == 0
    assert calls == [(16, 0), (32, 0)]
    assert (full / "programs" / "1" / "done.json").exists()
    assert (cut / "programs" / "0" / "done.json").exists()
    assert not (cut / "programs" / "1" / "done.json").exists()
    assert checkpoint.read_meta(checkpoint.latest(str(cut / "programs" / "1")))["env_steps"] == 200
    for name in ("eval.csv", "train.csv"):
        assert max(int(r["env_steps"]) for r in _rows(cut / name) if r["point"] in "23") == 300
    with open(cut / "train.csv", "a") as f:
        f.write("3,[32")  # and a row torn by the kill

    # Resumed: the finished program 0 is skipped, program 1 continues from its checkpoint (chunk 2).
    # SIGTERM after its 300-step chunk: it checkpoints at that chunk boundary and exits with 143.
    def term(width, steps):
        if steps == 300:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)

    calls = _hook_run(monkeypatch, term)
    assert main([*RESUME_ARGS, "--out", str(cut), "--resume"]) == 128 + signal.SIGTERM
    assert f"--out {cut} --resume" in capsys.readouterr().err
    assert calls == [(32, 2)]
    assert checkpoint.read_meta(checkpoint.latest(str(cut / "programs" / "1")))["env_steps"] == 300

    # Resumed again: program 1 finishes from chunk 3, and the files equal the uninterrupted sweep's.
    calls = _hook_run(monkeypatch, lambda width, steps: None)
    assert main([*RESUME_ARGS, "--out", str(cut), "--resume"]) == 0
    assert calls == [(32, 3)]
    for name in ("eval.csv", "train.csv", "summary.csv"):
        assert _rows(cut / name) == _rows(full / name), name  # same rows, none duplicated or missing
    assert len(json.loads((cut / "run.json").read_text())["sessions"]) == 3


def _snapshot(root):
    return {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()}


def test_resume_refuses_another_sweep_and_leaves_files_alone(swept, tmp_path, monkeypatch, capsys):
    src, p, _ = swept
    out = tmp_path / "sweep"
    shutil.copytree(src, out)
    before = _snapshot(out)
    argv = ["sweep", "--env", "point", "--algo", "sac", "--seeds", "2", "--out", str(out), "--quiet"]
    argv += sum((["--set", s] for s in TINY), [])
    same = ["--grid", "algo.critic_lr=1e-3,1e-4"]
    refused = [
        (["--grid", "algo.critic_lr=1e-3,3e-4"], "the grid differs.*--grid algo.critic_lr=0.001,0.0001"),
        (["--grid", "algo.tau=0.005,0.01"], "the grid differs"),
        ([*same, "--set", "algo.gamma=0.9"], r"point 0 differs.*algo.gamma: 0.99 in the sweep, 0.9 here"),
        ([*same, "--algo", "td3"], "algo.name"),
        ([*same, "--seeds", "3"], "--seeds 3 differs from the sweep's 2"),
        ([*same, "--overwrite"], "give one or the other"),
    ]
    for extra, message in refused:
        assert main([*argv, *extra, "--resume"]) == 2, extra
        err = capsys.readouterr().err
        assert re.search(message, err), err
        assert "a resume needs the same" in err or "--overwrite" in extra
        assert _snapshot(out) == before
    (tmp_path / "empty").mkdir()
    assert main([*argv, *same, "--resume", "--out", str(tmp_path / "empty")]) == 2
    assert "no sweep.json" in capsys.readouterr().err

    # The same command resumes the finished sweep: nothing is compiled or rerun, the rows stay.
    monkeypatch.setattr(train, "compile_program", lambda *a, **k: pytest.fail("a finished program reran"))
    assert main([*argv, *same, "--resume"]) == 0
    after = _snapshot(out)
    for name in ("eval.csv", "train.csv", "sweep.json", "summary.csv"):
        assert after[name] == before[name], name


def test_planner_estimates_each_program_with_its_own_shapes():
    """A swept buffer.capacity (structural) gives each program its own per-entry estimate."""
    p = sweep.plan("point", "sac", {"buffer.capacity": [1000, 4000]}, 2, sets=TINY, budget_bytes=2**40)
    assert p.structural_keys == ["buffer.capacity"] and len(p.programs) == 2
    small, large = (q["estimated_bytes"] for q in sweep.describe_plan(p)["programs"])
    learner = 2 * sweep.learner_bytes(p.programs[0].cfg)  # the same networks in both programs
    assert large - learner == 4 * (small - learner) > 0
    assert p.bytes_per_entry * 2 == large


def test_planner_estimate_follows_shared_next_obs():
    """With ``buffer.next_obs=shared`` the estimate follows the smaller layout (ring + indices)."""
    sizes = {}
    for how in ("stored", "shared"):
        sets = [*TINY, "buffer.capacity=5000", f"buffer.next_obs={how}"]
        p = sweep.plan("point", "sac", {"algo.critic_lr": [1e-3]}, 2, sets=sets, budget_bytes=2**40)
        prog = compile_program(p.programs[0].cfg, p.programs[0].hparams)
        state = jax.eval_shape(prog.init, prog.keys())
        measured = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state.buffer))
        estimate = sweep.buffer_bytes(p.programs[0].cfg) * prog.num_entries
        assert 0.8 <= estimate / measured <= 1.25, (how, measured)
        sizes[how] = measured
    assert sizes["shared"] < sizes["stored"]
