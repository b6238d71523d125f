"""Issue 28, a new user's audit: classes of bad input and failure that must end in a clear exit 2 (no
traceback), keep every run that finished a checkpoint, and say what a surprising run will do.

docs/reliability.md lists each class with the test here that checks it. The runs are the tiny
``point`` SAC run of test_reliability.py (its programs are in the shared compile cache).
"""

import argparse
import csv
import json
import os
import shutil

import pytest

import mjxrl.trainer
from mjxrl import checkpoint, config, sweep
from mjxrl.cli import build_parser, main
from mjxrl.logging import REPLACED_DIR, prepare_out_dir, undo_overwrite
from mjxrl.offline import dataset_cli

TINY = ["--env", "point", "--quiet", "--set", "algo.hidden_sizes=[16]"]
TIMING = {"wall_time_s", "env_steps_per_s"}


def _rows(path):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def _snapshot(root):
    """Every file under ``root`` (relative path -> bytes)."""
    out = {}
    for dirpath, _, files in os.walk(root):
        for name in files:
            path = os.path.join(dirpath, name)
            out[os.path.relpath(path, root)] = open(path, "rb").read()
    return out


def _cut(ckpt):
    """Cut ``ckpt/state.npz`` short, as a full disk or a killed copy leaves it."""
    f = ckpt / "state.npz"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 3])


