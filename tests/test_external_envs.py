"""Envs from outside mjxrl's suite: ``envs.register`` (MJXRL_ENV_MODULES), ``brax:NAME``, ``playground:NAME``.

A tiny 1-D point mass written here in jnp stands for a user's env; ``brax:inverted_pendulum`` (the
smallest Brax env) for Brax's. MuJoCo Playground's adapter is checked where ``mujoco_playground``
imports (and its not-installed message everywhere).
"""

import csv
import json
import math
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mjxrl.envs import State, TrainingEnv, external

from mjxrl import envs
from mjxrl.cli import main
from mjxrl.config import ConfigError, resolve

NAME = "test-point1d"
TINY = [
    "--quiet",
    "--set", "algo.hidden_sizes=[16,16]",
    "--set", "train.eval_episodes=2",
    "--set", "train.log_interval=100",
    "--set", "train.eval_interval=200",
    "--set", "buffer.capacity=1000",
    "--set", "buffer.batch_size=32",
    "--set", "algo.warmup_steps=50",
    "--set", "algo.update_after=50",
]  # fmt: skip


class Point1D:
    """1-D point mass pushed towards a target (test env)."""

    episode_length = 25

    def __init__(self, target=0.0, terminate_above=0.0, bound=2.0):
        self.target, self.terminate_above = float(target), float(terminate_above)
        self.action_low, self.action_high = np.array([-bound], np.float32), np.array([bound], np.float32)
        self.action_size = 1

    def reset(self, key):
        x = jax.random.uniform(key, (), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(
            jnp.stack([x, zero]), jnp.stack([x, zero]), zero, zero, {"dist": zero}, {"t": jnp.int32(0)}
        )

    def step(self, state, action):
        x, v = state.pipeline_state
        v = 0.9 * v + 0.1 * action[0]
        x = x + 0.1 * v
        terminated = (jnp.abs(x) > self.terminate_above) if self.terminate_above > 0 else jnp.zeros((), bool)
        terminated = terminated.astype(jnp.float32)
        dist = jnp.abs(x - self.target)
        info = {**state.info, "t": state.info["t"] + 1}
        # reward 1 per step (returns count steps exactly); the distance is a metric
        return State(jnp.stack([x, v]), jnp.stack([x, v]), jnp.ones(()), terminated, {"dist": dist}, info)


@pytest.fixture
def point1d():
    """Registers ``Point1D`` as NAME (recording the kwargs it was built with) and removes it after."""
    calls = []

    def factory(target=0.0, terminate_above=0.0, bound=2.0):
        """A 1-D point mass (test env)."""
        calls.append({"target": target, "terminate_above": terminate_above, "bound": bound})
        return Point1D(target, terminate_above, bound)

    envs.register(NAME, factory)
    yield calls
    envs.unregister(NAME)


def _eval_rows(out):
    with open(out / "eval.csv") as f:
        return list(csv.DictReader(f))


def test_registered_env_trains_under_the_cli(point1d, tmp_path):
    out = tmp_path / "run"
    argv = ["train", "--env", NAME, "--algo", "sac", "--seeds", "2", "--steps", "400", "--out", str(out)]
    assert main([*argv, *TINY, "--set", "env.task.target=0.5", "--set", "env.task.bound=3.0"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["env"]["name"] == NAME and cfg["env"]["task"] == {"target": 0.5, "bound": 3.0}
    assert {"target": 0.5, "terminate_above": 0.0, "bound": 3.0} in point1d  # the kwargs reached the factory
    rows = _eval_rows(out)
    assert sorted({r["seed"] for r in rows}) == ["0", "1"] and {r["env_steps"] for r in rows} == {
        "200",
        "400",
    }
    for r in rows:  # reward 1 per step, never terminating: a return is the env's own episode length
        assert math.isfinite(float(r["return_mean"])) and float(r["return_mean"]) == 25.0
        assert float(r["length_mean"]) == 25.0


def test_registered_env_in_the_api_keeps_its_bounds_and_length(point1d):
    from mjxrl.trainer import build

    assert NAME in envs.list_envs()
    cfg = resolve(NAME, "sac", sets=["env.task.bound=3.0"])
    c = build(cfg)
    np.testing.assert_array_equal(np.asarray(c.space.low), [-3.0])
    np.testing.assert_array_equal(np.asarray(c.space.high), [3.0])
    assert c.train_env.episode_length == 25 and c.env.observation_size == 2
    assert c.env.impl == "jax" and c.env.physics.impl == "jax"  # what the run records
    with pytest.raises(
        ConfigError, match=r"unknown env.task .*'bogus'.*valid: \['bound', 'target', 'terminate_above'\]"
    ):
        resolve(NAME, "sac", sets=["env.task.bogus=1"])
    with pytest.raises(ConfigError, match="takes no env.physics knobs"):
        resolve(NAME, "sac", sets=["env.physics_preset=fast"])


def test_mjxrl_list_shows_registered_envs(point1d, capsys):
    assert main(["list"]) == 0
    lines = [ln.split(None, 1) for ln in capsys.readouterr().out.splitlines() if ln.startswith("  ")]
    assert [NAME, "A 1-D point mass (test env)."] in lines


def test_register_refuses_taken_names_unless_overwrite(point1d):
    with pytest.raises(ValueError, match=f"env '{NAME}' is already registered; pass overwrite=True"):
        envs.register(NAME, Point1D)
    with pytest.raises(ValueError, match="env 'point' is a built-in task; pass overwrite=True"):
        envs.register("point", Point1D)
    with pytest.raises(ValueError, match="reserved prefix"):
        envs.register("brax:mine", Point1D)
    with pytest.raises(ValueError, match="every parameter of the factory must have a default.*target"):
        envs.register("test-nodefault", lambda target: Point1D(target))
    envs.register(NAME, Point1D, description="replaced", overwrite=True)
    assert envs.env_class(NAME).__doc__ == "replaced"
    assert envs.make(NAME, target=1.0).target == 1.0
    with pytest.raises(KeyError):
        envs.unregister("test-never-registered")


def test_an_mjxenv_subclass_registers_as_a_task():
    from mjxrl.envs.point import Point

    envs.register("test-point2", Point, description="point again")
    try:
        cls = envs.env_class("test-point2")
        assert issubclass(cls, Point) and cls.__doc__ == "point again" and cls.config_cls is Point.config_cls
        cfg = resolve("test-point2", "sac", sets=["env.physics_preset=fast", "env.task.ctrl_cost_weight=0.2"])
        env = envs.make(cfg.env.name, physics=cfg.env.physics, **cfg.env.task)
        assert isinstance(env, Point) and env.config.ctrl_cost_weight == 0.2 and env.physics.iterations == 25
    finally:
        envs.unregister("test-point2")


def test_env_modules_variable_registers_for_the_cli(tmp_path, monkeypatch, capsys):
    (tmp_path / "my_mjxrl_envs.py").write_text(
        "from mjxrl import envs\n"
        "from mjxrl.envs.point import Point\n"
        "envs.register('test-fromvar', Point, description='from a module')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv(envs.ENV_MODULES_VAR, "my_mjxrl_envs")
    try:
        assert (
            main(["train", "--env", "test-fromvar", "--dry-run", "--set", "env.task.ctrl_cost_weight=0.25"])
            == 0
        )
        cfg = json.loads(capsys.readouterr().out)
        assert cfg["env"]["name"] == "test-fromvar" and cfg["env"]["task"] == {"ctrl_cost_weight": 0.25}
        assert "test-fromvar" in envs.list_envs()
    finally:
        envs.unregister("test-fromvar")
        envs._IMPORTED_MODULES.discard("my_mjxrl_envs")
        sys.modules.pop("my_mjxrl_envs", None)
    monkeypatch.setenv(envs.ENV_MODULES_VAR, "no_such_module_xyz")
    assert main(["train", "--env", "point", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "MJXRL_ENV_MODULES='no_such_module_xyz': importing 'no_such_module_xyz' failed" in err, err
    assert main(["list"]) == 2  # an error line, not a traceback
    err = capsys.readouterr().err
    assert err.startswith("mjxrl list: error: MJXRL_ENV_MODULES=") and "Traceback" not in err, err


def test_adapter_terminated_vs_truncated_and_final_obs():
    from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper

    # terminates once |x| > 0.3 under a constant push; brax's EpisodeWrapper truncates at 5 steps
    wrapped = EpisodeWrapper(Point1D(terminate_above=0.3), episode_length=5, action_repeat=1)
    env = external.EnvAdapter(wrapped)
    assert env.episode_length == 5  # the wrapper's time limit
    key = jax.random.PRNGKey(0)
    raw = env.step(env.reset(key), jnp.zeros(1))
    assert raw.done.dtype == jnp.float32 and raw.reward.dtype == jnp.float32
    t_env = TrainingEnv(env, env.episode_length)
    step = jax.jit(t_env.step)
    # zero action from x0 in [-0.3, 0.3]: never terminates; step 5 is a truncation, not a termination
    state = t_env.reset(key)
    state = state.replace(pipeline_state=jnp.zeros(2), obs=jnp.zeros(2))
    for _ in range(5):
        prev = state
        state = step(state, jnp.zeros(1))
        assert state.info["terminated"] == 0
    assert state.info["truncated"] == 1 and state.done == 1 and state.info["completed_length"] == 5
    # brax flagged done=1 with truncation=1 at that step; the adapter reports no termination
    own = {k: v for k, v in prev.info.items() if k not in envs.wrappers.INFO_KEYS}
    assert own["env/steps"] == 4  # the wrapper's own step count, kept beside TrainingEnv's
    inner = env.step(prev.replace(info=own), jnp.zeros(1))
    assert inner.info["truncation"] == 1 and inner.done == 0
    # a push: terminated (not truncated), and final_obs is the true last observation, not the reset's
    state = t_env.reset(key)
    for _ in range(30):
        state = step(state, jnp.full(1, 2.0))
        if state.info["terminated"]:
            break
    assert state.info["terminated"] == 1 and state.info["truncated"] == 0
    assert abs(float(state.info["final_obs"][0])) > 0.3 and abs(float(state.obs[0])) <= 1.0
    assert not np.allclose(state.info["final_obs"], state.obs)
    with pytest.raises(ValueError, match="AutoResetWrapper, which resets or batches envs by itself"):
        external.EnvAdapter(AutoResetWrapper(wrapped))


def test_dict_observations_are_refused_clearly():
    class DictObs(Point1D):
        def reset(self, key):
            s = super().reset(key)
            return s.replace(obs={"state": s.obs, "privileged_state": jnp.zeros(3)})

    with pytest.raises(
        ValueError, match=r"observation is \{'state': \(2,\), 'privileged_state': \(3,\)\}, not one array"
    ):
        external.EnvAdapter(DictObs())


# -- Brax ---------------------------------------------------------------------------------------------


def test_unknown_brax_env_lists_the_valid_ones(capsys):
    with pytest.raises(
        ConfigError, match=r"unknown Brax env 'brax:xyz'; valid: .*brax:ant, .*brax:inverted_pendulum"
    ):
        resolve("brax:xyz", "sac")
    assert main(["train", "--env", "brax:xyz", "--dry-run"]) == 2
    assert "brax:inverted_pendulum" in capsys.readouterr().err


def test_brax_env_config_checks():
    cfg = resolve("brax:inverted_pendulum", "sac", sets=["env.task.backend=generalized"])
    assert cfg.env.name == "brax:inverted_pendulum" and cfg.env.task == {"backend": "generalized"}
    with pytest.raises(
        ConfigError, match="env.task.backend='nope'; valid: mjx, generalized, positional, spring"
    ):
        resolve("brax:inverted_pendulum", "sac", sets=["env.task.backend=nope"])
    with pytest.raises(ConfigError, match=r"unknown env.task .*'bogus'.*valid: \['backend', 'n_frames'\]"):
        resolve("brax:inverted_pendulum", "sac", sets=["env.task.bogus=1"])
    with pytest.raises(ConfigError, match="takes no env.physics knobs"):
        resolve("brax:inverted_pendulum", "sac", sets=["env.physics.iterations=2"])
    # an env's own keyword arguments are fields (brax's ant: ctrl_cost_weight, ...)
    assert resolve("brax:ant", "sac", sets=["env.task.ctrl_cost_weight=0.1"]).env.task == {
        "ctrl_cost_weight": 0.1
    }


@pytest.fixture(scope="module")
def pendulum():
    return envs.make("brax:inverted_pendulum")


def test_brax_one_step_parity(pendulum):
    from brax import envs as brax_envs

    env = pendulum
    theirs = brax_envs.get_environment("inverted_pendulum", backend="mjx")
    assert env.backend == "mjx" and env.observation_size == 4 and env.action_size == 1
    np.testing.assert_array_equal(env.action_low, [-1.0])
    np.testing.assert_array_equal(env.action_high, [1.0])
    assert env.episode_length == 1000
    key, action = jax.random.PRNGKey(7), jnp.array([0.4])
    ours0 = env.reset(key)
    ours1 = env.step(ours0, action)
    b0, b1 = jax.jit(lambda k: (lambda s: (s, theirs.step(s, action)))(theirs.reset(k)))(key)  # one compile
    np.testing.assert_allclose(ours0.obs, b0.obs, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(ours1.obs, b1.obs, rtol=1e-6, atol=1e-7)
    assert float(ours1.reward) == float(b1.reward) == 1.0 and float(ours1.done) == float(b1.done) == 0.0
    assert not np.allclose(ours1.obs, ours0.obs)  # it moved
    # the adapter's state is brax's (mjx.Data-based pipeline state), as TrainingEnv selects on it
    assert hasattr(ours1.pipeline_state, "qpos")


def _train_brax(tmp_path, *sets):
    out = tmp_path / "run"
    argv = ["train", "--env", "brax:inverted_pendulum", "--algo", "sac", "--seeds", "2", "--steps", "400"]
    assert main([*argv, "--out", str(out), *TINY, *[a for s in sets for a in ("--set", s)]]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["env"]["name"] == "brax:inverted_pendulum"
    rows = _eval_rows(out)
    assert len(rows) == 4
    for r in rows:  # reward 1 per step until the pole falls (|angle| > 0.2): return == length
        assert math.isfinite(float(r["return_mean"])) and float(r["return_mean"]) >= 1.0
        assert float(r["return_mean"]) == float(r["length_mean"])
    with open(out / "train.csv") as f:
        train = list(csv.DictReader(f))
    losses = [float(r["critic_loss"]) for r in train if r["critic_loss"] not in ("", "nan")]
    assert losses and all(math.isfinite(v) for v in losses)
    return cfg


@pytest.mark.slow  # (CI time: the one-step parity test and the registered-env training run stay in CI)
def test_brax_env_trains_with_sac(tmp_path):
    """On brax's generalized backend (half the compile time of MJX's on the CPU), set as an env kwarg."""
    cfg = _train_brax(tmp_path, "env.task.backend=generalized")
    assert cfg["env"]["task"] == {"backend": "generalized"}


@pytest.mark.slow
def test_brax_env_trains_with_sac_on_mjx(tmp_path):
    """The default backend (MJX): ~70 s on 2 CPU cores, mostly compiling MJX's step."""
    assert _train_brax(tmp_path)["env"]["task"] == {}


# -- MuJoCo Playground --------------------------------------------------------------------------------


def test_playground_not_installed_says_how_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "mujoco_playground", None)  # import raises ImportError
    external.playground_task.cache_clear()
    try:
        with pytest.raises(ConfigError, match=r"install it with: pip install 'mjxrl\[playground\]'"):
            resolve("playground:CheetahRun", "sac")
        assert main(["train", "--env", "playground:CheetahRun", "--dry-run"]) == 2
        assert "pip install 'mjxrl[playground]'" in capsys.readouterr().err
        assert resolve("brax:inverted_pendulum", "sac").env.name == "brax:inverted_pendulum"  # the rest works
        assert resolve("point", "sac").env.name == "point"
    finally:
        external.playground_task.cache_clear()


def test_playground_env_one_step_parity_and_config():
    pytest.importorskip("mujoco_playground")
    from mujoco_playground import registry

    with pytest.raises(
        ConfigError, match=r"unknown MuJoCo Playground env 'playground:Nope'; valid: .*playground:CheetahRun"
    ):
        resolve("playground:Nope", "sac")
    with pytest.raises(ConfigError, match="env.task.impl='warp': mjxrl runs Playground envs on MJX's JAX"):
        resolve("playground:CartpoleBalance", "sac", sets=["env.task.impl=warp"])
    cfg = resolve("playground:CartpoleBalance", "sac", sets=["env.task.episode_length=40"])
    env = envs.make(cfg.env.name, physics=cfg.env.physics, **cfg.env.task)
    assert env.episode_length == 40 and env.observation_size == 5 and env.action_size == 1
    np.testing.assert_array_equal(env.action_low, [-1.0])
    key, action = jax.random.PRNGKey(3), jnp.array([0.3])
    ours = env.step(env.reset(key), action)
    theirs_env = registry.load("CartpoleBalance", config_overrides={"impl": "jax", "episode_length": 40})
    theirs = jax.jit(lambda k: theirs_env.step(theirs_env.reset(k), action))(key)
    np.testing.assert_allclose(ours.obs, theirs.obs, rtol=1e-6, atol=1e-7)
    assert float(ours.reward) == pytest.approx(float(theirs.reward), rel=1e-6) and float(ours.reward) > 0
    assert hasattr(ours.pipeline_state, "qpos") and "rng" in ours.info  # Playground's data and info kept
