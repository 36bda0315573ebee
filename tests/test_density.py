"""The density-ratio net: loss and priorities against numpy, ratios it learns, vmap, checks."""

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest

from upq_jax.replay import density
from upq_jax.types import Transition


def batch(obs, action) -> Transition:
    b = obs.shape[0]
    zeros = jnp.zeros((b,))
    return Transition(obs, action, zeros, obs, zeros.astype(bool), zeros.astype(bool))


def test_loss_and_priorities_match_numpy():
    cfg = density.DensityConfig(obs_dim=3, action_dim=2, hidden=(8, 8))
    state = density.init(jax.random.key(0), cfg)
    # spread the weights so w varies a lot (and hits exactly 0 for some inputs)
    leaves, tree = jax.tree.flatten(state.params)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    params = jax.tree.unflatten(
        tree, [x + jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    )
    state = state.replace(params=params)
    rng = np.random.default_rng(0)
    off_o, off_a = rng.normal(size=(64, 3)), rng.normal(size=(64, 2))
    on_o, on_a = rng.normal(size=(48, 3)) + 1.0, rng.normal(size=(48, 2))
    hp = density.DensityHParams.create(temperature=3.0, eps=1e-10)

    w_off, w_on = npref.density_w(params, off_o, off_a), npref.density_w(params, on_o, on_a)
    assert (w_off == 0).any() and (w_on > 0).sum() > 10  # exercises the relu and the low clip
    eps = 1e-10
    ref_loss = np.mean(-np.log(2 / (w_off + 1) + eps)) - np.mean(
        np.log(2 * w_on / (w_on + 1) + eps)
    )
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    new, metrics = jax.jit(density.update)(
        state, batch(f32(off_o), f32(off_a)), batch(f32(on_o), f32(on_a)), hp
    )
    assert float(metrics["loss"]) == pytest.approx(ref_loss, rel=1e-5)
    assert float(metrics["w_offline_mean"]) == pytest.approx(w_off.mean(), rel=1e-5)
    assert float(metrics["w_online_std"]) == pytest.approx(w_on.std(), rel=1e-5)
    assert not np.allclose(
        np.asarray(new.params["Dense_0"]["kernel"]), np.asarray(params["Dense_0"]["kernel"])
    )

    # priorities of online rows, some far out (w^(1/T) a thousand times the offline mean): both clips
    on_o = on_o * np.where(np.arange(48) % 4 == 0, 1e12, 1.0)[:, None]
    w_on = npref.density_w(params, on_o, on_a)
    p = jax.jit(density.priorities)(state, f32(on_o), f32(on_a), f32(off_o), f32(off_a), hp)
    ref_p = np.clip(w_on ** (1 / 3.0) / (np.mean(w_off ** (1 / 3.0)) + eps), 1e-3, 1e3)
    np.testing.assert_allclose(np.asarray(p), ref_p, rtol=1e-5)
    assert (ref_p == 1e-3).any() and (ref_p == 1e3).any() and ((ref_p > 1e-3) & (ref_p < 1e3)).any()


def test_checks():
    cfg = density.DensityConfig(obs_dim=3, action_dim=2, hidden=(8,))
    state = density.init(jax.random.key(0), cfg)
    hp = density.DensityHParams.create()
    good = batch(jnp.zeros((4, 3)), jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="obs dim 3"):
        density.update(state, good, batch(jnp.zeros((4, 4)), jnp.zeros((4, 2))), hp)
    with pytest.raises(ValueError, match="scalar"):
        density.update(state, good, good, hp.replace(lr=jnp.ones(2)))
    with pytest.raises(ValueError, match="obs_dim"):
        density.DensityConfig(obs_dim=0, action_dim=2)


CFG = density.DensityConfig(obs_dim=1, action_dim=1, hidden=(64, 64))


def far_from_one(key):
    """A net whose w is far from 1 and varies over the inputs: spread weights, output bias 3."""
    state = density.init(key, CFG)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda x: jnp.asarray(rng.normal(0.0, 1.0 / np.sqrt(max(x.shape[0], 2)), x.shape),
                                                jnp.float32), state.params)
    params["Dense_2"]["bias"] = jnp.full((1,), 3.0, jnp.float32)
    return state.replace(params=params)


def train(offline_fn, online_fn, steps=400, b=256, start=None):
    """Train a small net on samples drawn by offline_fn / online_fn(key, b) -> (obs, action),
    from `start` (default: a fresh net)."""
    hp = density.DensityHParams.create(lr=1e-3)

    @jax.jit
    def run(key, state):
        def step(state, k):
            k_off, k_on = jax.random.split(k)
            return density.update(
                state, batch(*offline_fn(k_off, b)), batch(*online_fn(k_on, b)), hp
            )

        return jax.lax.scan(step, state, jax.random.split(key, steps))

    k_init, k_steps = jax.random.split(jax.random.key(0))
    return run(k_steps, density.init(k_init, CFG) if start is None else start), hp