def _no_compile(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("compiled, although the command should have stopped before")

    monkeypatch.setattr(mjxrl.trainer, "compile_program", refuse)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 1,000-step run with checkpoints at 500 and 1,000 env steps."""
    out = tmp_path_factory.mktemp("finished") / "run"
    argv = ["train", *TINY, "--steps", "1000", "--set", "train.checkpoint_interval=500", "--out", str(out)]
    assert main(argv) == 0
    names = sorted(os.listdir(out / "checkpoints"))
    assert names == ["step_000000000500", "step_000000001000"], names
    return out


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


# ------------------------------------------------------------------------ damaged checkpoints


def test_a_damaged_checkpoint_is_named_by_every_command_that_reads_it(finished, tmp_path, capsys):
    run = _copy(finished, tmp_path / "run")
    newest = run / "checkpoints" / "step_000000001000"
    _cut(newest)
    before = _snapshot(run)
    video, new, data = tmp_path / "v.gif", tmp_path / "new", tmp_path / "d.hdf5"
    commands = [
        lambda: main(["render", str(run), "--policy", "trained", "--out", str(video)]),
        lambda: main(["train", *TINY, "--steps", "1000", "--init-from", str(run), "--out", str(new)]),
        lambda: dataset_cli.main(
            ["generate", "--kind", "execution", "--run", str(run), "--sigma", "0", "--steps", "100"]
            + ["--seeds", "1", "--out", str(data), "--quiet"]
        ),
    ]
    for command in commands:
        assert command() == 2
        err = capsys.readouterr().err
        assert f"checkpoint {newest}: state.npz is missing or corrupt (BadZipFile" in err, err
        assert "Traceback" not in err
    assert not video.exists() and not new.exists() and not data.exists()
    assert _snapshot(run) == before


def test_resume_falls_back_to_the_newest_intact_checkpoint_and_says_so(finished, tmp_path, capsys):
    run = _copy(finished, tmp_path / "run")
    _cut(run / "checkpoints" / "step_000000001000")
    assert main(["train", "--resume", str(run), "--steps", "1500", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "state.npz is missing or corrupt" in err and "resuming from the newest intact checkpoint" in err
    assert "step_000000000500 (500 env steps per seed)" in err, err
    assert (
        "the damaged one is kept as" in err and (run / "checkpoints" / "damaged-step_000000001000").is_dir()
    )
    assert checkpoint.read_meta(checkpoint.latest(str(run)))["env_steps"] == 1500
    # The rows past the intact checkpoint were recomputed: the same as the run's own.
    old = [r for r in _rows(finished / "eval.csv")]
    assert [r for r in _rows(run / "eval.csv") if int(r["env_steps"]) <= 1000] == old
    old = [r for r in _rows(finished / "train.csv")]
    assert [r for r in _rows(run / "train.csv") if int(r["env_steps"]) <= 1000] == old

    # Every checkpoint damaged: refused, nothing changes.
    run = _copy(finished, tmp_path / "both")
    for ckpt in (run / "checkpoints").iterdir():
        _cut(ckpt)
    before = _snapshot(run)
    assert main(["train", "--resume", str(run), "--steps", "1500", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no intact checkpoint" in err and "step_000000000500" in err and "step_000000001000" in err, err
    assert _snapshot(run) == before


# ------------------------------------------------------------------------ device memory


def test_train_refuses_a_run_that_cannot_fit_before_it_compiles_or_writes(tmp_path, capsys, monkeypatch):
    _no_compile(monkeypatch)
    monkeypatch.setattr(
        sweep, "device_budget", lambda fraction: int(fraction * 16 * 2**30)
    )  # a 16 GiB device
    out = tmp_path / "run"
    for setting, field in (
        ("buffer.capacity=3e9", "lower buffer.capacity"),
        ("algo.hidden_sizes=100000,100000", "lower algo.hidden_sizes"),
    ):
        assert main(["train", "--env", "point", "--set", setting, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "GiB of device memory" in err and "12.80 GiB budget (80% of the device's 16.00 GiB)" in err
        assert field in err, err
        assert not out.exists()
    # So does a training batch, whose buffer holds all its --steps.
    data = tmp_path / "d.hdf5"
    argv = ["generate", "--kind", "training", "--env", "point", "--algo", "ddpg", "--steps", "3000000000"]
    assert dataset_cli.main([*argv, "--out", str(data), "--quiet"]) == 2
    assert "lower buffer.capacity" in capsys.readouterr().err and not data.exists()
    # The sweep planner uses the same estimate: the networks count, not only the replay buffer.
    with pytest.raises(config.ConfigError, match="lower algo.hidden_sizes"):
        sweep.plan("point", "sac", {"algo.hidden_sizes": [[100000, 100000]]}, 1, budget_bytes=2**34)
    cfg = config.resolve("point", "sac")  # the default run fits easily
    assert 0 < sweep.check_fits(cfg) < 2**30


# ------------------------------------------------------------------------ numbers


def _numeric_actions(parser, where=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _numeric_actions(sub, (*where, name))
        elif action.option_strings and (
            action.type in (int, float) or isinstance(action.type, config.Number)
        ):
            yield " ".join(where), action


def test_every_numeric_option_is_checked_for_finiteness_and_bounds():
    actions = list(_numeric_actions(build_parser()))
    assert len(actions) > 25
    plain = [f"{cmd} {a.option_strings[-1]}" for cmd, a in actions if a.type in (int, float)]
    assert plain == [], f"numeric options without a checked type (config.Number): {plain}"
    for cmd, action in actions:
        if action.type.kind is float:
            assert action.type.problem(float("nan")) and action.type.problem(float("inf")), (cmd, action)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["offline", "--dataset", "x.hdf5", "--epochs", "nan"], "--epochs nan: must be a finite number"),
        (["offline", "--dataset", "x.hdf5", "--epochs", "inf"], "--epochs inf: must be a finite number"),
        (
            ["offline", "--dataset", "x.hdf5", "--set", "algo.lr=nan", "--dry-run"],
            "algo.lr=nan is not a finite",
        ),
        (["table", "RUN", "--kind", "late", "--at", "-5"], "--at -5.0: must be > 0"),
        (["table", "RUN", "--kind", "efficiency", "--threshold", "nan"], "--threshold nan: must be a finite"),
        (["reproduce", "run", "qbias", "--out", "OUT", "--budget-s", "-1"], "--budget-s -1.0: must be > 0"),
        (["reproduce", "run", "qbias", "--out", "OUT", "--scale", "nan"], "--scale nan: must be a finite"),
        (
            ["train", "--env", "point", "--set", "algo.gamma=nan", "--dry-run"],
            "algo.gamma=nan is not a finite",
        ),
        (
            ["train", "--env", "point", "--set", "algo.critic_lr=inf", "--dry-run"],
            "critic_lr=inf is not a finite",
        ),
        (
            ["train", "--env", "point", "--set", "env.task.ctrl_cost_weight=nan", "--dry-run"],
            "ctrl_cost_weight=nan",
        ),
        (
            ["sweep", "--env", "point", "--grid", "algo.critic_lr=1e-3,nan", "--dry-run"],
            "critic_lr=nan is not a",
        ),
        (
            [
                "dataset",
                "generate",
                "--kind",
                "training",
                "--env",
                "point",
                "--algo",
                "ddpg",
                "--sigma",
                "inf",
            ]
            + ["--steps", "1000", "--seeds", "1", "--quiet", "--out", "OUT"],
            "--sigma inf: must be a finite number",
        ),
        # refused before too (with other words), here for the class: every flag and field is checked
        (["train", "--env", "point", "--set", "algo.tau=inf", "--dry-run"], "algo.tau=inf"),
        (["train", "--env", "point", "--set", "algo.actor_lr=-inf", "--dry-run"], "algo.actor_lr=-inf"),
        (
            ["train", "--env", "point", "--set", "algo.target_noise_clip=-inf", "--dry-run"],
            "target_noise_clip=-inf",
        ),
        (["render", "RUN", "--fps", "nan"], "--fps nan"),
        (
            ["sweep", "--env", "point", "--grid", "algo.tau=0.01", "--memory-fraction", "nan"],
            "--memory-fraction nan",
        ),
        (
            ["dataset", "generate", "--kind", "training", "--env", "point", "--algo", "sac"]
            + ["--oracle-horizon", "2000", "--oracle-gamma", "nan", "--steps", "1000", "--out", "OUT"],
            "--oracle-gamma nan",
        ),
    ],
)
def test_non_finite_and_meaningless_numbers_exit_2(argv, message, finished, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [{"OUT": str(out), "RUN": str(finished)}.get(a, a) for a in argv]
    if argv[0] in ("train", "sweep"):
        argv += ["--out", str(out)]
    before = _snapshot(finished)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not out.exists() and _snapshot(finished) == before  # refused before anything was made


def test_non_finite_values_are_refused_in_toml_but_kept_where_they_mean_something(tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text("[algo]\ngamma = nan\n")
    with pytest.raises(config.ConfigError, match="algo.gamma=nan is not a finite number"):
        config.resolve("point", "sac", files=[str(toml)])
    # Documented: target_noise_clip = inf (no clip), target_entropy = nan (-dim(A)), an open upper end
    # of hopper's healthy range, BEAR's log_lagrange_init = nan; and they survive a config round trip.
    cfg = config.resolve("point", "td3", sets=["algo.target_noise_clip=inf", "algo.target_entropy=nan"])
    assert "only inf has a meaning here" in str(
        pytest.raises(
            config.ConfigError, config.resolve, "point", "td3", sets=["algo.target_noise_clip=-inf"]
        ).value
    )
    assert config.to_dict(config.resolve(extra=config.to_dict(cfg))) == config.to_dict(cfg)
    config.resolve("hopper", "sac", sets=["env.task.healthy_z_range=[0.8, inf]"])
    from mjxrl.offline.config import resolve as resolve_offline

    resolve_offline("bear", ["algo.log_lagrange_init=nan"])


# ------------------------------------------------------------------------ data safety


def test_overwrite_keeps_the_old_run_until_the_new_one_has_a_checkpoint(
    finished, tmp_path, capsys, monkeypatch
):
    run = _copy(finished, tmp_path / "run")
    (run / "notes.txt").write_text("mine")
    before = _snapshot(run)
    argv = ["train", *TINY, "--steps", "1000", "--out", str(run), "--overwrite"]

    def crash(*a, **k):
        raise RuntimeError("the new run died before its first checkpoint")

    monkeypatch.setattr(mjxrl.trainer, "run", crash)
    with pytest.raises(RuntimeError):
        main(argv)
    assert "is back in place" in capsys.readouterr().err
    assert _snapshot(run) == before  # the old run, exactly

    monkeypatch.undo()
    real, seen = mjxrl.trainer.run, {}

    def spy(cfg, **kw):
        seen["aside"] = sorted(os.listdir(run / REPLACED_DIR))
        seen["outputs"] = sorted(os.listdir(run))
        on_checkpoint = kw["on_checkpoint"]

        def checkpointed(*a):
            on_checkpoint(*a)
            seen.setdefault("after_first", (run / REPLACED_DIR).exists())

        return real(cfg, **{**kw, "on_checkpoint": checkpointed})

    monkeypatch.setattr(mjxrl.trainer, "run", spy)
    assert main(argv) == 0
    assert {"checkpoints", "eval.csv", "run.json"} <= set(seen["aside"])  # kept aside meanwhile ...
    assert "checkpoints" not in seen["outputs"]  # (none of them in the new run's way)
    assert seen["after_first"] is False  # ... and deleted with the new run's first checkpoint
    assert sorted(os.listdir(run)) == [
        "checkpoints",
        "config.json",
        "eval.csv",
        "notes.txt",
        "run.json",
        "train.csv",
    ]
    assert len(json.loads((run / "run.json").read_text())["sessions"]) == 1


def test_sweep_overwrite_keeps_the_old_sweep_until_a_program_checkpoints(tmp_path, capsys, monkeypatch):
    out = tmp_path / "sweep"
    out.mkdir()
    for name in ("sweep.json", "eval.csv", "summary.md"):
        (out / name).write_text(f"old {name}")
    before = _snapshot(out)
    argv = ["sweep", "--env", "point", "--seeds", "1", "--grid", "algo.tau=0.005,0.01", "--quiet"]
    argv += ["--set", "algo.hidden_sizes=[16]", "--out", str(out), "--overwrite"]

    def crash(*a, **k):
        raise RuntimeError("the new sweep died before its first checkpoint")

    monkeypatch.setattr(sweep, "run_sweep", crash)
    with pytest.raises(RuntimeError):
        main(argv)
    assert "is back in place" in capsys.readouterr().err
    assert _snapshot(out) == before

    def first_checkpoint_then_stop(p, o, on_program=None, on_chunk=None, **kw):
        assert (out / REPLACED_DIR / "sweep.json").read_text() == "old sweep.json"
        on_program(0, p.programs[0])
        ckpt = out / "programs" / "0" / "checkpoints" / "step_000000000500"
        ckpt.mkdir(parents=True)
        (ckpt / "meta.json").write_text("{}")
        on_chunk(500, {}, 1.0)
        assert not (out / REPLACED_DIR).exists()  # the old sweep goes with the new one's checkpoint
        return None  # (as a sweep stopped by a signal returns)

    monkeypatch.setattr(sweep, "run_sweep", first_checkpoint_then_stop)
    assert main(argv) == 128
    assert not (out / REPLACED_DIR).exists() and not (out / "summary.md").exists()


def test_a_run_that_dies_before_its_first_checkpoint_says_what_its_directory_is(
    tmp_path, capsys, monkeypatch
):
    out = tmp_path / "run"

    def crash(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(mjxrl.trainer, "run", crash)
    with pytest.raises(RuntimeError):
        main(["train", *TINY, "--steps", "1000", "--out", str(out)])
    err = capsys.readouterr().err
    assert f"no checkpoint had been written, so {out} cannot be resumed" in err and "--overwrite" in err, err
    monkeypatch.undo()
    _no_compile(monkeypatch)
    assert main(["train", *TINY, "--steps", "1000", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "that has no checkpoint (it stopped before its first one), so it cannot be resumed" in err, err
    assert main(["train", "--resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no complete checkpoint" in err and "cannot be resumed" in err and "with --overwrite" in err, err


def test_an_overwrite_killed_before_its_first_checkpoint_keeps_the_replaced_run(tmp_path, capsys):
    """A SIGKILL between the move aside and the first checkpoint: the old run stays in .replaced-run,
    the messages say where, and the next --overwrite keeps it there."""
    out = tmp_path / "run"
    (out / "checkpoints" / "step_000000001000").mkdir(parents=True)
    (out / "checkpoints" / "step_000000001000" / "meta.json").write_text("{}")
    (out / "eval.csv").write_text("old rows\n")
    prepare_out_dir(str(out), overwrite=True)
    (out / "config.json").write_text("{}")  # the killed attempt's files
    assert main(["train", *TINY, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot be resumed" in err and f"kept in {out / REPLACED_DIR}" in err, err
    prepare_out_dir(str(out), overwrite=True)  # the next attempt
    assert (out / REPLACED_DIR / "eval.csv").read_text() == "old rows\n" and not (
        out / "config.json"
    ).exists()
    assert undo_overwrite(str(out))
    assert (out / "eval.csv").read_text() == "old rows\n" and not (out / REPLACED_DIR).exists()


def test_resume_says_when_a_run_is_finished_and_which_config_edits_it_discards(
    finished, tmp_path, capsys, monkeypatch
):
    run = _copy(finished, tmp_path / "run")
    before = _snapshot(run)
    with monkeypatch.context() as m:
        _no_compile(m)
        assert main(["train", "--resume", str(run)]) == 0  # finished: nothing runs, nothing changes
    err = capsys.readouterr().err
    assert f"{run} is finished" in err and f"mjxrl train --resume {run} --steps N" in err, err
    assert _snapshot(run) == before  # run.json has no new session

    cfg = json.loads((run / "config.json").read_text())
    cfg["algo"]["gamma"], cfg["train"]["num_env_steps"] = 0.5, 1500
    (run / "config.json").write_text(json.dumps(cfg))
    assert main(["train", "--resume", str(run), "--steps", "1500", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "config.json differs from the config its checkpoint was saved with" in err, err
    assert "algo.gamma: 0.5 in config.json, 0.99 used" in err and "discarded" in err
    assert "train.num_env_steps" not in err  # given with --steps: not discarded
    assert json.loads((run / "config.json").read_text())["algo"]["gamma"] == 0.99
    assert len(json.loads((run / "run.json").read_text())["sessions"]) == 2


# ------------------------------------------------------------------------ surprises


def test_a_short_run_warns_and_is_evaluated_at_its_end(tmp_path, capsys):
    out = tmp_path / "run"
    # point: warm-up 500, update_after 500, eval_interval 1000
    assert main(["train", *TINY, "--steps", "500", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert (
        "train.num_env_steps=500 <= algo.warmup_steps=500: every action of the run is uniformly random" in err
    )
    assert "train.num_env_steps=500 < train.eval_interval=1,000: the only evaluation is the final one" in err
    assert [r["env_steps"] for r in _rows(out / "eval.csv")] == ["500"]
    cfg = config.resolve("point", "sac", sets=["train.num_env_steps=500", "algo.update_after=600"])
    assert any("no gradient update happens" in w for w in config.short_run_warnings(cfg))
    assert config.short_run_warnings(config.resolve("point", "sac")) == []


def test_the_end_evaluation_adds_a_row_and_changes_no_interval_row(finished, tmp_path):
    out = tmp_path / "run"
    assert main(["train", *TINY, "--steps", "1500", "--out", str(out)]) == 0
    rows = _rows(out / "eval.csv")
    assert [r["env_steps"] for r in rows] == ["1000", "1500"]
    assert rows[:1] == _rows(finished / "eval.csv")  # the evaluation at 1000, as in the 1000-step run


def test_offline_explains_the_envelope_epochs(capsys):
    assert main(["offline", "--dataset", "x.hdf5", "--epochs", "1", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "first fits its upper envelope for algo.envelope_epochs=50 epochs" in err, err
    assert "--set algo.envelope_epochs=0.5" in err and "--epochs > 50" in err
    assert (
        main(
            [
                "offline",
                "--dataset",
                "x.hdf5",
                "--epochs",
                "1",
                "--set",
                "algo.envelope_epochs=0.5",
                "--dry-run",
            ]
        )
        == 0
    )


def test_train_ends_with_a_one_line_summary(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", *TINY, "--steps", "500", "--seeds", "2", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert cap.out.strip() == str(out)  # stdout stays the run directory alone (scripts read it)
    lines = [line for line in cap.err.splitlines() if line.startswith("mjxrl: done:")]
    assert len(lines) == 1, cap.err
    line = lines[0]
    means = [float(r["return_mean"]) for r in _rows(out / "eval.csv")]
    import numpy as np

    assert f"final eval return {np.mean(means):.1f} ± {np.std(means):.1f} (over 2 seed(s))" in line
    assert "at 500 env steps per seed" in line and "env-steps/s" in line and "wall 0:" in line
    assert f"mjxrl plot {out}" in line


def test_version_prints_the_version_and_exits_0(capsys):
    from mjxrl import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"mjxrl {__version__}"


def test_list_names_every_env_algo_and_offline_learner_with_one_line_each(capsys):
    from mjxrl.envs import list_envs

    from mjxrl.algos import list_algos
    from mjxrl.offline.registry import list_offline_algos

    assert main(["list"]) == 0
    lines = {
        ln.split()[0]: ln.split(None, 1)[1:] for ln in capsys.readouterr().out.splitlines() if ln[:2] == "  "
    }
    for name in [*list_envs(), *list_algos(), *list_offline_algos()]:
        assert lines.get(name), f"{name}: no line with a description in `mjxrl list`"
    # configs/algo/sop.toml's header, after the learner it runs on
    assert lines["sop"] == ["[dpg] Streamlined Off-Policy (thesis Algorithm 1, Table 3.1)"]
    assert lines["aqe"][0].startswith("[sac] ")
    assert lines["bail"][0].startswith("BAIL (Algorithm 5)")


@pytest.mark.parametrize(
    "key, guess",
    [
        ("algo.actor_lrr", "algo.actor_lr"),
        ("train.num_env_step", "train.num_env_steps"),
        ("algoo.gamma", "algo"),
        ("algo.batch_size", "buffer.batch_size"),  # misplaced keys keep their hint
    ],
)
def test_an_unknown_key_suggests_the_closest_valid_one(key, guess):
    with pytest.raises(config.ConfigError, match=rf"\(did you mean {guess}\?\)"):
        config.resolve("point", "sac", sets=[f"{key}=1"])
    with pytest.raises(config.ConfigError, match=r"algo\.zzzz; valid in algo\."):  # nothing close: no guess
        config.resolve("point", "sac", sets=["algo.zzzz=1"])


def test_datasets_and_checkpoints_are_created_honouring_the_umask(tmp_path):
    import numpy as np

    from mjxrl.offline import io
    from mjxrl.offline.base import Dataset

    n = 3
    data = Dataset(
        obs=np.zeros((n, 4), np.float32),
        action=np.zeros((n, 2), np.float32),
        reward=np.zeros(n, np.float32),
        next_obs=np.zeros((n, 4), np.float32),
        terminated=np.array([0, 0, 1], bool),
        truncated=np.zeros(n, bool),
        timestep=np.arange(n, dtype=np.int32),
    )
    meta = {"env": "point", "env_config": {"name": "point", "task": {}}, "generator": {"algo": "ddpg"}}
    old = os.umask(0o022)
    try:
        path = tmp_path / "point-umask-v0"  # a minari dataset is a directory
        io.save(str(path), data, meta)
        ckpt = checkpoint.save(
            str(tmp_path / "run"), {"w": np.zeros(2)}, config.resolve("point", "sac"), 1, 500
        )
    finally:
        os.umask(old)
    for d in (path, ckpt):
        assert oct(os.stat(d).st_mode & 0o777) == oct(0o755), d


def test_a_non_integer_keep_k_is_refused_not_rounded(capsys):
    with pytest.raises(
        config.ConfigError, match=r"algo\.keep_k=2\.5 must be a whole number \(e\.g\. 2 or 3\)"
    ):
        config.resolve("point", "aqe", sets=["algo.keep_k=2.5"])
    assert config.resolve("point", "aqe", sets=["algo.keep_k=4"]).algo.keep_k == 4.0
    argv = ["sweep", "--env", "point", "--algo", "aqe", "--grid", "algo.keep_k=4,2.5", "--dry-run"]
    assert main(argv) == 2
    assert "algo.keep_k=2.5 must be a whole number" in capsys.readouterr().err
