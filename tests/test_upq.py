"""The UPQ update (Eq. 3-6): targets against numpy, sweeps by vmap, no recompiles, bad input
(the whole update against numpy, and N = 1 against plain SAC: test_updates_numpy.py)."""

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest

from upq_jax import pytree
from upq_jax.agents import upq
from upq_jax.bench import random_batch
from upq_jax.networks import AgentSpec

SPEC = AgentSpec(5, 3, (16, 16))
N, B = 4, 32


def make_batch(key, b=B, spec=SPEC, done_frac=0.25):
    return random_batch(key, spec, b, done_frac)


def perturbed_state(target="member", seed=0):
    """A state whose target critics differ from the critics (so U > 0 and members differ)."""
    cfg = upq.UPQConfig(SPEC, N, target)
    st = upq.init(jax.random.key(seed), cfg, init_alpha=0.7)
    tc = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.key(seed + 1), x.shape), st.critic)
    return st.replace(target_critic=tc)


def numpy_target(state, batch, a_next, logp_next, beta, gamma, mode):
    """Eq. 3-4 by hand: per-member min-twin target Q, population std, penalised target."""
    q = np.stack([npref.twin_q(npref.member(state.target_critic, i), batch.next_obs, a_next).min(0) for i in range(N)])
    u = np.sqrt(((q - q.mean(0)) ** 2).mean(0))
    alpha = float(np.exp(state.log_alpha))
    v = q if mode == "member" else q.mean(0, keepdims=True)
    v = v - alpha * np.asarray(logp_next, np.float64) - beta * u
    y = np.asarray(batch.reward, np.float64) + gamma * (1 - np.asarray(batch.terminated, np.float64)) * v
    return y, u