def uniform_box(lo, hi):
    """(obs, action) with obs ~ U[lo, hi], action ~ U[-1, 1]."""

    def draw(key, b):
        k_o, k_a = jax.random.split(key)
        return jax.random.uniform(k_o, (b, 1), minval=lo, maxval=hi), jax.random.uniform(
            k_a, (b, 1), minval=-1.0, maxval=1.0
        )

    return draw


def test_same_distribution_gives_ratio_one():
    """From a net far from w = 1 (w about 3), training on one distribution for both halves
    brings w to 1 everywhere (and every priority to about 1)."""
    data = uniform_box(-1.0, 1.0)
    start = far_from_one(jax.random.key(1))
    obs, act = data(jax.random.key(9), 4096)
    off_obs, off_act = data(jax.random.key(10), 256)
    w0 = CFG.apply(start.params, obs, act)
    assert float(jnp.mean(w0)) > 2.0
    (state, metrics), hp = train(data, data, start=start)
    w = CFG.apply(state.params, obs, act)
    assert float(jnp.mean(w)) == pytest.approx(1.0, abs=0.1)
    assert float(jnp.mean(jnp.abs(w - 1.0))) < 0.1
    assert float(metrics["loss"][-50:].mean()) == pytest.approx(0.0, abs=0.05)  # JS = 0 at w = 1
    p = density.priorities(state, obs, act, off_obs, off_act, hp)
    assert float(jnp.mean(jnp.abs(p - 1.0))) < 0.05


def test_disjoint_regions_push_ratio_up_and_down():
    # offline obs in [-1, 1], online [0, 2]: true ratio 0 on [-1, 0), 1 on [0, 1], inf on (1, 2]
    offline, online = uniform_box(-1.0, 1.0), uniform_box(0.0, 2.0)
    (state, _), hp = train(offline, online)
    w_at = lambda lo, hi: float(
        jnp.mean(state.config.apply(state.params, *uniform_box(lo, hi)(jax.random.key(3), 2048)))
    )
    assert w_at(1.2, 2.0) > 2.0  # online-only region
    assert w_at(-1.0, -0.2) < 0.3  # offline-only region
    assert 0.5 < w_at(0.2, 0.8) < 2.0  # shared region
    on_p = density.priorities(
        state, *online(jax.random.key(4), 256), *offline(jax.random.key(5), 256), hp
    )
    off_p = density.priorities(
        state, *offline(jax.random.key(6), 256), *offline(jax.random.key(5), 256), hp
    )
    # an untrained net (w = 1 up to its 3e-3 output init) gives priorities of 1 to both
    assert float(jnp.mean(on_p)) > 1.5 and float(jnp.mean(off_p)) < 0.97


def test_vmap_over_runs():
    cfg = density.DensityConfig(obs_dim=3, action_dim=2, hidden=(8,))
    states = jax.vmap(lambda k: density.init(k, cfg))(jax.random.split(jax.random.key(0), 2))
    hps = jax.tree.map(
        lambda *x: jnp.stack(x), *[density.DensityHParams.create(lr=lr) for lr in (0.0, 1e-2)]
    )
    off = batch(jnp.ones((16, 3)), jnp.ones((16, 2)))
    on = batch(-jnp.ones((16, 3)), jnp.ones((16, 2)))
    new, metrics = jax.jit(jax.vmap(density.update, in_axes=(0, None, None, 0)))(
        states, off, on, hps
    )
    assert metrics["loss"].shape == (2,)
    for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(states.params), strict=True):
        np.testing.assert_array_equal(a[0], b[0])  # lr 0: unchanged
        assert not np.array_equal(a[1], b[1])


@pytest.mark.parametrize("scheme", ["torch", "rlkit"])
def test_init_schemes_draw_their_references_bounds(scheme):
    """Hidden kernels U(+-b): torch (PyTorch's nn.Linear) b = 1/sqrt(fan_in); rlkit (Off2OnRL's
    `fanin_init`, which reads a torch weight's output width) b = 1/sqrt(fan_out) = 1/16 at width
    256. Hidden biases 0, the output layer U(+-3e-3) with bias 1 in both."""
    obs_dim, action_dim = 17, 6
    params = density.init(jax.random.key(0), density.DensityConfig(obs_dim, action_dim, (256, 256), scheme)).params
    for name, fan_in in (("Dense_0", obs_dim + action_dim), ("Dense_1", 256)):
        k = np.asarray(params[name]["kernel"])
        bound = 1 / np.sqrt(fan_in if scheme == "torch" else k.shape[1])
        # uniform draws: the largest of thousands within 1% of the bound, the std bound / sqrt(3)
        assert np.abs(k).max() <= bound and np.abs(k).max() > 0.99 * bound, name
        assert k.std() == pytest.approx(bound / np.sqrt(3), rel=0.03), name
        np.testing.assert_array_equal(np.asarray(params[name]["bias"]), 0.0)
    assert np.abs(np.asarray(params["Dense_2"]["kernel"])).max() <= 3e-3
    np.testing.assert_array_equal(np.asarray(params["Dense_2"]["bias"]), 1.0)


def test_unknown_init_scheme_is_one_line():
    with pytest.raises(ValueError, match=r"unknown density-net initialisation 'xavier'; valid: torch, rlkit"):
        density.DensityConfig(3, 2, init_scheme="xavier")
