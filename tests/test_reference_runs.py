"""Refactor safety net: small runs whose results were recorded before a refactor must not change.

``tests/reference/runs.json`` holds, for the same seeds on the CPU backend and this suite's XLA
flags (tests/conftest.py):

- for every algo preset, a digest of its learner after a few gradient updates on fixed batches
  (the deterministic action, the Q estimate and the Q-bias policy's sample at fixed observations:
  numbers that any change to the update, targets, reductions or networks moves), bit for bit;
- for a handful of CLI runs on ``point`` (online learners, samplers, a 2x2 sweep, a generated
  dataset with BAIL and BCQ on it), the rows of their ``eval.csv`` and the learner columns of their
  ``train.csv`` (as written: 6 significant digits);
- (``-m slow``) a hopper SOP run of 2,000 env steps.

CI runs the digests and the point SAC run; the other CLI runs, the dataset, BAIL/BCQ and hopper are
``-m slow`` (CI's time budget). Run everything before and after a refactor.

The digests only hold for the jax/jaxlib/mujoco/flax/optax/numpy versions they were recorded with (XLA may order
float operations differently in another release), so with other versions these tests skip and say
so. To record them again, on purpose, in one process (after a change that is MEANT to change
results, stating why in the commit):
``MJXRL_RECORD_REFERENCE=1 pytest -n 0 tests/test_reference_runs.py -m 'slow or not slow'``.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import algos, cli, config

REFERENCE = Path(__file__).with_name("reference") / "runs.json"
RECORD = os.environ.get("MJXRL_RECORD_REFERENCE") == "1"
TINY = ["algo.hidden_sizes=[32,32]", "algo.critic_hidden_sizes=[]"]


def versions() -> dict[str, str]:
    import flax
    import jaxlib
    import mujoco
    import optax

    # (optax and flax too: another release's Adam or initialisers may round differently)
    mods = {"jax": jax, "jaxlib": jaxlib, "mujoco": mujoco, "flax": flax, "optax": optax, "numpy": np}
    return {name: m.__version__ for name, m in mods.items()}


def _load() -> dict:
    return json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}


def check(name: str, value) -> None:
    """Assert ``value`` equals the recorded reference ``name`` (or record it)."""
    value = json.loads(json.dumps(value))  # the JSON round trip the stored value went through
    if RECORD:
        data = _load()
        data["versions"] = versions()
        data.setdefault("runs", {})[name] = value
        REFERENCE.parent.mkdir(exist_ok=True)
        REFERENCE.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        return
    data = _load()
    if data.get("versions") != versions():
        pytest.skip(f"reference recorded with {data.get('versions')}, this is {versions()}")
    if name not in data.get("runs", {}):
        pytest.fail(f"no reference recorded for {name!r} (MJXRL_RECORD_REFERENCE=1 records it)")
    assert value == data["runs"][name], f"{name}: results differ from the recorded reference"


def _floats(x) -> list[float]:
    return [float(v) for v in np.asarray(x, np.float64).ravel()]


@pytest.mark.parametrize("algo", algos.list_algos())
def test_learner_update_digest_matches_reference(algo):
    """Each preset's learner, 4 updates on fixed point-task batches (actor steps as its policy
    delay says): act, Q and the Q-bias policy sample at fixed observations, bit for bit."""
    from mjxrl.envs import make as make_env

    sets = TINY
    if config.resolve("point", algo).algo.num_critics > 2:  # a small ensemble of the same kind
        sets = [*TINY, "algo.num_critics=3", "algo.keep_k=4", "algo.tqc_drop=1"]
        sets += ["algo.critic_heads=3"] if config.resolve("point", algo).algo.critic_heads > 1 else []
    cfg = config.resolve("point", algo, sets=sets)
    env = make_env(cfg.env.name)
    learner = algos.make(cfg.algo, algos.ActionSpace.from_env(env))
    obs_dim, act_dim = env.observation_size, env.action_size
    key = jax.random.PRNGKey(7)
    k_init, k_data, k_upd, k_obs = jax.random.split(key, 4)
    ls = learner.init(k_init, jnp.zeros(obs_dim), jnp.zeros(act_dim))

    from mjxrl.types import Sample, Transition

    def batch(k):
        ko, ka, kr, kn, kd = jax.random.split(k, 5)
        n = 16
        t = Transition(
            obs=jax.random.normal(ko, (n, obs_dim)),
            action=jax.random.uniform(ka, (n, act_dim), minval=-1.0, maxval=1.0),
            reward=jax.random.normal(kr, (n,)),
            next_obs=jax.random.normal(kn, (n, obs_dim)),
            discount=(jax.random.uniform(kd, (n,)) > 0.1).astype(jnp.float32),
        )
        return Sample(t, jnp.arange(n, dtype=jnp.int32), jnp.ones(n))

    update = jax.jit(learner.update, static_argnums=3)
    losses = []
    for i in range(4):
        do_actor = (i + 1) % learner.policy_delay == 0
        ls, metrics, td_abs = update(
            ls, batch(jax.random.fold_in(k_data, i)), jax.random.fold_in(k_upd, i), do_actor
        )
        losses.append(float(metrics["critic_loss"]))
        losses += _floats(td_abs[:4])
    probe = jax.random.normal(k_obs, (5, obs_dim))
    action = learner.act(ls, probe)
    sample, ent = learner.policy_sample(ls, probe, jax.random.PRNGKey(3))
    digest = {
        "losses": losses,
        "act": _floats(action),
        "q": _floats(learner.q_value(ls, probe, action)),
        "sample": _floats(sample),
        "entropy_term": _floats(ent),
        "explore": _floats(learner.explore(ls, probe, jax.random.PRNGKey(4))[0]),
    }
    check(f"learner/{algo}", digest)


def read_csv(path: Path, drop=("time", "wall", "sps", "per_s", "elapsed", "compile")) -> list[dict]:
    """A run file's rows, without its timing columns (which no two runs share)."""
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in r.items() if not any(d in k for d in drop)} for r in rows]


