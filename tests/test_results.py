"""plot/table on synthetic run directories with known curves: values, ratios, files, exit-2 errors."""

import csv
import json
import math

import numpy as np
import pytest

from mjxrl import results
from mjxrl.cli import main
from mjxrl.logging import EVAL_COLUMNS

STEPS = [1000 * k for k in range(1, 11)]  # evaluations at 1k ... 10k env steps
SEEDS = [0, 1, 2]


def sac_return(seed: int, step: int) -> float:
    """sac: seed s has return (100 + 50 s) * k at k thousand env steps -> mean 150 k."""
    return (100.0 + 50.0 * seed) * step / 1000


def write_run(path, algo, ret, env="point", algo_cfg=None, seed0=0, train_metrics=("alpha", "mu_abs_mean")):
    """A run directory as `mjxrl train` writes it, with eval returns ``ret(seed, step)``."""
    path.mkdir(parents=True)
    cfg = {
        "env": {"name": env, "num_envs": 1},
        "algo": {"name": algo, "actor_lr": 0.0003, **(algo_cfg or {})},
        "train": {"seed": seed0, "num_seeds": len(SEEDS), "num_env_steps": STEPS[-1]},
    }
    (path / "config.json").write_text(json.dumps(cfg))
    with open(path / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(EVAL_COLUMNS)
        for step in STEPS:
            for s in SEEDS:
                r = ret(s, step)
                row = {"seed": seed0 + s, "env_steps": step, "return_mean": r, "return_std": 1.0}
                row.update(return_min=r - 1, return_max=r + 1, length_mean=50, wall_time_s=step / 100)
                w.writerow([row.get(c, "nan") for c in EVAL_COLUMNS])  # q_bias_* etc. as nan
    with open(path / "train.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "env_steps", *train_metrics, "env_steps_per_s", "wall_time_s"])
        for step in STEPS:
            for s in SEEDS:
                # alpha of seed s at step: 1 / (s + 1); the first chunk has no updates yet (nan)
                vals = ["nan" if step == STEPS[0] else 1.0 / (s + 1) for _ in train_metrics]
                w.writerow([seed0 + s, step, *vals, 1000.0, step / 100])
    return path


@pytest.fixture
def two_algos(tmp_path):
    sac = write_run(tmp_path / "sac", "sac", sac_return)
    sop = write_run(tmp_path / "sop", "sop", lambda s, t: 2 * sac_return(s, t))
    return str(sac), str(sop)


def read_csv_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_mean_std_over_seeds(two_algos):
    (sac, sop) = results.curves(results.load_runs(two_algos), "return_mean")
    assert (sac.label, sop.label) == ("sac", "sop")
    np.testing.assert_array_equal(sac.steps, STEPS)
    np.testing.assert_allclose(sac.mean, [150.0 * k for k in range(1, 11)])
    # population std of (100, 150, 200) k = k * sqrt(5000 / 3)
    np.testing.assert_allclose(sac.std, [k * math.sqrt(5000 / 3) for k in range(1, 11)])
    np.testing.assert_allclose(sop.mean, 2 * sac.mean)
    assert list(sac.n) == [3] * 10


def test_train_metric_skips_nan_rows(two_algos):
    (sac, _) = results.curves(results.load_runs(two_algos), "alpha")
    assert math.isnan(sac.mean[0]) and sac.n[0] == 0  # no updates in the first chunk
    np.testing.assert_allclose(sac.mean[1:], (1 + 1 / 2 + 1 / 3) / 3)


def test_efficiency_table_finds_first_step(two_algos, tmp_path, capsys):
    out = tmp_path / "eff.csv"
    argv = ["table", *two_algos, "--kind", "efficiency", "--threshold", "500", "--baseline", "sac"]
    assert main([*argv, "--out", str(out)]) == 0
    rows = read_csv_rows(out)
    assert [r["algo"] for r in rows] == ["sac", "sop"]
    sac, sop = rows
    # mean curve 150 k reaches 500 at k = 4; seeds 100 k, 150 k, 200 k at k = 5, 4, 3
    assert float(sac["steps_mean_curve"]) == 4000
    assert sac["steps_per_seed"] == "5000;4000;3000"
    assert sac["seeds_reached"] == "3/3"
    # sop: mean 300 k reaches 500 at k = 2; seeds 200 k, 300 k, 400 k at k = 3, 2, 2
    assert float(sop["steps_mean_curve"]) == 2000
    assert sop["steps_per_seed"] == "3000;2000;2000"
    assert float(sac["ratio_vs_sac"]) == 1.0 and float(sop["ratio_vs_sac"]) == 0.5

    assert main(argv) == 0  # Markdown on stdout
    md = capsys.readouterr().out
    assert "| point | sac | 3 | 4,000 | 5,000, 4,000, 3,000 | 3/3 | 1.00 |" in md
    assert "| point | sop | 3 | 2,000 | 3,000, 2,000, 2,000 | 3/3 | 0.50 |" in md


def test_efficiency_not_reached(two_algos, tmp_path):
    table = results.efficiency_table(results.load_runs(two_algos), threshold=2500)
    sac, sop = table.rows
    assert math.isnan(sac["steps_mean_curve"]) and sac["seeds_reached"] == "0/3"
    # sop: mean 300 k reaches 2500 at k = 9; seed 0 (200 k) never; seeds 1, 2 at k = 9, 7
    assert sop["steps_mean_curve"] == 9000 and sop["seeds_reached"] == "2/3"
    assert "| point | sac | 3 | — | —, —, — | 0/3 |" in results.to_markdown(table)
    assert results.to_csv(table).splitlines()[1] == "point,sac,3,,;;,0/3"


def test_late_and_early_tables(two_algos, tmp_path):
    out = tmp_path / "late.csv"
    assert main(["table", *two_algos, "--kind", "late", "--baseline", "sac", "--out", str(out)]) == 0
    sac, sop = read_csv_rows(out)
    assert sac["eval_env_steps"] == "10000"  # default: the last evaluation all runs have
    assert float(sac["return_mean_mean"]) == pytest.approx(1500.0)
    assert float(sac["return_mean_std"]) == pytest.approx(10 * math.sqrt(5000 / 3))
    assert float(sop["return_mean_mean"]) == pytest.approx(3000.0)
    assert float(sop["ratio_vs_sac"]) == pytest.approx(2.0)

    # --at between evaluations: the nearest evaluation at or before it (4000) is used
    table = results.make_table(results.load_runs(two_algos), "early", at=4500)
    sac = table.rows[0]
    assert sac["eval_env_steps"] == "4000"
    assert sac["return_mean"] == pytest.approx((600.0, 4 * math.sqrt(5000 / 3)))
    md = results.to_markdown(table)
    assert "| point | sac | 3 | 4000 | 600.0 ± 163.3 |" in md
    # before the first evaluation: no value, said so
    table = results.make_table(results.load_runs(two_algos), "early", at=500)
    assert math.isnan(table.rows[0]["return_mean"][0])
    assert "3 of 3 seeds have no evaluation at or before 500" in " ".join(table.notes)


def test_sweep_points_and_pooled_seeds(tmp_path):
    a = write_run(tmp_path / "a", "sac", sac_return)
    b = write_run(tmp_path / "b", "sac", sac_return, seed0=3)  # same config, other seeds: pooled
    c = write_run(tmp_path / "c", "sac", lambda s, t: sac_return(s, t) + 1000, algo_cfg={"actor_lr": 0.001})
    groups = results.group_runs(results.load_runs([str(a), str(b), str(c)]))
    assert [g.label for g in groups] == ["sac (algo.actor_lr=0.0003)", "sac (algo.actor_lr=0.001)"]
    assert [len(g.seeds("eval")) for g in groups] == [6, 3]
    cs = results.curves(results.load_runs([str(a), str(b), str(c)]), "return_mean")
    np.testing.assert_allclose(cs[1].mean - cs[0].mean, 1000.0)
    table = results.make_table(
        results.load_runs([str(a), str(c)]), "late", baseline="sac (algo.actor_lr=0.0003)"
    )
    assert table.rows[1]["ratio_vs_sac (algo.actor_lr=0.0003)"] == pytest.approx(2500 / 1500)


@pytest.mark.parametrize("ext, magic", [(".png", b"\x89PNG\r\n\x1a\n"), (".svg", b"<svg")])
def test_plot_writes_figure(two_algos, tmp_path, capsys, ext, magic):
    out = tmp_path / "figs" / f"curves{ext}"
    assert main(["plot", *two_algos, "--metric", "return_mean,alpha,mu_abs_mean", "--out", str(out)]) == 0
    data = out.read_bytes()
    assert magic in data[:400] and len(data) > 1000
    if ext == ".png":  # 3 metric rows x 1 env at 100 dpi: 460 x 960 pixels
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        assert (width, height) == (460, 960)
    assert capsys.readouterr().out.strip() == str(out)


def test_bad_inputs_exit_2(two_algos, tmp_path, capsys):
    sac, _ = two_algos
    no_eval = write_run(tmp_path / "no_eval", "sac", sac_return)
    (no_eval / "eval.csv").unlink()
    corrupt = write_run(tmp_path / "corrupt", "sac", sac_return)
    with open(corrupt / "eval.csv", "a") as f:
        f.write("0,11000,abc" + ",1" * (len(EVAL_COLUMNS) - 3) + "\n")
    no_cfg = tmp_path / "no_cfg"
    no_cfg.mkdir()
    truncated = write_run(tmp_path / "truncated", "sac", sac_return)
    with open(truncated / "eval.csv", "a") as f:
        f.write("0,11000,5\n")
    cases = [
        (["table", str(no_eval), "--kind", "late"], f"run directory {no_eval} has no eval.csv"),
        (["plot", str(no_eval)], f"run directory {no_eval} has no eval.csv"),
        (["table", str(corrupt), "--kind", "late"], "line 32: return_mean='abc' is not a number"),
        (["table", str(truncated), "--kind", "late"], f"line 32: 3 fields, expected {len(EVAL_COLUMNS)}"),
        (["plot", str(no_cfg)], f"run directory {no_cfg} has no config.json"),
        (["plot", str(tmp_path / "nope")], "does not exist"),
        (["plot", sac, "--metric", "nope"], "metric 'nope' is not a column of eval.csv or train.csv"),
        (["plot", sac, "--out", str(tmp_path / "f.jpg")], "unknown figure format '.jpg'; use .png or .svg"),
        (["table", sac, "--kind", "efficiency"], "--kind efficiency needs --threshold"),
        (["table", sac, "--kind", "late", "--baseline", "td3"], "--baseline 'td3' is not among"),
        (["table", sac, "--kind", "late", "--out", str(tmp_path / "t.txt")], "use .md or .csv"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err, (argv, err)
    assert not (tmp_path / "f.jpg").exists() and not (tmp_path / "t.txt").exists()


def test_empty_eval_file(tmp_path, capsys):
    run = write_run(tmp_path / "fresh", "sac", sac_return)
    (run / "eval.csv").write_text(",".join(EVAL_COLUMNS) + "\n")  # killed before the first evaluation
    assert main(["table", str(run), "--kind", "late"]) == 2
    assert f"eval.csv of run directory {run} has no rows yet" in capsys.readouterr().err


def test_progress_eta_of_a_resumed_run_counts_this_sessions_steps():
    """A run resumed at 500 of 1,100 steps that did 100 steps in 10 s has 50 s left, not 5 s."""
    import io
    import time

    from mjxrl.logging import Progress

    out = io.StringIO()
    progress = Progress(1100, 2, stream=out, start_env_steps=500)
    progress.start = time.time() - 10.0
    progress.chunk(600, 20.0)
    assert "ETA 0:00:50" in out.getvalue()
    fresh = io.StringIO()
    p0 = Progress(1100, 2, stream=fresh)
    p0.start = time.time() - 10.0
    p0.chunk(100, 20.0)
    assert "ETA 0:01:40" in fresh.getvalue()


def write_offline_run(path, algo, first_epoch, returns):
    """An `mjxrl offline` run directory, written by the offline loop's writer (``RunWriter`` with
    ``OFFLINE_LAYOUT``): evaluations every epoch from ``first_epoch`` (BAIL: after its envelope phase),
    seed s's return ``returns(s, epoch)``."""
    from mjxrl.logging import OFFLINE_LAYOUT, RunWriter

    path.mkdir(parents=True)
    config = {"algo": {"name": algo}, "env": {"name": "hopper"}, "offline": {"seed": 0, "seeds": 2}}
    writer = RunWriter(str(path), labels=[{"seed": 0}, {"seed": 1}], config=config, layout=OFFLINE_LAYOUT)
    for epoch in range(first_epoch, 11):
        ret = np.array([[returns(s, epoch)] * 3 for s in (0, 1)])
        writer.eval_row((float(epoch), 10 * epoch), {"returns": ret, "lengths": np.ones((2, 3))})
        writer.train_row((float(epoch), 10 * epoch), {"policy_loss": np.array([1.0, 2.0])}, 100.0)
    writer.close()
    return path


def test_offline_runs_plot_over_epochs_and_are_kept_apart_from_online_ones(two_algos, tmp_path, capsys):
    bail = write_offline_run(tmp_path / "bail", "bail", 5, lambda s, e: 100.0 * e + s)
    bc = write_offline_run(tmp_path / "bc", "bc", 1, lambda s, e: 10.0 * e)
    by_algo = {c.algo: c for c in results.curves(results.load_runs([str(bail), str(bc)]), "return_mean")}
    assert by_algo["bail"].x == "epoch" and by_algo["bail"].steps.tolist() == [5, 6, 7, 8, 9, 10]
    np.testing.assert_allclose(by_algo["bail"].mean, [100.0 * e + 0.5 for e in range(5, 11)])
    assert by_algo["bc"].steps.tolist() == list(range(1, 11))
    out = tmp_path / "offline.svg"
    assert main(["plot", str(bail), str(bc), "--metric", "return_mean,policy_loss", "--out", str(out)]) == 0
    svg = out.read_text()  # matplotlib writes each text as a comment beside its glyph paths
    assert svg.count("<!-- epochs -->") == 2 and "<!-- env steps -->" not in svg  # both panels' x axis
    capsys.readouterr()
    assert main(["plot", str(bail), two_algos[0], "--out", str(tmp_path / "mixed.png")]) == 2
    assert "cannot put online runs" in capsys.readouterr().err
    assert main(["table", str(bail), "--kind", "late"]) == 2
    assert "is an `mjxrl offline` run" in capsys.readouterr().err
