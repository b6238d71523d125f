"""Config composition order, strictness and round-tripping."""

import json

import pytest

from mjxrl import config
from mjxrl.config import ConfigError


def test_composition_order(tmp_path):
    # dataclass default 10_000 <- env/point.toml 500 <- algo/td3.toml 25000 <- [tuned.td3] of env/point.toml 500
    assert config.resolve("point", "sac").algo.warmup_steps == 500
    assert config.resolve("point", "td3").algo.warmup_steps == 500
    assert config.resolve("hopper", "td3").algo.warmup_steps == 25_000
    assert config.resolve("hopper", "sac").algo.warmup_steps == 10_000
    f = tmp_path / "c.toml"
    f.write_text("[algo]\nwarmup_steps = 7\ntau = 0.02\n")
    cfg = config.resolve("hopper", "td3", files=[str(f)], sets=["algo.tau=0.03"])
    assert cfg.algo.warmup_steps == 7  # --config beats the presets
    assert cfg.algo.tau == 0.03  # --set beats --config


def test_presets_match_table_3_1():
    sop = config.resolve("hopper", "sop").algo
    assert (sop.explore_sigma, sop.target_sigma, sop.normalize_output) == (0.29, 0.29, True)
    assert (sop.target_policy, sop.policy_delay, sop.squash) == (False, 1, "tanh")
    td3 = config.resolve("hopper", "td3").algo
    assert (td3.explore_sigma, td3.target_sigma, td3.target_noise_clip, td3.policy_delay) == (
        0.1,
        0.2,
        0.5,
        2,
    )
    td3p = config.resolve("hopper", "td3plus").algo
    assert (td3p.explore_sigma, td3p.normalize_output) == (0.15, True)
    for algo in ("sac", "sop", "td3"):
        a = config.resolve("hopper", algo)
        assert (a.algo.actor_lr, a.algo.gamma, a.algo.tau, a.buffer.batch_size) == (3e-4, 0.99, 0.005, 256)
        assert a.algo.hidden_sizes == (256, 256) and a.buffer.capacity == 1_000_000


def test_physics_preset_then_fields():
    fast = config.resolve("hopper", "sac", sets=["env.physics_preset=fast"]).env.physics
    assert fast.iterations == 25 and fast.ls_iterations == 6
    mixed = config.resolve(
        "hopper", "sac", sets=["env.physics_preset=fast", "env.physics.iterations=4"]
    ).env.physics
    assert mixed.iterations == 4 and mixed.ls_iterations == 6
    assert config.resolve("hopper", "sac").env.physics.iterations == 0  # faithful: model's own
    brax = config.resolve("hopper", "sac", sets=["env.physics_preset=brax"]).env.physics
    assert (brax.iterations, brax.ls_iterations, brax.disable_eulerdamp) == (1, 4, True)
    with pytest.raises(ConfigError, match="valid: faithful, fast, brax"):
        config.resolve("hopper", "sac", sets=["env.physics_preset=turbo"])


def test_set_parses_types():
    cfg = config.resolve("point", "sac", sets=["algo.hidden_sizes=[32, 8]", "train.tensorboard=true"])
    assert cfg.algo.hidden_sizes == (32, 8) and cfg.train.tensorboard is True
    with pytest.raises(ConfigError, match="not an integer"):
        config.resolve("point", "sac", sets=["train.num_seeds=1.5"])
    with pytest.raises(ConfigError, match="expected key=value"):
        config.resolve("point", "sac", sets=["algo.tau"])


def test_cross_field_checks():
    with pytest.raises(ConfigError, match="inverting_gradients=true needs algo.squash='none'"):
        config.resolve("point", "sop", sets=["algo.inverting_gradients=true"])
    with pytest.raises(ConfigError, match="eval_interval"):
        config.resolve("point", "sac", sets=["train.eval_interval=750"])


def test_resolved_config_is_json():
    cfg = config.resolve("hopper", "sac")
    d = json.loads(config.to_json(cfg))
    assert d["algo"]["target_entropy"] == "nan" and d["env"]["physics"]["solver"] == "model"
    d = json.loads(config.to_json(config.resolve("hopper", "sop")))
    assert d["algo"]["target_noise_clip"] == "inf" and "target_entropy" not in d["algo"]  # (sac's field)