def run_cli(args: list[str]) -> None:
    assert cli.main([*args, "--quiet"]) == 0, args


POINT = [
    "--env", "point", "--seeds", "2", "--steps", "1500",
    "--set", "train.log_interval=500", "--set", "train.eval_interval=500",
    "--set", "train.eval_episodes=2", "--set", "train.qbias_episodes=1",
    "--set", "algo.hidden_sizes=[32,32]", "--set", "buffer.capacity=2000",
]  # fmt: skip

ONLINE = {
    "point-sac": ["--algo", "sac"],
    "point-aqe": ["--algo", "aqe", "--set", "algo.critic_hidden_sizes=[]", "--set", "algo.utd_ratio=2"],
    "point-td3": ["--algo", "td3"],
    "point-sop-ere": ["--algo", "sop-ere", "--set", "buffer.ere_c_min=100"],
    "point-sop-per": ["--algo", "sop-per"],
    "point-tqc": ["--algo", "tqc", "--set", "algo.critic_hidden_sizes=[]", "--set", "algo.critic_heads=5",
                  "--set", "algo.num_critics=2"],
}  # fmt: skip


#: In CI (not slow): one online run; the rest with ``-m slow`` (the learner digests cover every update).
CI_ONLINE = {"point-sac"}


@pytest.mark.parametrize(
    "name", [n if n in CI_ONLINE else pytest.param(n, marks=pytest.mark.slow) for n in sorted(ONLINE)]
)
def test_online_run_matches_reference(name, tmp_path):
    run_cli(["train", *POINT, *ONLINE[name], "--out", str(tmp_path / name)])
    check(f"train/{name}", {f: read_csv(tmp_path / name / f) for f in ("eval.csv", "train.csv")})


@pytest.mark.slow
def test_sweep_matches_reference(tmp_path):
    """A 2x2 sweep: two learning rates (one vmapped program) x two seeds."""
    out = tmp_path / "sweep"
    run_cli(["sweep", *POINT, "--algo", "sac", "--grid", "algo.actor_lr=1e-3,3e-4", "--out", str(out)])
    check("sweep/point-sac-lr", {f: read_csv(out / f) for f in ("eval.csv", "train.csv")})


@pytest.fixture(scope="module")
def point_data(tmp_path_factory) -> Path:
    """A training-batch dataset (the replay stream of the BCQ authors' DDPG) on point, 2,000 rows."""
    out = tmp_path_factory.mktemp("data") / "point-ddpg-v0.hdf5"
    run_cli([
        "dataset", "generate", "--kind", "training", "--env", "point", "--algo", "ddpg-bcq",
        "--seeds", "1", "--steps", "2000", "--out", str(out),
        "--set", "algo.hidden_sizes=[32,32]", "--set", "train.log_interval=500",
    ])  # fmt: skip
    return out


OFFLINE = {
    "bail": [
        "--set",
        "algo.envelope_hidden_sizes=[32,32]",
        "--set",
        "algo.hidden_sizes=[32,32]",
        "--set",
        "algo.envelope_epochs=1",
    ],
    "bcq": [
        "--set",
        "algo.vae_hidden_sizes=[32,32]",
        "--set",
        "algo.critic_hidden_sizes=[32,32]",
        "--set",
        "algo.actor_hidden_sizes=[32,32]",
    ],
}


@pytest.mark.slow
@pytest.mark.parametrize("algo", sorted(OFFLINE))
def test_offline_run_matches_reference(algo, point_data, tmp_path):
    out = tmp_path / algo
    run_cli([
        "offline", "--dataset", str(point_data), "--algo", algo, "--seeds", "2", "--epochs", "2",
        "--set", "eval_episodes=2", "--set", "batch_size=50", *OFFLINE[algo], "--out", str(out),
    ])  # fmt: skip
    check(f"offline/{algo}", {f: read_csv(out / f) for f in ("eval.csv", "train.csv")})


@pytest.mark.slow
def test_generated_dataset_matches_reference(point_data):
    import h5py

    with h5py.File(point_data) as h:
        rows = {k: _floats(np.asarray(h[k])[::97]) for k in ("observations", "actions", "rewards")}
    check("dataset/point-ddpg", rows)


@pytest.mark.slow
def test_hopper_sop_matches_reference(tmp_path):
    out = tmp_path / "hopper"
    run_cli([
        "train", "--env", "hopper", "--algo", "sop", "--seeds", "2", "--steps", "2000",
        "--set", "train.log_interval=500", "--set", "train.eval_interval=1000",
        "--set", "train.eval_episodes=2", "--set", "train.qbias_episodes=1",
        "--set", "algo.warmup_steps=1000", "--set", "algo.update_after=1000",
        "--set", "buffer.capacity=4000", "--out", str(out),
    ])  # fmt: skip
    check("train/hopper-sop", {f: read_csv(out / f) for f in ("eval.csv", "train.csv")})
