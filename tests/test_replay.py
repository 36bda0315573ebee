import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from upq_jax import replay
from upq_jax.types import Transition

OBS, ACT = 3, 2


def make(ids) -> Transition:
    """Transitions tagged by id: reward = id, obs = id + [0, 1, 2], terminated = id odd."""
    ids = np.asarray(ids, np.float32)
    return Transition(
        obs=jnp.asarray(ids[:, None] + np.arange(OBS, dtype=np.float32)),
        action=jnp.asarray(np.repeat(-ids[:, None], ACT, 1)),
        reward=jnp.asarray(ids),
        next_obs=jnp.asarray(ids[:, None] + 10.0 + np.arange(OBS, dtype=np.float32)),
        terminated=jnp.asarray(ids.astype(int) % 2 == 1),
        truncated=jnp.zeros(ids.shape, bool),
    )


def flat_p(state) -> np.ndarray:
    return np.asarray(state.priorities).reshape(-1)


def check_sums(state):
    """Stored block sums vs a float64 recomputation from the stored priorities."""
    ref = np.asarray(state.priorities, np.float64).sum(1)
    np.testing.assert_allclose(np.asarray(state.block_sums, np.float64), ref, rtol=2e-6, atol=0)


def assert_tagged(batch: Transition, ids):
    ids = np.asarray(ids, np.float32)
    np.testing.assert_array_equal(np.asarray(batch.reward), ids)
    np.testing.assert_array_equal(np.asarray(batch.obs), ids[:, None] + np.arange(OBS))
    np.testing.assert_array_equal(np.asarray(batch.terminated), ids.astype(int) % 2 == 1)


add = jax.jit(replay.add)
set_priorities = jax.jit(replay.set_priorities)


@functools.partial(jax.jit, static_argnums=(2, 3))
def draw(state, key, n_batches, batch_size):
    """Indices of n_batches prioritized batches: [n_batches * batch_size]."""
    keys = jax.random.split(key, n_batches)
    return jax.lax.map(lambda k: replay.sample_prioritized(state, k, batch_size)[1], keys).reshape(
        -1
    )


def chi_square_pvalue(indices: np.ndarray, p: np.ndarray) -> float:
    """Goodness of fit of sample counts to p (float64), pooling cells expected below 5."""
    p = np.asarray(p, np.float64)
    n = len(indices)
    counts = np.bincount(indices, minlength=len(p)).astype(np.float64)
    assert counts[p == 0].sum() == 0, "a zero-priority index was sampled"
    expected = n * p / p.sum()
    big = expected >= 5
    obs = np.append(counts[big], counts[~big].sum())
    exp = np.append(expected[big], expected[~big].sum())
    if exp[-1] < 5:
        obs, exp = obs[:-1], exp[:-1]
        obs[-1] += counts[~big].sum()
        exp[-1] += expected[~big].sum()
    return stats.chisquare(obs, exp * (n / exp.sum())).pvalue


def test_init_layout_and_checks():
    s = replay.init(make(np.arange(10)), capacity=7, block_size=4)
    assert (s.n_offline, s.capacity, s.block_size) == (10, 7, 4)
    assert s.priorities.shape == (5, 4)  # ceil(17 / 4) blocks
    np.testing.assert_array_equal(flat_p(s), [1.0] * 10 + [0.0] * 10)
    assert int(s.ptr) == 0 and int(s.count) == 0
    assert s.online.obs.shape == (7, OBS) and s.online.terminated.dtype == jnp.bool_
    check_sums(s)
    with pytest.raises(ValueError, match="init_online_fraction"):
        replay.init(make(np.arange(10)), capacity=7, init_online_fraction=1.0)
    with pytest.raises(ValueError, match="capacity 7"):
        replay.add(s, make(np.arange(8)))
    with pytest.raises(ValueError, match="trailing shape"):
        replay.add(s, make(np.arange(2)).replace(obs=jnp.zeros((2, OBS + 1))))
    with pytest.raises(ValueError, match="mode"):
        replay.sample(s, jax.random.key(0), 4, mode="rlpd")


