"""The policy API (mjxrl.policy), `mjxrl eval` and `mjxrl export` (mjxrl.export): loading one seed's
policy, scoring a checkpoint with the run's own evaluation program and keys (the final checkpoint
reproduces the run's own last eval.csv rows), and a numpy-only forward pass that matches the JAX
policy."""

import csv
import inspect
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import algos, checkpoint, export, policy, render
from mjxrl import trainer as train
from mjxrl.cli import main
from mjxrl.config import resolve, to_json
from mjxrl.logging import _fmt
from mjxrl.offline import generate
from mjxrl.types import TrainState

TINY = ["--set", "algo.hidden_sizes=[16,16]", "--set", "train.eval_episodes=2"]
#: eval.csv's columns that `mjxrl eval` reproduces.
STATS = ("return_mean", "return_std", "return_min", "return_max", "length_mean", "q_bias_mean", "q_bias_std")
FAST_COMPILE = {"xla_backend_optimization_level": 0}


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """A tiny trained SAC point run: 2 seeds, 1000 env steps, evaluations (and checkpoints) at 500
    and 1000 env steps, i.e. evaluation indices 1 and 2. Returns (run dir, eval.csv rows)."""
    out = str(tmp_path_factory.mktemp("policy") / "sac")
    argv = ["train", "--env", "point", "--algo", "sac", "--seeds", "2", "--steps", "1000", "--out", out]
    sets = ["--set", "train.eval_interval=500", "--set", "train.checkpoint_interval=500"]
    assert main([*argv, "--quiet", *TINY, *sets]) == 0
    with open(os.path.join(out, "eval.csv")) as f:
        rows = list(csv.DictReader(f))
    return out, rows


def fake_run(run_dir, algo, seeds=2, steps=500, sets=()):
    """A run directory whose one checkpoint holds freshly initialised learners (what load reads):
    config.json and checkpoints/step_N with the state's learner part, without training."""
    cfg = resolve("point", algo, sets=["algo.hidden_sizes=[16,16]", f"train.num_seeds={seeds}", *sets])
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        f.write(to_json(cfg))
    c = train.build(cfg)
    obs, action = jnp.zeros(c.env.observation_size), jnp.zeros(c.space.low.shape)
    init = jax.jit(jax.vmap(lambda key: c.algo.init(key, obs, action)), compiler_options=FAST_COMPILE)
    learners = init(jax.random.split(jax.random.PRNGKey(7), seeds))
    checkpoint.save(run_dir, TrainState(None, None, learners, None, None), cfg, 1, steps)
    return cfg, c, learners


def csv_rows(rows, env_steps):
    return {int(r["seed"]): r for r in rows if int(r["env_steps"]) == env_steps}


# --------------------------------------------------------------------------------- mjxrl eval


def test_eval_reproduces_the_runs_own_eval_rows(sac_run, tmp_path, capsys):
    """With the run's settings, `mjxrl eval` of a checkpoint scores it on the keys of the run's own
    evaluation at that env step: the final checkpoint gives the last eval.csv rows, the 500-step
    checkpoint the first, to eval.csv's precision (6 significant digits; every column, Q-bias too)."""
    run, rows = sac_run
    for step, index in ((1000, 2), (500, 1)):
        out = tmp_path / f"eval{step}.json"
        flags = ["--checkpoint", str(step)] if step != 1000 else []
        assert main(["eval", run, *flags, "--json", str(out)]) == 0
        table = capsys.readouterr().out
        res = json.loads(out.read_text())
        assert (res["env_steps"], res["eval_index"], res["episodes"]) == (step, index, 2)
        assert res["same_as_run_eval"] and res["policy"] == "deterministic"
        expected = csv_rows(rows, step)
        assert [s["seed"] for s in res["seeds"]] == [0, 1] == sorted(expected)
        for s in res["seeds"]:
            assert {k: _fmt(s[k]) for k in STATS} == {k: expected[s["seed"]][k] for k in STATS}
            assert len(s["returns"]) == 2 and np.mean(s["returns"]) == pytest.approx(s["return_mean"])
            assert f"{s['return_mean']:.4g}" in table
    # The two evaluations differ (so the match above is not a coincidence of any key).
    assert csv_rows(rows, 500)[0]["return_mean"] != csv_rows(rows, 1000)[0]["return_mean"]


