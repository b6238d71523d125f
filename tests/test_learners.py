"""The learner registry: learners register themselves, each with its own config dataclass."""

import csv
import json
import shutil
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from mjxrl import algos, config
from mjxrl.config import ConfigError

LEGACY = Path(__file__).with_name("reference") / "legacy-sac-run"

TOY = '''
"""A learner added as one module: SAC's learner with a knob of its own (test only)."""
from dataclasses import dataclass

from mjxrl.algos import actor_critic, sac
from mjxrl.algos.base import Learner
from mjxrl.schema import _f


@dataclass(frozen=True)
class ToyConfig(sac.SACConfig):
    learner = "toy"
    toy_scale: float = _f(1.0, "scales the critic learning rate", minimum=0.0, vmappable=True)


def make(cfg, space):
    spec = sac.make_spec(cfg, space)
    return actor_critic.make(spec, cfg, int(space.low.shape[0]))


LEARNER = Learner("toy", ToyConfig, make, "toy")
'''


@pytest.fixture
def toy_learner(tmp_path, monkeypatch):
    """A module ``toy_learner`` in a folder on the package's path and a preset ``toy`` naming it."""
    (tmp_path / "toy_learner.py").write_text(textwrap.dedent(TOY))
    monkeypatch.setattr(algos, "__path__", [*algos.__path__, str(tmp_path)])
    files = algos._preset_files()
    monkeypatch.setattr(algos, "_preset_files", lambda: {**files, "toy": 'learner = "toy"\n'})
    algos._LEARNERS.clear()
    yield
    algos._LEARNERS.clear()


def test_a_new_learner_is_one_module_and_one_preset(toy_learner):
    assert "toy" in algos.learners() and "toy" in algos.list_algos()
    cfg = config.resolve("point", "toy", sets=["algo.toy_scale=0.5", "algo.hidden_sizes=[8]"])
    assert type(cfg.algo).__name__ == "ToyConfig" and cfg.algo.toy_scale == 0.5
    assert "algo.toy_scale" in config.vmappable_keys()
    rows = {k: text for k, _, text in config.describe()}
    assert "(learner toy only)" in rows["algo.toy_scale"]
    with pytest.raises(ConfigError, match="toy learner"):  # its field belongs to it alone
        config.resolve("point", "sac", sets=["algo.toy_scale=0.5"])
    from mjxrl.envs import make

    env = make("point")
    learner = algos.make(cfg.algo, algos.ActionSpace.from_env(env))
    ls = learner.init(jax.random.PRNGKey(0), jnp.zeros(env.observation_size), jnp.zeros(env.action_size))
    assert ls.extra.log_alpha.shape == ()  # SAC's temperature, the learner's own state


def test_each_learner_has_only_its_own_fields():
    sac, td3 = config.resolve("hopper", "aqe").algo, config.resolve("hopper", "td3").algo
    assert hasattr(sac, "init_alpha") and not hasattr(sac, "squash")
    assert hasattr(td3, "squash") and not hasattr(td3, "init_alpha")
    assert algos.learner_of("aqe").name == "sac" and algos.learner_of("sop-ig-ere").name == "dpg"
    with pytest.raises(ConfigError, match="dpg learner"):
        config.resolve("hopper", "sac", sets=["algo.explore_sigma=0.1"])
    with pytest.raises(ConfigError, match="sac learner"):
        config.resolve("hopper", "td3", sets=["algo.init_alpha=0.5"])


def test_a_union_config_of_earlier_versions_still_resolves():
    """config.json/checkpoints of runs made before learners had their own configs hold every
    learner's fields; the other learners' defaults are dropped, their other values refused."""
    from mjxrl.algos.dpg import DPGConfig

    union = config.to_dict(config.resolve("point", "sac"))
    dpg_defaults = config.to_dict(config.Config(algo=DPGConfig()))["algo"]
    union["algo"] = {**dpg_defaults, **union["algo"]}  # (as an earlier version wrote a sac run's)
    assert "squash" in union["algo"] and "init_alpha" in union["algo"]
    cfg = config.resolve(extra=union)
    assert config.to_dict(cfg) == config.to_dict(config.resolve("point", "sac"))  # (NaN-safe)
    union["algo"]["squash"] = "none"
    with pytest.raises(ConfigError, match="algo.squash='none' is a field of the dpg learner"):
        config.resolve(extra=union)


def test_a_checkpoint_of_an_earlier_version_resumes_to_the_same_results(tmp_path, capsys):
    """``legacy-sac-run`` was written by mjxrl before SAC's temperature moved into the learner's
    own state leaf (commit ff36a2b, point SAC, 2 seeds, checkpoint at 500 env steps);
    ``straight-eval.csv`` is that version's eval.csv of the same run for 750 steps straight.
    Resuming the old checkpoint to 750 must give those rows."""
    from mjxrl import cli

    run = tmp_path / "run"
    shutil.copytree(LEGACY / "run", run)
    meta = json.loads(next((run / "checkpoints").glob("step_*/meta.json")).read_text())
    assert ".learner.log_alpha" in meta["paths"]  # the old layout
    assert cli.main(["train", "--resume", str(run), "--steps", "750", "--quiet"]) == 0
    assert "differs" not in capsys.readouterr().err  # its config.json is not taken for an edited one

    def rows(path):  # without the wall-clock column
        with open(path) as f:
            return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]

    assert len(rows(run / "eval.csv")) == 6
    assert rows(run / "eval.csv") == rows(LEGACY / "straight-eval.csv")
