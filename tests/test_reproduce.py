"""`mjxrl reproduce`: the verdict rule, the thesis numbers, the plan, the runner and the report."""

import json
import os

import numpy as np
import pytest

from mjxrl.cli import build_parser
from mjxrl.config import resolve
from mjxrl.thesis import catalogue, runner
from mjxrl.thesis import report as rep


def test_verdict_rule():
    rng = np.random.default_rng(0)
    hi, lo = 100 + rng.normal(0, 1, 5), 50 + rng.normal(0, 1, 5)
    assert rep.verdict(hi, lo)[0] == "confirmed"
    assert rep.verdict(lo, hi)[0] == "contradicted"
    noisy = np.array([0.0, 100.0, 20.0, 80.0, 50.0])
    assert rep.verdict(noisy, lo + 1)[0] == "inconclusive"  # d well inside 2 se
    # about-equal: confirmed only when close in absolute terms, not merely noisy
    assert rep.verdict(lo + 0.1, lo, "~")[0] == "confirmed"
    assert rep.verdict(hi, lo, "~")[0] == "contradicted"
    assert rep.verdict(np.array([0.0, 100.0]), np.array([50.0, 51.0]), "~")[0] == "inconclusive"
    assert rep.verdict(np.array([1.0, np.nan]), lo)[0] == "missing"


def test_thesis_numbers_match_the_issue_and_the_ratio_columns():
    data = catalogue.thesis_data()
    t42 = {r["env"]: r["values"] for r in catalogue.thesis_table(data, "4.2")["row"]}
    envs = ("hopper", "walker2d", "halfcheetah", "ant", "humanoid")
    assert [t42[e]["aqe"] for e in envs] == [3345, 2150, 6378, 4153, 3973]  # as the issue quotes them
    assert [t42[e]["sac"] for e in envs] == [1456, 501, 3055, 2107, 1094]
    assert [r["at"] for r in catalogue.thesis_table(data, "4.2")["row"]] == [100_000] * 3 + [250_000] * 2
    # the thesis' own summary of Table 4.2: AQE is 2.86x SAC on average
    assert np.mean([t42[e]["aqe"] / t42[e]["sac"] for e in envs]) == pytest.approx(2.86, abs=0.01)
    t51 = catalogue.thesis_table(data, "5.1")["row"]
    assert len(t51) == 22
    hop = next(r for r in t51 if (r["batch"], r["env"], r["b"]) == ("ddpg-sigma0.1", "hopper", 1))
    assert hop["values"]["bail"] == [2173, 291] and hop["values"]["bcq"] == [1219, 114]


def _check_resolves(jobs, preset):
    from mjxrl.offline.config import resolve as resolve_offline

    parser = build_parser()
    for j in jobs:
        args = parser.parse_args([*j.argv, "--out", j.out])
        if j.kind in ("train", "sweep", "dataset"):
            cfg = resolve(args.env, args.algo, sets=[*args.set, f"train.num_env_steps={args.steps}"])
            assert cfg.env.physics_preset == preset
        if j.kind == "offline":  # e.g. BAIL's envelope epochs must stay below a scaled run's epochs
            resolve_offline(args.algo, args.set, seeds=args.seeds, epochs=args.epochs, dataset=args.dataset)


@pytest.mark.parametrize("scale", [1.0, 0.01])
def test_every_planned_command_parses_and_resolves(scale):
    """Every job is a valid mjxrl command line whose config resolves, at the thesis' scale and at
    the smoke scale."""
    jobs = [
        j for js in runner.plan(list(catalogue.COMPARISONS), runner.Options(scale=scale)).values() for j in js
    ]
    assert len({j.name for j in jobs}) == len(jobs) and len({j.out for j in jobs}) == len(jobs)
    _check_resolves(jobs, "faithful")
    if scale != 1.0:
        return
    steps = {j.name: int(j.argv[j.argv.index("--steps") + 1]) for j in jobs if j.kind == "train"}
    assert steps["aqe-mujoco/hopper-aqe"] == 100_000 and steps["aqe-mujoco/ant-sac"] == 250_000
    assert steps["aqe-dmc/cheetah-run-aqe"] == 100_000
    # the offline jobs read the datasets their generation job writes (B1, B2 = its seeds 0, 1)
    gen = next(j for j in jobs if j.name == "offline/hopper-sac")
    readers = [j for j in jobs if gen.name in j.needs]
    data = {j.argv[j.argv.index("--dataset") + 1] for j in readers}
    assert data == {gen.out.replace("-v0", "-seed0-v0"), gen.out.replace("-v0", "-seed1-v0")}


