"""Observation normalisation (``env.normalize_obs``): running statistics of every collected
observation, kept in the learner state, applied identically in collection, updates, evaluation,
``load_policy`` and the exported numpy policy; off (and absent from the state) by default."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import checkpoint, normalizer
from mjxrl import trainer as train
from mjxrl.cli import main
from mjxrl.config import resolve
from mjxrl.export import export_policy, numpy_policy
from mjxrl.policy import load, load_policy

TINY = ["algo.hidden_sizes=[16,16]", "train.eval_episodes=2", "train.log_interval=250"]


def test_running_stats_match_numpy_over_batches_and_skip_nonfinite_rows():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(100, 5)).astype(np.float32)
    x[17, 2] = np.nan
    stats = normalizer.init(jnp.zeros(5))
    for i in range(0, 100, 7):
        stats = normalizer.update(stats, jnp.asarray(x[i : i + 7]))
    kept = np.delete(x, 17, axis=0)
    assert float(stats.count) == 99
    np.testing.assert_allclose(stats.mean, kept.mean(0), atol=1e-5)
    np.testing.assert_allclose(stats.var, kept.var(0), rtol=1e-4)
    z = normalizer.normalize(stats, jnp.asarray(kept), clip=10.0)
    np.testing.assert_allclose(np.mean(z, 0), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.std(z, 0), 1.0, atol=1e-3)
    far = normalizer.normalize(stats, jnp.full((1, 5), 1e6), clip=10.0)
    np.testing.assert_array_equal(far, 10.0)  # clipped


def test_off_by_default_and_in_every_thesis_preset():
    from mjxrl.algos import list_algos

    for algo in list_algos():
        assert resolve("hopper", algo).env.normalize_obs is False
    c = train.build(resolve("point", "sac", sets=["algo.hidden_sizes=[8]"]))
    state = jax.eval_shape(lambda k: train.init_state(c, k), jax.random.PRNGKey(0))
    assert state.learner.obs_norm is None and c.algo.observe is None


@pytest.fixture(scope="module")
def normalized_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("norm") / "run"
    sets = [x for s in [*TINY, "env.normalize_obs=true", "env.normalize_obs_clip=3"] for x in ("--set", s)]
    argv = ["train", "--env", "point", "--algo", "sop", "--seeds", "2", "--steps", "1000", "--out", str(out)]
    assert main([*argv, "--quiet", *sets]) == 0
    return out


def test_statistics_are_those_of_every_collected_observation(normalized_run):
    cfg = resolve(extra=__import__("json").loads((normalized_run / "config.json").read_text()))
    template = jax.eval_shape(train.compile_program(cfg).init, train.seed_keys(cfg))
    state = checkpoint.restore(checkpoint.latest(str(normalized_run)), template)
    stats = state.learner.obs_norm
    np.testing.assert_array_equal(stats.count, [1000.0, 1000.0])  # every env step's observation
    for s in range(2):  # the buffer holds the raw observations the statistics saw (no wrap at 1000)
        obs = np.asarray(state.buffer.data.obs[s][: int(state.buffer.size[s])])
        seed_stats = jax.tree.map(lambda x, s=s: x[s], stats)
        np.testing.assert_allclose(seed_stats.mean, obs.mean(0), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(seed_stats.var, obs.var(0), rtol=1e-3, atol=1e-6)


def test_policy_and_export_apply_the_run_normalisation(normalized_run, tmp_path):
    p = load(str(normalized_run), seed=1)
    stats, actor = p.params
    assert isinstance(stats, normalizer.RunningStats)
    params, act_fn = load_policy(str(normalized_run), seed=1)
    obs = np.random.default_rng(1).normal(0.0, 3.0, size=(16, 4)).astype(np.float32)
    got = np.asarray(jax.jit(act_fn)(params, obs))
    from mjxrl import algos

    inner = algos.make(p.cfg.algo, p.components.space)  # the same learner without the normaliser
    bare = p.learner._replace(obs_norm=None)
    np.testing.assert_allclose(got, inner.act(bare, normalizer.normalize(stats, obs, 3.0)), atol=1e-6)
    # On raw observations the same actor acts differently: the normalisation is really applied.
    assert np.max(np.abs(got - np.asarray(inner.act(bare, obs)))) > 1e-3
    with pytest.raises(ValueError, match="normalises observations"):
        act_fn(actor, obs)  # the actor alone is not this run's policy
    export_policy(str(normalized_run), str(tmp_path / "p.npz"), seed=1)
    np.testing.assert_allclose(numpy_policy(str(tmp_path / "p.npz"))(obs), got, atol=1e-5)