def test_eval_seed_subset_episodes_and_stochastic(sac_run, tmp_path):
    run, rows = sac_run
    full = policy.evaluate(run)
    one = policy.evaluate(run, seeds=[1])
    assert [s["seed_index"] for s in one["seeds"]] == [1]
    assert one["seeds"][0] == full["seeds"][1]  # every seed is evaluated; a seed's numbers are its own
    sto = policy.evaluate(run, episodes=3, deterministic=False)
    assert sto["policy"] == "stochastic" and sto["episodes"] == 3 and not sto["same_as_run_eval"]
    assert "q_bias_mean" not in sto["seeds"][0]
    for s, d in zip(sto["seeds"], full["seeds"]):
        assert s["lengths"] == [50, 50, 50] and np.all(np.isfinite(s["returns"]))
        assert s["returns"][:2] != d["returns"]
    out = tmp_path / "e.json"
    assert main(["eval", run, "--seeds", "0", "--stochastic", "--episodes", "3", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["seeds"] == sto["seeds"][:1]  # reproducible


# -------------------------------------------------------------------------- load / load_policy


def test_load_policy_acts_as_evaluation_does(sac_run):
    """act_fn is the evaluation's action rule (``algo.act``) on the checkpoint's learner of that seed,
    read here independently by render's full-state restore; obs [O] and [B, O]; env units."""
    run, _ = sac_run
    params, act_fn = policy.load_policy(run, seed=1)
    p = policy.load(run, seed=1)
    assert (p.env_steps, p.seed_index, p.seed) == (1000, 1, 1) and p.checkpoint == checkpoint.latest(run)
    assert p.spec["layer_sizes"] == [4, 16, 16, 4] and p.spec["learner"] == "sac"
    cfg = p.cfg
    learner = render.load_checkpoint(run, cfg, 1)
    obs = jax.random.normal(jax.random.PRNGKey(0), (64, 4)) * 2.0
    c = train.build(cfg)
    expected = np.asarray(c.algo.act(learner, obs))
    got = np.asarray(jax.jit(act_fn)(params, obs))
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_allclose(np.asarray(act_fn(params, obs[3])), got[3], rtol=0, atol=1e-6)  # (matvec)
    assert np.all(got >= -1.0) and np.all(got <= 1.0)
    other, _ = policy.load_policy(run, seed=0)
    assert np.abs(np.asarray(act_fn(other, obs)) - got).max() > 1e-3  # seed 0's policy is another one

    _, sample = policy.load_policy(run, seed=1, deterministic=False)
    with pytest.raises(policy.PolicyError, match="needs|PRNG key"):
        sample(params, obs)
    drawn = np.asarray(jax.jit(sample)(params, obs, jax.random.PRNGKey(1)))
    expected = np.asarray(c.algo.explore(learner, obs, jax.random.PRNGKey(1))[0])
    np.testing.assert_array_equal(drawn, expected)
    assert np.abs(drawn - got).max() > 1e-2 and np.all(np.abs(drawn) <= 1.0)


def test_errors_say_what_is_wrong(sac_run, tmp_path, capsys):
    run, _ = sac_run
    with pytest.raises(policy.PolicyError, match="does not exist"):
        policy.load(str(tmp_path / "nope"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(policy.PolicyError, match="has no config.json"):
        policy.load(str(tmp_path / "empty"))
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "config.json").write_text(open(os.path.join(run, "config.json")).read())
    with pytest.raises(policy.PolicyError, match="no checkpoint of trained parameters"):
        policy.load(str(bare))
    with pytest.raises(policy.PolicyError, match="outside the run's 2 seed.*valid seed indices are 0 to 1"):
        policy.load(run, seed=2)
    with pytest.raises(policy.PolicyError, match=r"no checkpoint at env step 700; .*: 500, 1000"):
        policy.load(run, checkpoint=700)
    offline = tmp_path / "offline"
    offline.mkdir()
    (offline / "config.json").write_text(json.dumps({"offline": {"algo": "bail"}, "algo": {"name": "bail"}}))
    with pytest.raises(policy.PolicyError, match="is an `mjxrl offline` run.*not supported yet"):
        policy.load(str(offline))
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "sweep.json").write_text("{}")
    with pytest.raises(policy.PolicyError, match="`mjxrl sweep` directory"):
        policy.load(str(sweep))
    with pytest.raises(policy.PolicyError, match="give seed indices"):
        policy.parse_seeds("0,a")
    assert policy.parse_seeds("0-2,1,4") == [0, 1, 2, 4]

    # The commands: exit 2 with the message, nothing written.
    assert main(["eval", run, "--seeds", "5"]) == 2
    assert "valid seed indices are 0 to 1" in capsys.readouterr().err
    assert main(["eval", str(offline)]) == 2
    assert "not supported yet" in capsys.readouterr().err
    assert main(["export", run, "--out", str(tmp_path / "p.txt")]) == 2
    assert ".npz" in capsys.readouterr().err and not (tmp_path / "p.txt").exists()
    assert main(["export", run, "--out", str(tmp_path / "p.npz"), "--seed", "2"]) == 2
    assert "outside the run's 2 seed" in capsys.readouterr().err and not (tmp_path / "p.npz").exists()

    # The dataset generator's load_policy delegates, with its own flag names in the messages.
    with pytest.raises(generate.GenerationError, match=r"--policy-seed 3 is outside the run's 2 seed\(s\)"):
        generate.load_policy(run, 3)
    with pytest.raises(generate.GenerationError, match="--run .*has no config.json"):
        generate.load_policy(str(tmp_path / "empty"))
    cfg, learner, step, path = generate.load_policy(os.path.join(run, "checkpoints", f"step_{500:012d}"), 1)
    assert (step, path) == (500, os.path.join(run, "checkpoints", f"step_{500:012d}"))
    np.testing.assert_array_equal(
        jax.tree.leaves(learner.actor)[0], jax.tree.leaves(policy.load(run, 1, 500).params)[0]
    )


# ---------------------------------------------------------------------------------- export


def numpy_vs_jax(npz, act_fn, params, obs):
    np.testing.assert_allclose(
        export.numpy_policy(npz)(obs), np.asarray(act_fn(params, obs)), rtol=0, atol=1e-5
    )
    np.testing.assert_allclose(
        export.numpy_policy(npz)(obs[0]), np.asarray(act_fn(params, obs[0])), atol=1e-5
    )


def test_export_sac_run_numpy_matches_jax(sac_run, tmp_path, capsys):
    run, _ = sac_run
    npz = str(tmp_path / "sub" / "sac.npz")
    assert main(["export", run, "--out", npz, "--seed", "1", "--checkpoint", "500"]) == 0
    assert npz in capsys.readouterr().out
    spec = export.read_spec(npz)
    assert spec["source"]["env_steps"] == 500 and spec["source"]["seed_index"] == 1
    assert (spec["squash"], spec["clip"], spec["normalize_output"], spec["obs_normalizer"]) == (
        "tanh",
        False,
        None,
        None,
    )
    assert spec["layer_sizes"] == [4, 16, 16, 4] and spec["action_half"] == [1.0, 1.0]
    with np.load(npz) as data:
        assert sorted(data.files) == sorted(
            ["spec", "obs_mean", "obs_std", *[f"layer_{i}_{k}" for i in range(3) for k in ("kernel", "bias")]]
        )
        np.testing.assert_array_equal(data["obs_std"], np.ones(4, np.float32))
    params, act_fn = policy.load_policy(run, seed=1, checkpoint=500)
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(2), (256, 4)) * 3.0, np.float32)
    numpy_vs_jax(npz, act_fn, params, obs)
    other, _ = policy.load_policy(run, seed=1)  # the final checkpoint: another policy
    assert np.abs(export.numpy_policy(npz)(obs) - np.asarray(act_fn(other, obs))).max() > 1e-3


