"""Eq. 1-3 and the tanh-Gaussian against numpy references."""

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest

from upq_jax import distributions as D
from upq_jax.agents import ensemble as E
from upq_jax.networks import AgentSpec


def test_mixture_moments_match_numpy():
    rng = np.random.default_rng(0)
    mu = rng.normal(size=(4, 7, 3))
    log_std = rng.uniform(-2, 1, size=(4, 7, 3))
    mu_e, std_e = E.ensemble_gaussian(jnp.asarray(mu, jnp.float32), jnp.asarray(log_std, jnp.float32))
    ref_mu, ref_std = npref.mixture_moments(mu, np.exp(log_std))
    np.testing.assert_allclose(mu_e, ref_mu, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(std_e, ref_std, rtol=1e-5, atol=1e-6)


def test_mixture_std_is_clipped_like_off2onrl():
    mu = jnp.zeros((2, 1, 1))
    _, std = E.ensemble_gaussian(mu, jnp.full((2, 1, 1), 5.0))  # sigma e^5 > e^2
    np.testing.assert_allclose(std, np.exp(2.0), rtol=1e-6)


def test_sampled_actions_match_the_mixture_of_the_members():
    """Eq. 2 against the mixture itself: pre-tanh samples of `sample_ensemble_action` (many keys)
    have the mean and variance of numpy draws from (1/N) sum_i N(mu_i, sigma_i^2) of the members'
    own heads (npref's forward pass), and the actions and log-densities are tanh of them and the
    change of variables of N(mu_E, std_E) with numpy's moments."""
    spec = AgentSpec(4, 2, (16,))
    params = E.init_members(spec.init_actor, jax.random.key(0), 4)
    rng = np.random.default_rng(0)
    out = f"Dense_{len(spec.hidden)}"  # members' means and stds well apart
    bias = np.concatenate([rng.normal(0.0, 0.8, (4, 2)), rng.uniform(-1.2, -0.3, (4, 2))], 1)
    params["MLP_0"][out]["bias"] = jnp.asarray(bias, jnp.float32)
    obs = jnp.ones((1, 4))
    heads = [npref.actor(npref.member(params, i), np.ones((1, 4))) for i in range(4)]
    mus, stds = np.stack([m[0][0] for m in heads]), np.exp(np.stack([s[1][0] for s in heads]))  # [N, A]
    n = 200_000
    pick = rng.integers(0, 4, n)
    mixture = mus[pick] + stds[pick] * rng.normal(size=(n, 2))  # numpy draws of the mixture
    sample = jax.jit(jax.vmap(lambda k: E.sample_ensemble_action(spec.actor_apply, params, obs, k)))
    actions, logp = (np.asarray(x, np.float64) for x in sample(jax.random.split(jax.random.key(1), n)))
    assert actions.shape == (n, 1, 2) and logp.shape == (n, 1) and np.all(np.abs(actions) < 1.0)
    u = np.arctanh(actions[:, 0])
    se = mixture.std(0) / np.sqrt(n)
    assert np.all(np.abs(u.mean(0) - mixture.mean(0)) < 6 * se), (u.mean(0), mixture.mean(0), se)
    np.testing.assert_allclose(u.var(0), mixture.var(0), rtol=0.02)
    mu_e, std_e = npref.mixture_moments(mus, stds)
    assert np.abs(std_e - stds.mean(0)).max() > 0.05  # the spread of the means counts
    np.testing.assert_allclose(logp[:, 0], npref.tanh_gaussian_logp(u, mu_e, std_e), rtol=1e-3, atol=1e-3)


def test_tanh_gaussian_log_prob_is_change_of_variables():
    mu, std = np.array([0.3, -1.2]), np.array([0.5, 1.5])
    a = np.array([[0.1, -0.7], [-0.95, 0.99], [0.5, 0.0]])
    got = D.tanh_gaussian_log_prob(jnp.asarray(a), jnp.asarray(mu), jnp.asarray(std))
    # Numerical reference: differentiate the CDF P(tanh(u) <= a) = Phi((atanh a - mu) / std).
    from scipy.stats import norm

    h = 1e-6
    cdf = lambda x: norm.cdf((np.arctanh(x) - mu) / std)
    dens = (cdf(a + h) - cdf(a - h)) / (2 * h)
    np.testing.assert_allclose(got, np.log(dens).sum(-1), rtol=1e-4)
    np.testing.assert_allclose(got, npref.tanh_gaussian_logp(np.arctanh(a), mu, std), rtol=1e-4)


def test_tanh_gaussian_density_integrates_to_one():
    grid = np.linspace(-1 + 1e-7, 1 - 1e-7, 400_001)
    logp = D.tanh_gaussian_log_prob(jnp.asarray(grid[:, None]), jnp.array([0.4]), jnp.array([0.8]))
    assert abs(np.trapezoid(np.exp(np.asarray(logp, np.float64)), grid) - 1.0) < 1e-3


def test_sample_log_prob_consistent_with_density():
    mu, std = jnp.array([0.2, -0.4, 0.5]), jnp.array([0.3, 0.7, 0.5])  # away from float32 saturation
    a, logp = D.tanh_gaussian_sample(jax.random.key(3), mu, std, (1000,))
    np.testing.assert_allclose(logp, D.tanh_gaussian_log_prob(a, mu, std), rtol=2e-3, atol=2e-3)


def test_ensemble_q_and_uncertainty():
    q = np.random.default_rng(1).normal(size=(4, 2, 9))
    mq = E.member_q(jnp.asarray(q))
    np.testing.assert_allclose(mq, q.min(1), rtol=1e-6)
    np.testing.assert_allclose(E.ensemble_q(mq), q.min(1).mean(0), rtol=1e-5)
    np.testing.assert_allclose(E.uncertainty(mq), q.min(1).std(0), rtol=1e-5)  # population std
    assert float(E.uncertainty(jnp.ones((4, 3))).max()) == 0.0


def test_vmapped_member_apply_equals_separate_applies():
    spec = AgentSpec(5, 3, (16, 16))
    critic = E.init_members(spec.init_critic, jax.random.key(0), 4)
    actor = E.init_members(spec.init_actor, jax.random.key(1), 4)
    obs = jax.random.normal(jax.random.key(2), (8, 5))
    act = jnp.tanh(jax.random.normal(jax.random.key(3), (8, 3)))
    q, (mu, log_std) = jax.jit(lambda c, a: (E.apply_members(spec.critic_apply, c, obs, act),
                                             E.apply_members(spec.actor_apply, a, obs)))(critic, actor)
    assert q.shape == (4, 2, 8) and mu.shape == (4, 8, 3)
    one = jax.jit(lambda c, a: (spec.critic_apply(c, obs, act), spec.actor_apply(a, obs)[0]))
    for i in range(4):
        qi, mui = one(npref.member(critic, i), npref.member(actor, i))
        np.testing.assert_allclose(q[i], qi, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(mu[i], mui, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(q[i], npref.twin_q(npref.member(critic, i), obs, act), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(log_std[i], npref.actor(npref.member(actor, i), obs)[1], rtol=1e-5, atol=1e-6)


def test_critic_with_copied_input_is_the_same_function():
    """`copy_input` (one input copy per twin head, CQL's layout) changes the program, not Q."""
    spec = AgentSpec(5, 3, (16, 16))
    critic = spec.init_critic(jax.random.key(0))
    obs = jax.random.normal(jax.random.key(2), (7, 8, 5))
    act = jnp.tanh(jax.random.normal(jax.random.key(3), (7, 8, 3)))
    q = spec.critic_apply(critic, obs, act, copy_input=True)
    assert q.shape == (2, 7, 8)
    np.testing.assert_allclose(q, spec.critic_apply(critic, obs, act), rtol=1e-6, atol=1e-7)
    ref = npref.twin_q(jax.tree.map(np.asarray, critic), obs.reshape(-1, 5), act.reshape(-1, 3)).reshape(2, 7, 8)
    np.testing.assert_allclose(q, ref, rtol=1e-5, atol=1e-6)


def test_bias_in_matmul_dense_is_nn_dense():
    """Same parameter tree and init as nn.Dense, same output, same gradients (to float32 rounding)."""
    import flax.linen as nn

    from upq_jax.networks import BiasInMatmulDense

    x = jax.random.normal(jax.random.key(4), (6, 9, 5))
    ref, new = nn.Dense(8), BiasInMatmulDense(8, kernel_init=nn.initializers.lecun_normal())
    p_ref, p_new = ref.init(jax.random.key(5), x), new.init(jax.random.key(5), x)
    assert jax.tree.structure(p_ref) == jax.tree.structure(p_new)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(p_ref), jax.tree.leaves(p_new), strict=True))
    p = jax.tree.map(lambda a: a + 0.1, p_ref)  # a non-zero bias
    np.testing.assert_allclose(new.apply(p, x), ref.apply(p, x), rtol=1e-6, atol=1e-6)
    loss = lambda m: lambda q: jnp.sum(jnp.sin(m.apply(q, x)))  # noqa: E731
    for a, b in zip(jax.tree.leaves(jax.grad(loss(new))(p)), jax.tree.leaves(jax.grad(loss(ref))(p)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_members_are_initialised_independently():
    spec = AgentSpec(5, 3, (16,))
    critic = E.init_members(spec.init_critic, jax.random.key(0), 3)
    k = critic["VmapMLP_0"]["Dense_0"]["kernel"]
    assert not np.allclose(k[0], k[1]) and not np.allclose(k[0, 0], k[0, 1])  # members and twins


def test_num_members_rejects_mixed_leading_axes():
    with pytest.raises(ValueError, match="leading member axis"):
        E.num_members({"a": jnp.zeros((4, 2)), "b": jnp.zeros((3, 2))})
