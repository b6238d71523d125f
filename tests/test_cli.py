"""CLI: in-process smoke runs, output files, and clear exit-code-2 errors that lose nothing."""

import csv
import json
import os
import time

import pytest

from mjxrl.cli import main

TINY = ["--set", "algo.hidden_sizes=[16,16]", "--set", "train.eval_episodes=2"]


def test_list(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("hopper", "walker2d", "halfcheetah", "ant", "humanoid", "point"):
        assert name in out
    for name in ("sac", "sac-noentropy", "ddpg", "ddpg-bcq", "td3", "td3plus", "sop", "sop-ig"):
        assert name in out


def test_train_writes_run_files(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--env", "point", "--algo", "sop", "--seeds", "2", "--steps", "1000", "--out", str(out)]
    assert main([*argv, "--quiet", *TINY, "--set", "train.tensorboard=true"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["algo"]["name"] == "sop" and cfg["train"]["num_seeds"] == 2
    assert cfg["algo"]["normalize_output"] is True  # the sop preset was applied
    with open(out / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    # eval_interval 1000 (point preset) -> one evaluation, one row per seed
    assert [(r["seed"], r["env_steps"]) for r in rows] == [("0", "1000"), ("1", "1000")]
    assert all(float(r["return_mean"]) < 0 for r in rows)
    with open(out / "train.csv") as f:
        train_rows = list(csv.DictReader(f))
    assert len(train_rows) == 2 * 2  # 2 chunks (log_interval 500) x 2 seeds
    for col in ("critic_loss", "q_mean", "alpha", "mu_abs_mean", "saturated_frac", "train_return_mean"):
        assert col in train_rows[0]
    for seed in (0, 1):  # TensorBoard event files per seed
        assert any(f.startswith("events.out.tfevents") for f in os.listdir(out / "tb" / f"seed{seed}"))


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "nope"], "unknown env 'nope'; valid: ant"),
        (["--env", "point", "--algo", "ppo"], "unknown algo 'ppo'; valid: aqe"),
        (["--env", "point", "--set", "algo.nope=1"], "unknown config key(s) algo.nope; valid in algo."),
        (["--env", "point", "--set", "algo.batch_size=64"], "(did you mean buffer.batch_size?)"),
        (["--env", "point", "--set", "algo.utd_ratio=0"], "algo.utd_ratio=0 must be >= 1"),
        (["--env", "point", "--set", "buffer.capacity=-5"], "buffer.capacity=-5 must be >= 1"),
        (["--env", "point", "--algo", "sop", "--set", "algo.squash=sigmoid"], "valid: tanh, tanh_net, none"),
        (["--env", "point", "--set", "algo.squash=none"], "is a field of the dpg learner(s)"),
        (["--env", "point", "--set", "env.task.nope=1"], "valid: ['ctrl_cost_weight'"),
        (["--env", "point", "--set", "env.physics.solver=pgs"], "valid: model, newton, cg"),
        (["--env", "point", "--set", "algo.gamma=abc"], "algo.gamma='abc' is not a number"),
        (["--env", "point", "--steps", "1234"], "must be a multiple of train.log_interval"),
        (["--env", "point", "--algo", "aqe", "--set", "algo.keep_k=30"], "keep_k=30 exceeds the N*h = 10*2"),
        (["--env", "point", "--set", "algo.hidden_sizes=[0]"], "hidden_sizes"),
        (["--env", "point", "--config", "/nonexistent.toml"], "no such file"),
        (["--env", "point", "--set", "algo=3"], "algo is a section; set its fields"),
        (["--env", "point", "--set", "algo.gamma=true"], "algo.gamma=True is not a number"),
    ],
)
def test_bad_input_exit_2(args, message, capsys, tmp_path):
    assert main(["train", *args, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not (tmp_path / "x").exists()  # nothing was created for a refused run


def test_existing_run_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "eval.csv").write_text("precious\n")
    assert main(["train", "--env", "point", "--out", str(out), "--quiet"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert (out / "eval.csv").read_text() == "precious\n"


def test_section_as_value_in_a_toml_file(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text('algo = "td3"\n')
    assert main(["train", "--env", "point", "--config", str(f), "--dry-run"]) == 2
    assert "algo='td3': algo is a section" in capsys.readouterr().err


def test_overwrite_removes_the_old_runs_outputs_and_nothing_else(tmp_path):
    from mjxrl.logging import (
        REPLACED_DIR,
        RUN_DIRS,
        RUN_FILES,
        OutputDirError,
        finish_overwrite,
        prepare_out_dir,
    )

    out = tmp_path / "run"
    (out / "checkpoints" / "step_000000300000").mkdir(parents=True)
    (out / "checkpoints" / "step_000000300000" / "meta.json").write_text("{}")
    (out / "notes.txt").write_text("mine")
    # Checkpoints alone make it a run: refused without --overwrite, untouched.
    with pytest.raises(OutputDirError, match=r"already holds a run \(checkpoints\)"):
        prepare_out_dir(str(out))
    assert (out / "checkpoints" / "step_000000300000" / "meta.json").exists()
    for name in RUN_FILES:
        (out / name).write_text("old")
    for name in RUN_DIRS:
        (out / name).mkdir(exist_ok=True)
    assert prepare_out_dir(str(out), overwrite=True) == str(out)
    # The old checkpoints would otherwise win over the new run's in --resume, render, --init-from;
    # they wait in .replaced-run until the new run's first checkpoint (test_hardening.py), then go.
    assert sorted(os.listdir(out)) == [REPLACED_DIR, "notes.txt"]
    assert sorted(os.listdir(out / REPLACED_DIR)) == sorted(RUN_FILES + RUN_DIRS)
    assert finish_overwrite(str(out)) and sorted(os.listdir(out)) == ["notes.txt"]


def test_train_refuses_an_occupied_out_before_compiling(tmp_path, capsys, monkeypatch):
    import mjxrl.trainer

    def no_compile(*a, **k):
        raise AssertionError("compiled before checking --out")

    monkeypatch.setattr(mjxrl.trainer, "compile_program", no_compile)
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text("{}")
    assert main(["train", "--env", "point", "--out", str(out), "--quiet"]) == 2
    assert "already holds a run (config.json)" in capsys.readouterr().err
    assert main(["train", "--env", "point", "--out", str(out / "config.json"), "--quiet"]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--raw-steps", "0"], "--raw-steps 0: must be >= 1"),
        (["--chunks", "-1"], "--chunks -1: must be >= 1"),
        (["--learner", "--samplers"], "--samplers and --learner are separate measurements"),
        (["--breakdown", "--learner"], "--learner and --breakdown are separate measurements"),
    ],
)
def test_bench_bad_input_exit_2(args, message, capsys):
    assert main(["bench", "--env", "point", *args]) == 2
    assert message in capsys.readouterr().err


def test_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["train", "--env", "point", "--out", str(blocker / "sub")]) == 2
    assert "not writable" in capsys.readouterr().err


def test_bad_toml(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[algo\nx=")
    assert main(["train", "--env", "point", "--config", str(bad)]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_help_documents_every_config_field(capsys):
    from mjxrl.config import describe

    with pytest.raises(SystemExit) as e:
        main(["train", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for key, _, _ in describe():
        assert key in out


def test_dry_run_prints_resolved_config(capsys):
    assert main(["train", "--env", "point", "--algo", "td3", "--dry-run", "--set", "algo.tau=0.01"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["algo"]["tau"] == 0.01
    assert cfg["algo"]["policy_delay"] == 2  # td3 preset
    assert cfg["algo"]["warmup_steps"] == 500  # [tuned.td3] of env/point.toml beats the algo preset
    assert os.path.basename(cfg["env"]["name"]) == "point"


def test_bench_prints_one_json_line(capsys):
    """``--breakdown`` adds the parts' times to bench's record (one JSON line either way)."""
    argv = ["bench", "--env", "point", "--algo", "sop", "--raw-steps", "20", "--chunks", "1", *TINY]
    argv += ["--set", "train.log_interval=100", "--breakdown"]
    t0 = time.perf_counter()
    assert main(argv) == 0
    elapsed = time.perf_counter() - t0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert len(lines) == 1
    rec = json.loads(lines[0])
    for key in (
        "raw_env_steps_per_s",
        "train_env_steps_per_s",
        "train_updates_per_s",
        "train_compile_s",
        "device",
    ):
        assert key in rec
    assert rec["train_env_steps_per_s"] > 0 and rec["raw_env_steps_per_s"] > 0
    stages = ("train_trace_s", "train_lower_s", "train_backend_compile_s", "train_first_chunk_run_s")
    assert min(rec[k] for k in stages) > 0
    # the first chunk's stages are timed within the command (train_compile_s is their sum)
    assert rec["train_compile_s"] < elapsed
    parts = rec["ms_per_iteration"]
    assert set(parts) == {"physics_and_env", "sampling", "updates", "other"}
    assert min(parts["physics_and_env"], parts["sampling"], parts["updates"]) > 0
    assert rec["fraction_of_env_ceiling"] > 0 and rec["fraction_of_learner_ceiling"] > 0
    assert "sampler_uniform_us" in rec and "sampler_per_us" not in rec  # only the run's sampler


def test_bench_batches_one_line_per_batch(capsys):
    """``--batches``: the raw env ceiling at each batch (1 seed x B envs), in the order given."""
    assert main(["bench", "--env", "point", "--algo", "sac", "--batches", "2,1", "--raw-steps", "5"]) == 0
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert [(r["raw_batch"], r["num_envs"], r["seeds"]) for r in recs] == [(2, 2, 1), (1, 1, 1)]
    assert all(r["raw_env_steps_per_s"] > 0 and "train_env_steps_per_s" not in r for r in recs)
    assert main(["bench", "--env", "point", "--batches", "16,0"]) == 2
    assert "positive integers" in capsys.readouterr().err


def test_bench_no_train_takes_any_num_envs(capsys):
    """``--no-train --num-envs 24``: no loop runs, so the loop's intervals (default log_interval 1000,
    not a multiple of 24) follow the batch instead of refusing it."""
    argv = ["bench", "--env", "point", "--algo", "sac", "--no-train", "--num-envs", "24", "--raw-steps", "5"]
    assert main(argv) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["num_envs"] == 24 and rec["raw_env_steps_per_s"] > 0 and "train_env_steps_per_s" not in rec
    # Training still checks the intervals against num_envs.
    assert main(["bench", "--env", "point", "--algo", "sac", "--num-envs", "24", "--raw-steps", "5"]) == 2
    assert "must be a multiple of env.num_envs=24" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_brax_runs_both_trainers_on_the_same_settings(capsys):
    """``--brax``: brax's SAC and ours train the same env; each side's rate comes from its own evals."""
    argv = ["bench", "--env", "point", "--algo", "sac", "--brax", "--num-envs", "2", "--steps", "1200"]
    argv += [*TINY, "--set", "train.log_interval=200", "--set", "train.eval_interval=400"]
    argv += ["--set", "algo.update_after=200", "--set", "algo.warmup_steps=200"]
    assert main(argv) == 0
    rec = json.loads(capsys.readouterr().out)
    assert (rec["env"], rec["num_envs"]) == ("point", 2)
    ours, brax = rec["mjxrl"], rec["brax_sac"]
    assert [e["env_steps"] for e in ours["evals"]] == [400, 800, 1200]
    # brax evaluates before training too, then num_evals - 1 more times up to num_timesteps.
    steps = [e["env_steps"] for e in brax["evals"]]
    assert steps[0] == 0 and len(steps) == 4 and steps[-1] >= 1200
    for side in (ours, brax):
        assert side["env_steps_per_s"] > 0 and side["first_eval_s"] > 0
        assert all(e["return"] == e["return"] for e in side["evals"])  # not NaN
    assert rec["speedup"] == pytest.approx(ours["env_steps_per_s"] / brax["env_steps_per_s"])


@pytest.mark.slow
def test_bench_presets_measures_every_preset(capsys):
    """``--presets``: one line per preset; faithful is its own reference, brax's 1 iteration differs."""
    assert main(["bench", "--env", "hopper", "--presets", "--seeds", "2", "--raw-steps", "20"]) == 0
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert [r["preset"] for r in recs] == ["faithful", "fast", "brax"]
    faithful, _, brax = recs
    assert faithful["one_step_qvel_rel_error"] == 0 and faithful["rollout_qpos_max_abs_diff"] == 0
    assert brax["one_step_qvel_rel_error"] > 0 and brax["physics"]["iterations"] == 1
    assert all(r["ms_per_step"] > 0 and r["nonfinite_fraction"] == 0 for r in recs)


@pytest.mark.slow
def test_physics_presets_compares_given_variants_against_faithful():
    """``physics_presets(variants=...)``: faithful first as the reference, then exactly the variants."""
    from mjxrl import config
    from mjxrl.bench import physics_presets

    cfg = config.resolve("hopper", "sac", sets=["train.num_seeds=2"])
    variants = {"it1": {"iterations": 1, "ls_iterations": 4}, "faithful": {"iterations": 1}}
    recs = physics_presets(cfg, 20, variants)
    assert [r["preset"] for r in recs] == ["faithful", "it1"]  # a variant cannot replace the reference
    assert recs[0]["physics"] == {} and recs[0]["one_step_qvel_rel_error"] == 0
    assert recs[1]["physics"] == variants["it1"] and recs[1]["one_step_qvel_rel_error"] > 0
    # A policy drives the envs instead of the random actions (the trained-policy check of envs.md).
    import jax.numpy as jnp

    driven = physics_presets(cfg, 20, {"it1": variants["it1"]}, policy=lambda obs: jnp.tanh(obs[:, -3:]))
    assert driven[0]["one_step_qvel_rel_error"] == 0 and driven[1]["one_step_qvel_rel_error"] > 0
    assert driven[1]["one_step_qvel_rel_error"] != recs[1]["one_step_qvel_rel_error"]
    assert driven[1]["rollout_qpos_max_abs_diff"] != recs[1]["rollout_qpos_max_abs_diff"]