def test_plan_errors_and_refusal(tmp_path):
    with pytest.raises(runner.ReproduceError, match="unknown comparison nope; valid: sop"):
        runner.plan(["nope"], runner.Options())
    with pytest.raises(runner.ReproduceError, match="--envs ant: not an env of qbias; valid: hopper"):
        runner.plan(["qbias"], runner.Options(envs=("ant",)))
    with pytest.raises(runner.ReproduceError, match="--scale 2"):
        runner.plan(["qbias"], runner.Options(scale=2))
    with pytest.raises(
        runner.ReproduceError, match="--algos nope: not an algo of offline; valid: bail, bc, bcq"
    ):
        runner.plan(["offline"], runner.Options(algos=("nope",)))
    only = runner.plan(["offline"], runner.Options(envs=("hopper",), algos=("bail",)))["offline"]
    assert {j.kind for j in only} == {"dataset", "offline"} and len(only) == 3 + 3 * 2  # gens kept
    root = str(tmp_path / "r")
    runner.record_plan(root, ["qbias"], runner.Options(scale=0.01))
    before = open(os.path.join(root, runner.PLAN_FILE)).read()
    with pytest.raises(runner.ReproduceError, match="planned with --scale 0.01 --seeds 5"):
        runner.record_plan(root, ["qbias"], runner.Options(scale=0.02))
    assert open(os.path.join(root, runner.PLAN_FILE)).read() == before
    runner.record_plan(root, ["sop"], runner.Options(scale=0.01))  # same options: the plan grows
    assert json.load(open(os.path.join(root, runner.PLAN_FILE)))["comparisons"] == ["qbias", "sop"]
    assert runner.Options().comparable() == []
    assert "3 seeds" in " ".join(runner.Options(seeds=3).comparable())


def _fake_run(root, job, values_by_seed, at):
    """A run directory with one evaluation per seed at ``at`` (the table comparisons read that)."""
    out = os.path.join(root, job.out)
    os.makedirs(out)
    env, algo = job.argv[job.argv.index("--env") + 1], job.argv[job.argv.index("--algo") + 1]
    json.dump({"env": {"name": env}, "algo": {"name": algo}}, open(os.path.join(out, "config.json"), "w"))
    with open(os.path.join(out, "eval.csv"), "w") as f:
        f.write("seed,env_steps,return_mean\n")
        for s, v in enumerate(values_by_seed):
            f.write(f"{s},{at // 2},0\n{s},{at},{v}\n")


def test_report_verdicts_from_run_directories(tmp_path):
    """Table 4.2 on hopper: AQE (3345) above SAC, TQC, REDQ in the thesis. Fake runs where AQE beats
    SAC clearly, loses clearly to TQC and ties REDQ within noise give those three verdicts."""
    root = str(tmp_path / "r")
    o = runner.Options(envs=("hopper",))
    jobs = runner.record_plan(root, ["aqe-mujoco"], o)["aqe-mujoco"]
    by = {j.name.split("-", 2)[-1]: j for j in jobs}
    assert set(by) == {"sac", "tqc", "redq", "aqe"}
    base = np.array([0.0, 10, 20, 30, 40])
    for algo, level in (("aqe", 3000), ("sac", 1000), ("tqc", 5000), ("redq", 2990)):
        _fake_run(root, by[algo], level + base, 100_000)
    text = rep.report(root)
    rows = {
        line.split(" | ")[0].lstrip("| "): line.split(" | ")[1]
        for line in text.splitlines()
        if line.startswith("| hopper: ")
    }
    assert rows["hopper: aqe > sac at 100,000 (thesis 3345 vs 1456)"] == "confirmed"
    assert rows["hopper: aqe > tqc at 100,000 (thesis 3345 vs 1807)"] == "contradicted"
    assert rows["hopper: aqe > redq at 100,000 (thesis 3345 vs 2747)"] == "inconclusive"
    assert "3020 ± 14 (5)" in text and "| 3345 |" in text  # ours (mean ± std (n)) next to the thesis
    # a subset of the algos: the claims about the others are "missing", the rest unchanged
    root3 = str(tmp_path / "r3")
    jobs3 = runner.record_plan(root3, ["aqe-mujoco"], runner.Options(envs=("hopper",), algos=("sac", "aqe")))
    assert [j.name for j in jobs3["aqe-mujoco"]] == ["aqe-mujoco/hopper-sac", "aqe-mujoco/hopper-aqe"]
    for algo, level in (("aqe", 3000), ("sac", 1000)):
        _fake_run(root3, by[algo], level + base, 100_000)
    text3 = rep.report(root3)
    assert "| hopper: aqe > sac at 100,000 (thesis 3345 vs 1456) | confirmed |" in text3
    assert "| hopper: aqe > tqc at 100,000 (thesis 3345 vs 1807) | missing |" in text3
    # fewer seeds than the thesis: the same statistics, every verdict "not comparable"
    root2 = str(tmp_path / "r2")
    jobs2 = runner.record_plan(root2, ["aqe-mujoco"], runner.Options(envs=("hopper",), seeds=3))["aqe-mujoco"]
    for j in jobs2:
        _fake_run(root2, j, [1.0, 2.0, 3.0], 100_000)
    text2 = rep.report(root2)
    assert "3 seeds, the thesis uses 5" in text2
    assert "| confirmed |" not in text2 and "| not comparable |" in text2