def test_export_sop_run_numpy_matches_jax_with_output_normalisation(tmp_path):
    """SOP (a deterministic actor): mu / max(mean|mu|, 1) before the squashing; observations large
    enough that the normalisation acts on some rows and not on others."""
    run = str(tmp_path / "sop")
    cfg, c, learners = fake_run(run, "sop")
    npz = str(tmp_path / "sop.npz")
    assert main(["export", run, "--out", npz]) == 0
    spec = export.read_spec(npz)
    assert spec["normalize_output"] == {"beta": 1.0} and spec["learner"] == "dpg"
    params, act_fn = policy.load_policy(run)
    scale = np.geomspace(0.1, 100.0, 512, dtype=np.float32)[:, None]  # small to large observations
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(3), (512, 4)), np.float32) * scale
    mu = np.asarray(c.algo.explore(jax.tree.map(lambda x: x[0], learners), obs, jax.random.PRNGKey(0))[1])
    g = np.abs(mu).mean(-1)
    assert (g > 1.05).mean() > 0.1 and (g < 0.95).mean() > 0.1  # both branches of the normalisation
    numpy_vs_jax(npz, act_fn, params, obs)


@pytest.mark.parametrize("algo", ["sac", "sop", "td3", "sop-ig"])
def test_numpy_forward_with_asymmetric_bounds(algo, tmp_path):
    """center/half and the clip of every actor kind, on bounds no shipped env has ([-2, 1] x [0.5, 3]):
    the numpy forward of write_npz's file equals make_act_fn's JAX action (no env is built)."""
    beta = ["algo.normalize_beta=1.2"] if algo == "sop" else []  # (the authors' 2019 cap)
    cfg = resolve("point", algo, sets=["algo.hidden_sizes=[8]", *beta])
    space = algos.ActionSpace(jnp.asarray([-2.0, 0.5]), jnp.asarray([1.0, 3.0]))
    algo_fns = algos.make(cfg.algo, space)
    learner = algo_fns.init(jax.random.PRNGKey(4), jnp.zeros(3), jnp.zeros(2))
    spec = policy.network_spec(cfg, space, 3)
    assert spec["action_center"] == [-0.5, 1.75] and spec["action_half"] == [1.5, 1.25]
    npz = str(tmp_path / "p.npz")
    export.write_npz(npz, spec, policy.actor_layers(learner.actor, spec))
    scale = np.geomspace(0.1, 100.0, 256, dtype=np.float32)[:, None]
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(5), (256, 3)), np.float32) * scale
    act_fn = policy.make_act_fn(algo_fns)
    numpy_vs_jax(npz, act_fn, learner.actor, obs)
    a = export.numpy_policy(npz)(obs)
    assert np.all(a >= np.asarray(space.low) - 1e-6) and np.all(a <= np.asarray(space.high) + 1e-6)
    if algo == "sop-ig":  # clip(mu): some actions sit on the bounds
        assert np.mean(np.isin(a, [-2.0, 1.0, 0.5, 3.0])) > 0.05


def test_numpy_policy_is_numpy_only_and_documented(sac_run, tmp_path):
    """numpy_policy runs where jax cannot be imported, and docs/api.md shows its source verbatim."""
    run, _ = sac_run
    npz = str(tmp_path / "p.npz")
    export.export_policy(run, npz, seed=0)
    source = inspect.getsource(export.numpy_policy)
    doc = open(os.path.join(os.path.dirname(__file__), "..", "docs", "api.md")).read()
    assert source in doc
    obs = np.linspace(-2, 2, 12, dtype=np.float32).reshape(3, 4)
    script = "\n".join(
        [
            "import sys",
            "sys.modules['jax'] = None  # any jax import fails",
            "import numpy as np",
            source,
            f"obs = np.asarray({obs.tolist()!r}, np.float32)",
            f"print(np.asarray(numpy_policy({npz!r})(obs)).tolist())",
        ]
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    params, act_fn = policy.load_policy(run, seed=0)
    np.testing.assert_allclose(json.loads(done.stdout), np.asarray(act_fn(params, obs)), atol=1e-5)
