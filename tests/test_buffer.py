"""Replay buffer: ring writes and wrap-around, dtypes, skipped rows, uniform sampling, jit and vmap."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import buffer
from mjxrl.types import Sample, Transition


def _rows(ids, obs_dim=3, act_dim=2) -> Transition:
    """Transitions (numpy float32) whose every field encodes its row id, so stored rows can be identified."""
    ids = np.asarray(ids, np.float32)
    return Transition(
        obs=ids[:, None] * np.ones(obs_dim, np.float32),
        action=-ids[:, None] * np.ones(act_dim, np.float32),
        reward=ids + np.float32(0.5),
        next_obs=ids[:, None] * np.ones(obs_dim, np.float32) + np.float32(100.0),
        discount=np.ones_like(ids),
    )


@functools.cache
def _make(capacity: int, batch_size: int = 256) -> buffer.Buffer:
    """buffer.make with add and sample jitted (one compile per shape instead of many eager ops)."""
    buf = buffer.make(capacity, "uniform", batch_size=batch_size)
    return buf._replace(add=jax.jit(buf.add), sample=jax.jit(buf.sample))


def _example() -> Transition:
    return jax.tree.map(lambda x: x[0], _rows([0]))


def _ids(state) -> np.ndarray:
    return np.asarray(state.data.obs[:, 0])


def test_init_shapes_and_dtypes():
    buf = _make(5, 4)
    st = buf.init(_example())
    assert buf.capacity == 5
    assert st.data.obs.shape == (5, 3) and st.data.action.shape == (5, 2) and st.data.reward.shape == (5,)
    assert int(st.pos) == 0 and int(st.size) == 0
    assert st.pos.dtype == jnp.int32 and st.size.dtype == jnp.int32


def test_add_then_read_back():
    buf = _make(5)
    st = buf.add(buf.init(_example()), _rows([1, 2, 3]))
    assert int(st.pos) == 3 and int(st.size) == 3
    want = _rows([1, 2, 3])
    for got, exp in zip(st.data, want, strict=True):
        np.testing.assert_array_equal(np.asarray(got[:3]), np.asarray(exp))
        np.testing.assert_array_equal(np.asarray(got[3:]), 0)  # untouched rows stay zero


def test_wrap_around_overwrites_oldest():
    buf = _make(5)
    st = buf.init(_example())
    # capacity 5, batches of 3 rows with ids 1..12: expected (ids per ring row, pos, size)
    expected = [
        ([1, 2, 3, 0, 0], 3, 3),
        ([6, 2, 3, 4, 5], 1, 5),  # 4, 5 fill the end, 6 overwrites the oldest (1)
        ([6, 7, 8, 9, 5], 4, 5),
        ([11, 12, 8, 9, 10], 2, 5),
    ]
    for i, (ids, pos, size) in enumerate(expected):
        st = buf.add(st, _rows([3 * i + 1, 3 * i + 2, 3 * i + 3]))
        np.testing.assert_array_equal(_ids(st), ids)
        assert (int(st.pos), int(st.size)) == (pos, size)
    # the ring now holds exactly the 5 most recent rows, every field consistently
    assert sorted(_ids(st)) == [8, 9, 10, 11, 12]
    np.testing.assert_array_equal(np.asarray(st.data.reward), _ids(st) + 0.5)
    np.testing.assert_array_equal(np.asarray(st.data.next_obs[:, 2]), _ids(st) + 100.0)
    np.testing.assert_array_equal(np.asarray(st.data.action[:, 1]), -_ids(st))


def test_batch_equal_to_capacity():
    buf = _make(4)
    st = buf.add(buf.init(_example()), _rows([1, 2]))
    st = buf.add(st, _rows([3, 4, 5, 6]))
    np.testing.assert_array_equal(_ids(st), [5, 6, 3, 4])
    assert (int(st.pos), int(st.size)) == (2, 4)


def test_batch_larger_than_capacity_keeps_newest():
    # 7 rows into a ring of 5 starting at pos 0: rows 1, 2 are overwritten within the same add by 6, 7
    # (a scatter with duplicate row indices: XLA does not specify which write wins, so this holds on
    # CPU but is not guaranteed on GPU; only reachable with num_envs > buffer.capacity).
    buf = _make(5)
    st = buf.add(buf.init(_example()), _rows([1, 2, 3, 4, 5, 6, 7]))
    np.testing.assert_array_equal(_ids(st), [6, 7, 3, 4, 5])
    assert (int(st.pos), int(st.size)) == (2, 5)


def test_fields_keep_their_dtypes():
    example = {
        "obs": jnp.zeros(2, jnp.float32),
        "step": jnp.zeros((), jnp.int32),
        "half": jnp.zeros(3, jnp.float16),
        "flag": jnp.zeros((), bool),
    }
    buf = _make(4)
    st = buf.init(example)
    batch = {
        "obs": np.array([[1.5, 2.5], [3.5, 4.5]], np.float64),  # float64 input is cast to the stored dtype
        "step": np.array([7, 123456], np.int64),
        "half": np.array([[0.5, -2.0, 1024.0], [0.25, 3.0, -0.125]], np.float32),
        "flag": np.array([True, False]),
    }
    st = buf.add(st, batch)
    assert st.data["obs"].dtype == jnp.float32
    assert st.data["step"].dtype == jnp.int32
    assert st.data["half"].dtype == jnp.float16
    assert st.data["flag"].dtype == jnp.bool_
    np.testing.assert_array_equal(np.asarray(st.data["step"][:2]), [7, 123456])  # no float round trip
    np.testing.assert_array_equal(np.asarray(st.data["half"][:2]), batch["half"])
    np.testing.assert_array_equal(np.asarray(st.data["flag"][:2]), [True, False])
    sample = buf.sample(st, jax.random.PRNGKey(0))
    assert sample.batch["step"].dtype == jnp.int32 and sample.batch["half"].dtype == jnp.float16


def test_invalid_rows_skipped_and_do_not_advance_pos():
    buf = _make(5)
    st = buf.init(_example())
    st = buf.add(st, _rows([1, 2, 3, 4]), valid=jnp.array([True, False, True, False]))
    np.testing.assert_array_equal(_ids(st), [1, 3, 0, 0, 0])  # valid rows are packed, in order
    assert (int(st.pos), int(st.size)) == (2, 2)

    before = st
    st = buf.add(st, _rows([5, 6, 7]), valid=jnp.zeros(3, bool))  # nothing valid: no change at all
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(before), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    st = buf.add(st, _rows([8, 9, 10]), valid=jnp.array([0, 1, 1]))  # int masks work too
    np.testing.assert_array_equal(_ids(st), [1, 3, 9, 10, 0])
    assert (int(st.pos), int(st.size)) == (4, 4)

    # a masked batch that wraps: 11 -> row 4, 12 skipped, 13 -> row 0 (overwriting the oldest, 1)
    st = buf.add(st, _rows([11, 12, 13]), valid=jnp.array([True, False, True]))
    np.testing.assert_array_equal(_ids(st), [13, 3, 9, 10, 11])
    assert (int(st.pos), int(st.size)) == (1, 5)


def _filled(capacity, ids, batch_size=4096):
    """A buffer with ``ids`` added in batches of 3 (each batch smaller than the ring)."""
    buf = _make(capacity, batch_size)
    st = buf.init(_example())
    for i in range(0, len(ids), 3):
        st = buf.add(st, _rows(ids[i : i + 3]))
    return buf, st


def test_sample_indices_in_filled_range():
    buf, st = _filled(100, np.arange(1, 8))  # size 7 < capacity 100
    for seed in range(3):
        s = buf.sample(st, jax.random.PRNGKey(seed), step=seed)
        idx = np.asarray(s.indices)
        assert isinstance(s, Sample)
        assert s.indices.dtype == jnp.int32 and idx.shape == (4096,)
        assert idx.min() >= 0 and idx.max() < 7
        assert set(idx.tolist()) == set(range(7))  # and every filled row is reachable
        assert s.weights.dtype == jnp.float32 and s.weights.shape == (4096,)
        np.testing.assert_array_equal(np.asarray(s.weights), 1.0)


def test_sample_full_buffer_after_wrap_covers_all_rows():
    buf, st = _filled(8, np.arange(1, 14))  # wrapped: pos 5, size 8
    idx = np.asarray(buf.sample(st, jax.random.PRNGKey(0)).indices)
    assert idx.min() >= 0 and idx.max() < 8 and len(set(idx.tolist())) == 8


def test_sample_empty_buffer_stays_in_bounds():
    buf = _make(6, 16)
    idx = np.asarray(buf.sample(buf.init(_example()), jax.random.PRNGKey(0)).indices)
    assert idx.min() >= 0 and idx.max() < 6


def test_sampled_rows_are_stored_rows():
    buf, st = _filled(8, np.arange(1, 14))  # ring ids [9, 10, 11, 12, 13, 6, 7, 8]
    np.testing.assert_array_equal(_ids(st), [9, 10, 11, 12, 13, 6, 7, 8])
    s = buf.sample(st, jax.random.PRNGKey(3))
    idx = np.asarray(s.indices)
    for got, stored in zip(s.batch, st.data, strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(stored)[idx])
    ids = np.asarray(s.batch.obs[:, 0])
    assert set(ids.tolist()) <= set(range(6, 14))
    np.testing.assert_array_equal(np.asarray(s.batch.reward), ids + 0.5)  # fields of one row stay together


def test_uniform_frequencies():
    size, draws = 10, 40_000
    buf, st = _filled(16, np.arange(size), batch_size=draws)
    counts = np.bincount(np.asarray(buf.sample(st, jax.random.PRNGKey(7)).indices), minlength=16)
    assert counts[size:].sum() == 0
    expected = draws / size
    chi2 = np.sum((counts[:size] - expected) ** 2 / expected)
    # chi-square with 9 dof: mean 9, sd 4.2; 40 has p ~ 5e-6 under uniformity
    assert chi2 < 40.0, counts
    assert np.all(np.abs(counts[:size] / expected - 1.0) < 0.06)  # each within 6% (~4 SE)


def test_update_priorities_is_noop_for_uniform():
    buf, st = _filled(8, np.arange(5))
    out = buf.update_priorities(st, jnp.array([0, 1]), jnp.array([5.0, 0.1]))
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(st), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_jit_matches_eager():
    buf = buffer.make(5, "uniform", batch_size=32)
    add, sample = jax.jit(buf.add), jax.jit(buf.sample)
    st_e, st_j = buf.init(_example()), buf.init(_example())
    for i in range(4):
        batch, valid = _rows([3 * i + 1, 3 * i + 2, 3 * i + 3]), jnp.array([True, i % 2 == 0, True])
        st_e, st_j = buf.add(st_e, batch, valid), add(st_j, batch, valid)
    for a, b in zip(jax.tree.leaves(st_e), jax.tree.leaves(st_j), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    key = jax.random.PRNGKey(5)
    np.testing.assert_array_equal(
        np.asarray(buf.sample(st_e, key).indices), np.asarray(sample(st_j, key, jnp.int32(3)).indices)
    )


def test_vmap_over_seeds_each_seed_its_own_ring():
    num_seeds, capacity, n = 3, 4, 3
    buf = _make(capacity)
    st = jax.vmap(lambda _: buf.init(_example()))(jnp.arange(num_seeds))
    assert st.data.obs.shape == (num_seeds, capacity, 3) and st.pos.shape == (num_seeds,)
    add = jax.jit(jax.vmap(buf.add))
    # seed s writes ids 1000 s + t; seed 1 skips every other row, seed 2 skips nothing
    valid = jnp.array([[True, True, True], [True, False, True], [False, False, True]])
    for t in range(2):
        ids = 1000 * np.arange(num_seeds)[:, None] + np.arange(t * n, (t + 1) * n)[None] + 1
        batch = jax.tree.map(lambda *x: np.stack(x), *[_rows(i) for i in ids])
        st = add(st, batch, valid)
    np.testing.assert_array_equal(np.asarray(st.size), [4, 4, 2])
    np.testing.assert_array_equal(np.asarray(st.pos), [2, 0, 2])
    np.testing.assert_array_equal(np.asarray(st.data.obs[0, :, 0]), [5, 6, 3, 4])
    np.testing.assert_array_equal(np.asarray(st.data.obs[1, :, 0]), [1001, 1003, 1004, 1006])
    np.testing.assert_array_equal(np.asarray(st.data.obs[2, :, 0]), [2003, 2006, 0, 0])

    keys = jax.random.split(jax.random.PRNGKey(0), num_seeds)
    s = jax.jit(jax.vmap(buf.sample))(st, keys)
    idx, ids = np.asarray(s.indices), np.asarray(s.batch.obs[..., 0])
    assert idx.shape == (num_seeds, 256)
    assert idx[2].max() < 2  # the seed with 2 rows never samples its empty rows
    for seed in range(num_seeds):
        np.testing.assert_array_equal(ids[seed], np.asarray(st.data.obs[seed, :, 0])[idx[seed]])
        assert np.all(ids[seed] // 1000 == seed)  # never another seed's rows
    assert not np.array_equal(idx[0], idx[1])  # seeds draw with their own keys


def test_make_rejects_bad_arguments():
    with pytest.raises(ValueError, match="capacity"):
        buffer.make(0)
    with pytest.raises(ValueError, match="uniform"):
        buffer.make(10, "bogus")


def _env_stream(steps, n, obs_dim, episode_len, seed=0):
    """Adds as the training loop makes them: env e's obs continues its previous next_obs unless an
    episode started (mean length ``episode_len``) or its previous row was dropped (10% invalid)."""
    rng = np.random.default_rng(seed)
    cur = rng.normal(size=(n, obs_dim)).astype(np.float32)
    for t in range(steps):
        nxt = rng.normal(size=(n, obs_dim)).astype(np.float32)
        valid = rng.random(n) > 0.1
        rows = Transition(
            cur, np.full((n, 2), t, np.float32), np.arange(n, dtype=np.float32), nxt, np.ones(n)
        )
        yield rows, valid
        done = (rng.random(n) < 1 / episode_len) | ~valid
        cur = np.where(done[:, None], rng.normal(size=(n, obs_dim)).astype(np.float32), nxt)


def _stored_and_shared(sampler, capacity, n, extra):
    out = []
    for params in (None, {"next_obs": "shared", "obs_ring_extra": extra}):
        buf = buffer.make(capacity, sampler, 16, params, envs_per_add=n)
        out.append(buf._replace(add=jax.jit(buf.add), sample=jax.jit(buf.sample)))
    return out


def _same(a, b) -> bool:
    return all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )


@pytest.mark.parametrize("sampler", buffer.SAMPLERS)
def test_shared_next_obs_gives_the_stored_rows_and_samples(sampler):
    """One observation ring instead of obs + next_obs per row: the same transitions (after wrapping,
    with episode starts and dropped rows) and the same mini-batches, for every sampler."""
    n, capacity = 3, 40
    stored, shared = _stored_and_shared(sampler, capacity, n, extra=0.5)
    example = Transition(jnp.zeros(4), jnp.zeros(2), jnp.zeros(()), jnp.zeros(4), jnp.zeros(()))
    a, b = stored.init(example), shared.init(example)
    for rows, valid in _env_stream(60, n, 4, episode_len=5):
        a, b = stored.add(a, rows, valid), shared.add(b, rows, valid)
        filled = jnp.arange(int(a.size))
        assert _same(buffer.transitions(a, filled), buffer.transitions(b, filled))
    assert int(a.size) == capacity and not bool(buffer.overflowed(b))
    for step in range(3):
        key = jax.random.PRNGKey(step)
        assert _same(stored.sample(a, key, step), shared.sample(b, key, step))
    # The point of it: fewer observation rows than two per transition.
    assert b.obs_ring["rows"].shape[0] < 2 * capacity and b.data.obs.dtype == jnp.int32


def test_shared_next_obs_overflow_is_flagged_before_any_wrong_read():
    """Episodes too short for the ring's spare rows: the flag turns on no later than the first row
    that reads an overwritten observation; long enough episodes never raise it."""
    n, capacity = 3, 40
    example = Transition(jnp.zeros(4), jnp.zeros(2), jnp.zeros(()), jnp.zeros(4), jnp.zeros(()))
    flagged = []
    for episode_len, extra in ((1, 0.0), (2, 0.2), (5, 0.0), (5, 0.5), (50, 0.3)):
        stored, shared = _stored_and_shared("uniform", capacity, n, extra)
        a, b = stored.init(example), shared.init(example)
        first_wrong = first_flag = None
        for t, (rows, valid) in enumerate(_env_stream(80, n, 4, episode_len)):
            a, b = stored.add(a, rows, valid), shared.add(b, rows, valid)
            filled = jnp.arange(int(a.size))
            if first_wrong is None and not _same(
                buffer.transitions(a, filled), buffer.transitions(b, filled)
            ):
                first_wrong = t
            if first_flag is None and bool(buffer.overflowed(b)):
                first_flag = t
        assert first_wrong is None or (first_flag is not None and first_flag <= first_wrong), (
            episode_len,
            extra,
        )
        flagged.append(first_flag is not None)
    assert flagged == [True, True, True, False, False]


def test_shared_next_obs_write_numbers_wrap_safely():
    """Write numbers count modulo a multiple of the ring (2^30 in use; 3 rings here, passed 4 times
    over): rows and mini-batches still equal stored rows, and no false overflow appears."""
    n, capacity, ring = 3, 40, 40 + 20 + 12
    stored = buffer.make(capacity, "uniform", 16, None, envs_per_add=n)
    shared = buffer.shared_obs(buffer.make(capacity, "uniform", 16, None), ring, n, wrap=3 * ring)
    example = Transition(jnp.zeros(4), jnp.zeros(2), jnp.zeros(()), jnp.zeros(4), jnp.zeros(()))
    a, b = stored.init(example), shared.init(example)
    add_a, add_b = jax.jit(stored.add), jax.jit(shared.add)
    for rows, valid in _env_stream(300, n, 4, episode_len=20):
        a, b = add_a(a, rows, valid), add_b(b, rows, valid)
    assert int(b.obs_ring["count"]) < 3 * ring and not bool(buffer.overflowed(b))
    assert _same(buffer.transitions(a, jnp.arange(capacity)), buffer.transitions(b, jnp.arange(capacity)))
    assert _same(stored.sample(a, jax.random.PRNGKey(0)), shared.sample(b, jax.random.PRNGKey(0)))


def test_shared_next_obs_needs_one_row_per_env():
    buf = buffer.make(10, "uniform", 4, {"next_obs": "shared"}, envs_per_add=2)
    state = buf.init(_example())
    with pytest.raises(ValueError, match="got 3 rows; this buffer was made for 2 envs"):
        buf.add(state, _rows([1, 2, 3]))
    with pytest.raises(ValueError, match="next_obs='both'; valid: stored, shared"):
        buffer.make(10, "uniform", 4, {"next_obs": "both"})
