"""The loop end to end on the tiny ``point`` task: learning, determinism, seeds, buffer contents, tracing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import checkpoint, config, program
from mjxrl import trainer as train

SETS = ["train.num_seeds=2", "train.num_env_steps=4000", "algo.hidden_sizes=[64,64]"]


@pytest.fixture(scope="module")
def sac_run():
    # background_compile "auto" is off on the CPU backend; "on" tests that path here.
    cfg = config.resolve("point", "sac", sets=[*SETS, "train.background_compile=on"])
    prog = train.compile_program(cfg)
    state, evals = train.run(cfg, program=prog)
    return cfg, prog, state, evals


def random_policy_return(cfg, episodes=20):
    """Mean return of uniform-random actions over ``episodes`` evaluation episodes."""
    c = train.build(cfg)
    horizon = c.train_env.episode_length

    def episode(key):
        key_reset, key_act = jax.random.split(key)
        s = c.env.reset(key_reset)

        def body(s, k):
            s = c.env.step(s, c.space.uniform(k, ()))
            return s, s.reward

        _, rewards = jax.lax.scan(body, s, jax.random.split(key_act, horizon))
        return rewards.sum()

    return float(jnp.mean(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(123), episodes))))


def test_tiny_env_learns(sac_run):
    cfg, _, _, evals = sac_run
    random_return = random_policy_return(cfg)
    final = evals[-1]["returns"].mean(axis=-1)  # [seeds]
    # Random actions score about -40 per 50-step episode; a policy that holds the mass at the
    # origin scores near 0. Require every seed to beat random by 15 (about 40% of the gap).
    assert random_return < -30
    assert np.all(final > random_return + 15), (final, random_return)
    # And learning is visible within the run: the last evaluation beats the first.
    assert evals[-1]["returns"].mean() > evals[0]["returns"].mean()


def test_same_seed_same_results_and_seeds_differ(sac_run):
    cfg, prog, state, evals = sac_run
    state2, evals2 = train.run(cfg, program=prog)
    for a, b in zip(evals, evals2):
        np.testing.assert_array_equal(a["returns"], b["returns"])
    for x, y in zip(jax.tree.leaves(state.learner), jax.tree.leaves(state2.learner)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # Seed 0 and seed 1 are independent runs: different parameters and returns.
    actor0 = jax.tree.leaves(state.learner.actor)[0]
    assert not np.allclose(actor0[0], actor0[1])
    assert not np.allclose(evals[-1]["returns"][0], evals[-1]["returns"][1])


def test_evaluation_compiled_in_background_gives_the_jit_results(sac_run):
    """The run compiled its evaluation program in a thread (train.background_compile=on) and used
    it; that executable gives exactly what the plain jit of the evaluation gives."""
    cfg, prog, state, _ = sac_run
    job = prog._evaluate_job
    assert job is not None and job.compiled is not None
    keys = np.stack([train.eval_key(cfg, int(s), 7) for s in prog.entry_seeds])
    background = prog.evaluate(state.learner, keys)
    assert job.compiled is not None  # not dropped for a type mismatch
    plain = prog.evaluate_jit(state.learner, keys, prog.hparams_device)
    for k in ("returns", "lengths", "q_bias_mean", "q_bias_std"):
        np.testing.assert_array_equal(np.asarray(background[k]), np.asarray(plain[k]))


def test_background_compile_falls_back_to_the_jit():
    """A call of other argument types than compiled for, or a compile that failed, runs the jit
    (which gives its result, or raises its own error in the caller's thread)."""
    f = jax.jit(lambda x: 2 * x)
    job = program.BackgroundCompile(f, jax.ShapeDtypeStruct((3,), jnp.float32))
    np.testing.assert_array_equal(job(jnp.ones(3, jnp.float32)), 2 * np.ones(3))
    assert job.compiled is not None
    np.testing.assert_array_equal(job(jnp.ones(5, jnp.float32)), 2 * np.ones(5))  # other shape
    assert job.compiled is None  # dropped: later calls go to the jit

    def bad(x):
        raise ValueError("bad program")

    job = program.BackgroundCompile(jax.jit(bad), jax.ShapeDtypeStruct((3,), jnp.float32))
    job.join()
    assert job.compiled is None
    with pytest.raises(ValueError, match="bad program"):
        job(jnp.ones(3, jnp.float32))


def test_buffer_holds_true_final_obs_at_truncation(sac_run):
    """At a time-limit end the stored next_obs is the final obs, not the auto-reset obs."""
    cfg, _, state, _ = sac_run
    data = jax.tree.map(lambda x: np.asarray(x[0]), state.buffer.data)  # seed 0
    size = int(state.buffer.size[0])
    assert size == cfg.train.num_env_steps  # nothing overwritten, nothing skipped
    episode_length = 50
    ends = np.arange(episode_length - 1, size - 1, episode_length)
    inner = np.setdiff1d(np.arange(size - 1), ends)
    # Within an episode, next_obs of row t is obs of row t+1.
    np.testing.assert_allclose(data.next_obs[inner], data.obs[inner + 1], atol=1e-6)
    # Across an episode boundary the next row starts from a fresh reset (zero velocity), while
    # next_obs carries the true last state of the old episode.
    assert np.all(np.abs(data.next_obs[ends] - data.obs[ends + 1]).max(axis=-1) > 1e-3)
    np.testing.assert_array_equal(data.obs[ends + 1][:, 2:], 0.0)
    # No termination in this task: every stored transition bootstraps.
    np.testing.assert_array_equal(data.discount[:size], 1.0)


def test_buffer_stores_discount_zero_exactly_at_terminations():
    """``discount = 1 - terminated`` in the loop: with point's termination aid (|x| > 0.3 ends an
    episode) a stored row has discount 0 exactly when its next_obs is beyond the line, and the row
    after it starts from a reset (zero velocity)."""
    sets = [
        "algo.hidden_sizes=[16]",
        "algo.warmup_steps=0",
        "algo.update_after=1",
        "env.task.terminate_above=0.3",
    ]
    sets += ["train.num_env_steps=200", "train.log_interval=200", "train.eval_interval=200"]
    cfg = config.resolve("point", "td3", sets=sets)
    prog = train.compile_program(cfg)
    state, _ = prog.chunk(prog.init(train.seed_keys(cfg)), jnp.asarray(0, jnp.int32))
    data = jax.tree.map(lambda x: np.asarray(x[0]), state.buffer.data)
    size = int(state.buffer.size[0])
    assert size == 200
    beyond = np.abs(data.next_obs[:size, 0]) > 0.3
    np.testing.assert_array_equal(data.discount[:size], np.where(beyond, 0.0, 1.0))
    assert 10 <= beyond.sum() <= size - 10  # both kinds of rows occur
    ends = np.flatnonzero(beyond[: size - 1])
    np.testing.assert_array_equal(data.obs[ends + 1][:, 2:], 0.0)  # a fresh episode starts at rest
    assert np.all(np.abs(data.obs[ends + 1, 0]) <= 1.0)


def test_env_step_traced_once_per_chunk():
    cfg = config.resolve("point", "td3", sets=["algo.hidden_sizes=[16,16]"])
    c = train.build(cfg)
    count = {"step": 0}
    inner_step = c.env.step

    def counting_step(state, action):
        count["step"] += 1
        return inner_step(state, action)

    c.env.step = counting_step  # the TrainingEnv wrapper calls the task's step through this attribute
    chunk = jax.jit(jax.vmap(train.make_chunk(c), in_axes=(0, None)))
    state = jax.vmap(lambda k: train.init_state(c, k))(train.seed_keys(cfg))
    count["step"] = 0
    chunk.lower(state, jnp.asarray(0, jnp.int32))
    assert count["step"] == 1


def _adam_counts(opt_state) -> list[int]:
    """Adam step counters (int32 leaves) of seed 0."""
    return [int(np.asarray(x)[0]) for x in jax.tree.leaves(opt_state) if np.asarray(x).dtype == np.int32]


def _one_chunk(algo, sets):
    base = ["algo.hidden_sizes=[16,16]", "algo.warmup_steps=0", "train.eval_interval=20"]
    cfg = config.resolve("point", algo, sets=[*base, *sets])
    prog = train.compile_program(cfg)
    return prog.chunk(prog.init(train.seed_keys(cfg)), jnp.asarray(0, jnp.int32))


def test_updates_per_env_step_follow_utd_and_num_envs():
    """utd_ratio * num_envs gradient updates per scan step: visible in Adam's step counter."""
    sets = ["env.num_envs=2", "algo.utd_ratio=3", "algo.update_after=2", "train.log_interval=20"]
    state, _ = _one_chunk("sop", [*sets, "train.num_env_steps=20"])
    # 10 scan steps of 2 envs; updates start once 2 transitions exist, i.e. from the first step.
    assert _adam_counts(state.learner.critic_opt)[0] == 10 * 3 * 2
    assert _adam_counts(state.learner.actor_opt)[0] == 10 * 3 * 2
    assert int(state.env_steps[0]) == 20


def test_td3_delayed_actor_updates_start_with_the_second_update():
    # update_after 6 with 1 env: updates from the 6th env step; 15 steps x utd 3 -> 30 updates.
    sets = ["algo.utd_ratio=3", "algo.update_after=6", "train.log_interval=15", "train.num_env_steps=15"]
    sets += ["train.eval_interval=15"]
    state, row = _one_chunk("td3", sets)
    critic_updates = (15 - 5) * 3
    assert _adam_counts(state.learner.critic_opt)[0] == critic_updates
    # The actor (and the targets) move on the 2nd, 4th, ... critic update, as in the TD3 authors' code.
    assert _adam_counts(state.learner.actor_opt)[0] == critic_updates // 2
    # The logged actor loss is averaged over actor steps only (not diluted by the skipped ones).
    assert float(row["updates"][0]) == critic_updates
    assert float(row["actor_updates"][0]) == critic_updates // 2
    assert np.isfinite(row["actor_loss"][0]) and row["actor_loss"][0] != 0.0


def test_build_applies_matmul_precision():
    """``train.matmul_precision`` holds for every command that builds components (bench, sweep, offline),
    not only for ``train.run``; "default" leaves jax's setting alone."""
    old = jax.config.jax_default_matmul_precision
    try:
        jax.config.update("jax_default_matmul_precision", None)
        train.build(config.resolve("point", "sac"))
        assert jax.config.jax_default_matmul_precision is None
        train.build(config.resolve("point", "sac", sets=["train.matmul_precision=tensorfloat32"]))
        assert jax.config.jax_default_matmul_precision == "tensorfloat32"
    finally:
        jax.config.update("jax_default_matmul_precision", old)


def test_shared_next_obs_trains_as_stored_rows(tmp_path):
    """``buffer.next_obs=shared`` (one observation ring) reproduces a stored-rows run (to float
    rounding) after the ring wrapped, in less buffer memory, and resumes from a checkpoint bit for bit;
    a ring without spare rows stops the run."""
    sets = ["train.num_seeds=2", "env.num_envs=2", "train.num_env_steps=800", "train.log_interval=100"]
    sets += ["train.eval_interval=400", "buffer.capacity=200", "algo.hidden_sizes=[32,32]"]
    sets += ["train.checkpoint_interval=400", "algo.warmup_steps=100", "algo.update_after=100"]
    sets += ["buffer.batch_size=32"]  # rows written per seed: 800 = 3.4 rings of 200 x 1.125 + 8
    runs, saved = {}, []

    def on_checkpoint(state, chunks, steps):
        if chunks == 4:
            saved.append(checkpoint.save(str(tmp_path), state, cfg, chunks, steps))

    for how in ("stored", "shared"):
        cfg = config.resolve("point", "sac", sets=[*sets, f"buffer.next_obs={how}"])
        rows, prog = [], train.compile_program(cfg)
        hook = on_checkpoint if how == "shared" else None
        state, evals = train.run(
            cfg,
            program=prog,
            on_chunk=lambda steps, row, sps, rows=rows: rows.append(row),
            on_checkpoint=hook,
        )
        runs[how] = (state, evals, rows)
    (s1, e1, r1), (s2, e2, r2) = runs["stored"], runs["shared"]
    template = jax.eval_shape(prog.init, prog.keys())
    resumed, _ = train.run(cfg, program=prog, start=(checkpoint.restore(saved[0], template), 4))
    for x, y in zip(jax.tree.leaves(resumed), jax.tree.leaves(s2)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The two runs are separate programs: XLA may order float operations differently (it does with
    # tests/conftest.py's compiler flags), so they agree to float rounding, not always bit for bit
    # (measured: 1.5e-7 at most, on values up to 0.5), and training can amplify rounding
    # (tests/test_sharding.py), hence the margin. A wrong observation in a sample shows up as an
    # O(1) relative error in the critic loss.
    close = dict(rtol=1e-3, atol=1e-4)
    for a, b in zip(e1, e2):
        np.testing.assert_allclose(a["returns"], b["returns"], **close)
    for x, y in zip(jax.tree.leaves(s1.learner), jax.tree.leaves(s2.learner)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **close)
    for a, b in zip(r1, r2):
        np.testing.assert_allclose(a["critic_loss"], b["critic_loss"], **close)
    assert np.all(r2[-1]["obs_ring_overflow"] == 0) and "obs_ring_overflow" not in r1[-1]

    def nbytes(buf):
        return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(buf))

    assert nbytes(s2.buffer) < nbytes(s1.buffer)
    cfg = config.resolve("point", "sac", sets=[*sets, "buffer.next_obs=shared", "buffer.obs_ring_extra=0"])
    with pytest.raises(
        train.ObsRingOverflowError, match="shared observation ring of seed 0, seed 1 overflowed"
    ):
        train.run(cfg)


class _EndsAfter:
    """An env wrapper whose episodes terminate after ``end`` steps; counts its (traced) step calls
    as they run on the host, so a test sees how many steps an evaluation really took."""

    def __init__(self, env, end):
        self.env, self.end, self.calls = env, end, 0

    def _count(self):
        self.calls += 1

    def reset(self, key):
        s = self.env.reset(key)
        return s.replace(info={**s.info, "t": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        jax.debug.callback(self._count)
        nxt = self.env.step(state, action)
        t = state.info["t"] + 1
        return nxt.replace(done=(t >= self.end).astype(jnp.float32), info={**nxt.info, "t": t})


def test_evaluation_stops_when_every_episode_has_ended():
    """Episodes that all end at step 7 of the 50-step time limit: the evaluation steps 7 times, not
    50, and reports the same returns as the full-length rollout would (7 rewards each)."""
    cfg = config.resolve("point", "sac", sets=["algo.hidden_sizes=[16]", "train.eval_episodes=3"])
    c = train.build(cfg)
    learner = c.algo.init(jax.random.PRNGKey(0), jnp.zeros(4), jnp.zeros(2))
    key = jax.random.PRNGKey(5)
    for qbias in (0, 2):
        wrapped = _EndsAfter(c.env, 7)
        cq = c._replace(
            env=wrapped,
            cfg=config.resolve(
                "point",
                "sac",
                sets=["algo.hidden_sizes=[16]", "train.eval_episodes=3", f"train.qbias_episodes={qbias}"],
            ),
        )
        out = jax.device_get(jax.jit(train.make_evaluate(cq))(learner, key))
        assert out["lengths"].tolist() == [7, 7, 7]
        assert 7 <= wrapped.calls <= 7 * (3 + qbias) < c.train_env.episode_length  # not the time limit
        assert np.isfinite(out["q_bias_mean"]) == (qbias > 0)

    def rewards(key):  # the same deterministic episodes, stepped by hand for 7 steps
        state = jax.vmap(c.env.reset)(jax.random.split(key, 3))
        total = jnp.zeros(3)
        for _ in range(7):
            state = jax.vmap(c.env.step)(state, c.algo.act(learner, state.obs))
            total = total + state.reward
        return total

    np.testing.assert_allclose(out["returns"], jax.jit(rewards)(key), rtol=1e-5)