def test_ring_wraparound_and_capacity():
    m, c = 10, 7
    s = replay.init(make(np.arange(m)), capacity=c, steps_per_epoch=1, block_size=4)
    p0 = float(s.max_priority)  # 10
    s = add(s, make([100, 101, 102]))
    assert int(s.ptr) == 3 and int(s.count) == 3
    s = set_priorities(s, jnp.array([m, m + 1]), jnp.array([0.25, 0.5]))  # below p0: max unchanged
    assert float(s.max_priority) == pytest.approx(p0)
    ids = 103
    for chunk in (3, 3, 3):  # 12 online transitions in all: the ring wraps
        s = add(s, make(np.arange(ids, ids + chunk)))
        ids += chunk
    assert int(s.ptr) == 12 % c and int(s.count) == c
    newest = {(i - 100) % c: i for i in range(100, ids)}  # slot -> last id written there
    assert_tagged(s.online, [newest[j] for j in range(c)])
    # slots 0, 1 were rewritten to 0.25, 0.5, then overwritten: they carry the new priority again
    np.testing.assert_array_equal(flat_p(s)[m : m + c], np.full(c, p0, np.float32))
    np.testing.assert_array_equal(flat_p(s)[m + c :], 0.0)
    check_sums(s)
    # a whole ring's worth at once, starting mid-ring
    s = add(s, make(np.arange(200, 200 + c)))
    assert int(s.ptr) == 12 % c and int(s.count) == c
    assert_tagged(s.online, [200 + (j - 12) % c for j in range(c)])
    check_sums(s)


def test_gather_and_modes_return_the_indexed_transitions():
    m, c = 6, 9
    s = replay.init(make(np.arange(m)), capacity=c, block_size=4)
    s = add(s, make(np.arange(100, 104)))
    ids_of = np.r_[np.arange(m), np.arange(100, 104)]
    for mode in ("balanced", "uniform", "symmetric"):
        batch, idx = jax.jit(replay.sample, static_argnums=(2, 3))(s, jax.random.key(1), 64, mode)
        idx = np.asarray(idx)
        assert idx.dtype == np.int32 and idx.shape == (64,) and idx.max() < m + 4
        assert_tagged(batch, ids_of[idx])
        np.testing.assert_array_equal(np.asarray(replay.is_online(s, idx)), idx >= m)


def test_empty_online_slots_never_sampled():
    m, c = 5, 100
    s = replay.init(make(np.arange(m)), capacity=c, block_size=8)
    s = add(s, make([100, 101, 102]))
    s = set_priorities(s, jnp.arange(m + 3), jnp.array([1e-3] * m + [1e3] * 3))
    idx = np.asarray(draw(s, jax.random.key(0), 40, 1000))
    assert idx.max() == m + 2 and idx.min() >= 0
    # offline only (nothing online yet): never an online index
    s = replay.init(make(np.arange(m)), capacity=c, block_size=8)
    assert np.asarray(draw(s, jax.random.key(1), 10, 1000)).max() < m


def test_sampling_frequencies_match_priorities():
    m, c = 300, 200
    s = replay.init(make(np.arange(m)), capacity=c, block_size=16)
    s = add(s, make(np.arange(1000, 1000 + c)))
    rng = np.random.default_rng(0)
    p = (10.0 ** rng.uniform(-3, 3, m + c)).astype(np.float32)
    p[:5] = 1e3  # both ends of the clip range in one block
    p[5:16] = 1e-3
    s = set_priorities(s, jnp.arange(m + c), jnp.asarray(p))
    np.testing.assert_array_equal(flat_p(s)[: m + c], p)
    check_sums(s)
    idx = np.asarray(draw(s, jax.random.key(2), 250, 4000))
    full = np.zeros(s.priorities.size)
    full[: m + c] = p
    assert chi_square_pvalue(idx, full) > 1e-3


@pytest.mark.slow  # 100,000 rewrites
def test_no_drift_after_many_rewrites():
    m, c, b, steps = 300, 212, 8, 100_000
    s = replay.init(make(np.arange(m)), capacity=c, block_size=16)
    s = add(s, make(np.arange(1000, 1000 + c)))
    rng = np.random.default_rng(1)
    idx = rng.integers(0, m + c, (steps, b)).astype(np.int32)  # repeats included
    vals = (10.0 ** rng.uniform(-3, 3, (steps, b))).astype(np.float32)

    @jax.jit
    def rewrite(state, idx, vals):
        step = lambda st, x: (replay.set_priorities(st, *x), None)
        return jax.lax.scan(step, state, (jnp.asarray(idx), jnp.asarray(vals)))[0]

    s = rewrite(s, idx, vals)
    ref = np.zeros(s.priorities.size, np.float32)
    ref[:m] = 1.0
    ref[m : m + c] = float(replay.init(make(np.arange(m)), c).max_priority)
    for i_row, v_row in zip(idx, vals, strict=True):  # the documented rule: last occurrence wins
        ref[i_row] = v_row  # numpy assigns repeated indices in order
    np.testing.assert_array_equal(flat_p(s), ref)
    check_sums(s)
    total64 = ref.astype(np.float64).sum()
    assert abs(float(jnp.sum(s.block_sums)) - total64) <= 1e-6 * total64
    assert float(s.max_priority) == pytest.approx(float(vals.max()))
    assert chi_square_pvalue(np.asarray(draw(s, jax.random.key(3), 250, 4000)), ref) > 1e-3