@pytest.mark.parametrize("mode", ["member", "ensemble"])
@pytest.mark.parametrize("beta", [0.0, 0.01, 0.5])
def test_target_and_uncertainty_match_numpy(mode, beta):
    state = perturbed_state(mode)
    batch = make_batch(jax.random.key(3))
    # a' ~ pi_E(s') drawn by hand in numpy from the members' heads (Eq. 2), with its log-density.
    mus, log_stds = zip(*[npref.actor(npref.member(state.actor, i), batch.next_obs) for i in range(N)], strict=False)
    mu_e, std_e = npref.mixture_moments(np.stack(mus), np.exp(np.stack(log_stds)))
    u_pre = mu_e + std_e * np.random.default_rng(0).normal(size=mu_e.shape)
    a_next, logp = np.tanh(u_pre), npref.tanh_gaussian_logp(u_pre, mu_e, std_e)
    hp = upq.UPQHParams.create(SPEC.action_dim, beta=beta, gamma=0.9)
    y, u = jax.jit(upq.td_target)(state, batch, jnp.asarray(a_next, jnp.float32), jnp.asarray(logp, jnp.float32), hp)
    y_ref, u_ref = numpy_target(state, batch, a_next, logp, beta, 0.9, mode)
    assert y.shape == ((N, B) if mode == "member" else (1, B))
    np.testing.assert_allclose(u, u_ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(y, y_ref, rtol=1e-4, atol=1e-4)
    assert float(np.abs(u_ref).max()) > 1e-2  # the penalty is actually exercised


def test_beta_zero_member_target_is_off2onrl():
    """Off2OnRL's code: q_target[i] = r + (1-d) gamma (min(Qt1_i, Qt2_i)(s',a') - alpha log pi(a'|s'))."""
    state = perturbed_state("member")
    batch = make_batch(jax.random.key(5))
    a_next = jnp.tanh(jax.random.normal(jax.random.key(6), (B, SPEC.action_dim)))
    logp = jax.random.normal(jax.random.key(7), (B,))
    hp = upq.UPQHParams.create(SPEC.action_dim, beta=0.0)
    y, _ = upq.td_target(state, batch, a_next, logp, hp)
    alpha = float(np.exp(state.log_alpha))
    for i in range(N):
        qt = npref.twin_q(npref.member(state.target_critic, i), batch.next_obs, a_next)
        not_done = 1 - np.asarray(batch.terminated)
        ref = np.asarray(batch.reward) + not_done * 0.99 * (np.minimum(qt[0], qt[1]) - alpha * np.asarray(logp))
        np.testing.assert_allclose(y[i], ref, rtol=1e-4, atol=1e-4)


@pytest.mark.slow  # test_finetune.py compares the vmapped sweep with un-vmapped runs in the fast tier
def test_vmapped_update_over_betas_equals_separate_updates():
    state = perturbed_state()
    batch = make_batch(jax.random.key(1))
    betas = [0.1, 0.01, 0.0]
    hps = [upq.UPQHParams.create(SPEC.action_dim, beta=b) for b in betas]
    keys = jax.random.split(jax.random.key(2), 3)
    states = pytree.stack([state] * 3)
    swept, m = jax.jit(jax.vmap(upq.update, in_axes=(0, None, 0, 0)))(states, batch, keys, pytree.stack(hps))
    for r in range(3):
        single, ms = jax.jit(upq.update)(state, batch, keys[r], hps[r])
        for a, b in zip(jax.tree.leaves(pytree.index(swept, r)), jax.tree.leaves(single), strict=True):
            np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(m["critic_loss"][r], ms["critic_loss"], rtol=1e-5)
    assert not np.allclose(m["target_mean"][0], m["target_mean"][2])  # betas really differ


def test_new_beta_never_retraces():
    traces = []

    def counted(state, batch, key, hp):
        traces.append(1)
        return upq.update(state, batch, key, hp)

    f = jax.jit(counted)
    state, batch = perturbed_state(), make_batch(jax.random.key(0))
    for beta in (0.1, 0.01, 0.001, 0.0):
        state, _ = f(state, batch, jax.random.key(1), upq.UPQHParams.create(SPEC.action_dim, beta=beta, tau=0.01))
    assert len(traces) == 1


@pytest.mark.slow  # a learning check; the fast tier checks the update against numpy
def test_repeated_updates_reduce_critic_loss():
    state = upq.init(jax.random.key(0), upq.UPQConfig(SPEC, N))
    batch = make_batch(jax.random.key(1), b=64)
    hp = upq.UPQHParams.create(SPEC.action_dim, beta=0.01, critic_lr=1e-3)

    def body(s, k):
        s, m = upq.update(s, batch, k, hp)
        return s, m

    state, m = jax.jit(lambda s, ks: jax.lax.scan(body, s, ks))(state, jax.random.split(jax.random.key(2), 300))
    losses = np.asarray(m["critic_loss"])
    assert np.all(np.isfinite(losses)) and all(np.isfinite(np.asarray(v)).all() for v in m.values())
    assert losses[-20:].mean() < 0.5 * losses[:20].mean()
    assert int(state.step) == 300


def test_bad_inputs_give_clear_errors():
    state, hp = perturbed_state(), upq.UPQHParams.create(SPEC.action_dim)
    bad_obs = make_batch(jax.random.key(0), spec=AgentSpec(7, 3))
    with pytest.raises(ValueError, match=r"batch.obs has shape \(32, 7\), expected \(32, 5\)"):
        upq.update(state, bad_obs, jax.random.key(0), hp)
    batch = make_batch(jax.random.key(0))
    with pytest.raises(ValueError, match="batch.reward has shape"):
        upq.update(state, batch.replace(reward=batch.reward[:10]), jax.random.key(0), hp)
    three = state.replace(critic=jax.tree.map(lambda x: x[:3], state.critic))
    with pytest.raises(ValueError, match="state.critic has 3 members but config.n_members=4"):
        upq.update(three, batch, jax.random.key(0), hp)
    with pytest.raises(ValueError, match="hparams.beta has shape"):
        upq.update(state, batch, jax.random.key(0), hp.replace(beta=jnp.zeros(3)))
    with pytest.raises(ValueError, match="critic parameters have 4 members"):
        upq.from_members(upq.UPQConfig(SPEC, 3), jax.tree.map(lambda x: x[:3], state.actor), state.critic)
    with pytest.raises(ValueError, match="target must be"):
        upq.UPQConfig(SPEC, 4, "mean")