def test_runner_budget_stop_and_resume(tmp_path, monkeypatch):
    """A budget that runs out mid-job stops it (SIGTERM) and says so (75); the same command then
    finishes it, and the run equals an uninterrupted one's length with no duplicated rows."""
    job = runner.Job(
        "tiny/point-sop",
        "train",
        ("train", "--env", "point", "--algo", "sop", "--seeds", "2", "--steps", "2000", "--quiet"),
        "runs/tiny/point-sop",
        env_steps=4000,
    )
    comp = catalogue.Comparison("tiny", "tiny", "tiny", "nowhere", ("point",))
    monkeypatch.setitem(catalogue.COMPARISONS, "tiny", comp)
    monkeypatch.setitem(runner.PLANNERS, "tiny", lambda comp, o, envs: [job])
    monkeypatch.setattr(runner, "MIN_START_S", 0.0)
    monkeypatch.setattr(runner, "device_name", lambda: "cpu test")
    root = str(tmp_path / "r")
    lines = []
    o = runner.Options(seeds=2)
    assert runner.run(root, ["tiny"], o, budget_s=3.0, log=lines.append) == 75
    ledger = json.load(open(os.path.join(root, runner.LEDGER_FILE)))["jobs"]["tiny/point-sop"]
    assert ledger["status"] == "partial" and ledger["attempts"] == 1
    assert runner.run(root, ["tiny"], o, log=lines.append) == 0
    ledger = json.load(open(os.path.join(root, runner.LEDGER_FILE)))["jobs"]["tiny/point-sop"]
    assert ledger["status"] == "done" and ledger["attempts"] == 2 and ledger["devices"] == ["cpu test"]
    rows = open(os.path.join(root, job.out, "eval.csv")).read().splitlines()[1:]
    assert len(rows) == len(set(rows)) == 2 * 2  # 2 seeds x evaluations at 1000, 2000
    assert runner.run(root, ["tiny"], o, log=lines.append) == 0  # nothing left to do
    assert json.load(open(os.path.join(root, runner.LEDGER_FILE)))["jobs"]["tiny/point-sop"]["attempts"] == 2


def test_cli(tmp_path, capsys):
    from mjxrl.cli import main

    assert main(["reproduce", "list", "qbias", "--commands"]) == 0
    out = capsys.readouterr().out
    assert "qbias: AQE ablation" in out and "--grid algo.keep_k=4,10,16,20" in out
    assert main(["reproduce", "run", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "unknown comparison nope; valid: sop, ere" in capsys.readouterr().err
    assert main(["reproduce", "run", "qbias", "--out", str(tmp_path / "x"), "--physics", "slow"]) == 2
    assert "--physics 'slow'; valid: faithful, fast, brax" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # nothing was written for bad input
    assert main(["reproduce", "report", str(tmp_path)]) == 2
    assert "has no plan.json" in capsys.readouterr().err