@pytest.mark.parametrize("f", [0.5, 0.2])
def test_initial_priority_gives_online_fraction_after_one_epoch(f):
    m, steps = 1000, 50
    s = replay.init(make(np.arange(m)), capacity=200, init_online_fraction=f, steps_per_epoch=steps)
    assert float(s.max_priority) == pytest.approx(m * f / ((1 - f) * steps), rel=1e-6)

    @jax.jit
    def one_epoch(state):  # one transition per environment step
        step = lambda st, i: (
            replay.add(st, jax.tree.map(lambda x: x[i][None], make(np.arange(steps)))),
            None,
        )
        return jax.lax.scan(step, state, jnp.arange(steps))[0]

    s = one_epoch(s)
    assert int(s.count) == steps
    assert float(replay.online_mass_fraction(s)) == pytest.approx(f, rel=1e-5)
    idx = np.asarray(draw(s, jax.random.key(4), 20, 1000))
    assert np.mean(idx >= m) == pytest.approx(f, abs=0.015)


def test_running_max_grows_with_rewrites():
    m = 20
    s = replay.init(make(np.arange(m)), capacity=10, steps_per_epoch=10, block_size=8)
    assert float(s.max_priority) == pytest.approx(2.0)
    s = set_priorities(s, jnp.array([0, 3, 3, 50]), jnp.array([1.5, 7.0, 5.0, 99.0]))
    np.testing.assert_array_equal(flat_p(s)[[0, 3]], [1.5, 5.0])  # last repeat wins
    assert float(s.max_priority) == pytest.approx(7.0)  # every valid value; 50 is not filled
    s = add(s, make([100]))
    assert flat_p(s)[m] == pytest.approx(7.0)
    check_sums(s)


def test_uniform_and_symmetric_online_fraction():
    m, c, n_on = 600, 1000, 200
    s = replay.init(make(np.arange(m)), capacity=c, block_size=32)
    s = add(s, make(np.arange(10_000, 10_000 + n_on)))
    sample = jax.jit(jax.vmap(replay.sample, in_axes=(None, 0, None, None)), static_argnums=(2, 3))
    keys = jax.random.split(jax.random.key(5), 50)
    _, idx = sample(s, keys, 255, "uniform")
    idx = np.asarray(idx)
    assert idx.max() < m + n_on
    assert np.mean(idx >= m) == pytest.approx(n_on / (m + n_on), abs=0.01)
    _, idx = sample(s, keys, 255, "symmetric")
    online = np.asarray(idx) >= m
    np.testing.assert_array_equal(online.sum(1), 128)  # B - B // 2 online in every batch
    assert np.asarray(idx).max() < m + n_on


def test_vmap_over_runs():
    r, m, c, b = 3, 40, 30, 64
    offline = jax.tree.map(
        lambda *xs: jnp.stack(xs), *[make(np.arange(m) + 1000 * i) for i in range(r)]
    )
    init = jax.jit(
        jax.vmap(functools.partial(replay.init, capacity=c, steps_per_epoch=10, block_size=8))
    )
    states = init(offline)
    new = jax.tree.map(
        lambda *xs: jnp.stack(xs), *[make(np.arange(500, 520) + 1000 * i) for i in range(r)]
    )
    states = jax.jit(jax.vmap(replay.add))(states, new)
    keys = jax.random.split(jax.random.key(6), r)
    sample_one = jax.jit(replay.sample_prioritized, static_argnums=2)

    @jax.jit
    @jax.vmap
    def step(state, key):
        batch, idx = replay.sample_prioritized(state, key, b)
        return replay.set_priorities(state, idx, (batch.reward + 1.0) / 100.0), batch, idx

    states2, batch, idx = step(states, keys)
    assert states2.priorities.shape == (r,) + states.priorities.shape[1:]
    for i in range(r):
        one = jax.tree.map(lambda x, i=i: x[i], states)
        batch_i, idx_i = sample_one(one, keys[i], b)
        np.testing.assert_array_equal(np.asarray(idx[i]), np.asarray(idx_i))
        np.testing.assert_array_equal(np.asarray(batch.reward[i]), np.asarray(batch_i.reward))
        assert np.all((np.asarray(batch_i.reward) // 1000) == i)
        one2 = set_priorities(one, idx_i, (batch_i.reward + 1.0) / 100.0)
        np.testing.assert_array_equal(
            np.asarray(states2.priorities[i]), np.asarray(one2.priorities)
        )
        np.testing.assert_array_equal(
            np.asarray(states2.block_sums[i]), np.asarray(one2.block_sums)
        )
