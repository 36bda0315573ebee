"""The networks' matmul precisions (`upq_jax.networks`): the same parameters in every mode, float32
against the float64 numpy reference, bfloat16 against one whose matmul operands are rounded to
bfloat16 (products and sums exact, as float32 accumulation of bfloat16 products nearly is)."""

import jax
import jax.numpy as jnp
import ml_dtypes
import npref
import numpy as np
import pytest

from upq_jax.networks import PRECISIONS, AgentSpec, dot_general_for

OBS, ACT, HIDDEN, ROWS = 5, 3, (16, 16), 8


def _bf16(x):
    return np.asarray(np.asarray(x, np.float32).astype(ml_dtypes.bfloat16), np.float64)


def _mlp_bf16(layers, x, bias_in_matmul_first=False):
    """relu MLP whose matmul operands are rounded to bfloat16; the bias is added in float (or,
    for `BiasInMatmulDense`'s first layer, rounded as a row of the kernel)."""
    for i, (w, b) in enumerate(layers):
        x = _bf16(x) @ _bf16(w) + (_bf16(b) if i == 0 and bias_in_matmul_first else b)
        if i < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return x


def _params(spec, key):
    """Actor and critic parameters with O(1) outputs (the init's output layer is near zero)."""
    actor, critic = spec.init_actor(jax.random.key(key)), spec.init_critic(jax.random.key(key + 1))
    leaves, tree = jax.tree.flatten((actor, critic))
    keys = jax.random.split(jax.random.key(key + 2), len(leaves))
    noisy = [x + 0.3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    return jax.tree.unflatten(tree, noisy)


def _inputs():
    obs = jax.random.normal(jax.random.key(7), (ROWS, OBS))
    return obs, jnp.tanh(jax.random.normal(jax.random.key(8), (ROWS, ACT)))


def test_every_precision_has_the_same_parameters():
    trees = [(s.init_actor(jax.random.key(0)), s.init_critic(jax.random.key(1)))
             for s in (AgentSpec(OBS, ACT, HIDDEN, p) for p in PRECISIONS)]
    for t in trees[1:]:
        assert jax.tree.structure(t) == jax.tree.structure(trees[0])
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(t), jax.tree.leaves(trees[0]), strict=True))


@pytest.mark.parametrize("precision", ["default", "float32"])
def test_float32_precisions_match_the_float64_reference(precision):
    """On a CPU `default` is float32 too; on a GPU it is TF32 (not tested here)."""
    spec = AgentSpec(OBS, ACT, HIDDEN, precision)
    actor, critic = _params(spec, 0)
    obs, act = _inputs()
    mu, log_std = spec.actor_apply(actor, obs)
    ref_mu, ref_ls = npref.actor(npref.f64(actor), obs)
    np.testing.assert_allclose(mu, ref_mu, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(log_std, ref_ls, rtol=1e-5, atol=1e-5)
    for copy_input in (False, True):
        q = spec.critic_apply(critic, obs, act, copy_input=copy_input)
        np.testing.assert_allclose(q, npref.twin_q(npref.f64(critic), obs, act), rtol=1e-5, atol=1e-5)


def test_bfloat16_rounds_the_matmul_operands_and_keeps_float32_elsewhere():
    spec = AgentSpec(OBS, ACT, HIDDEN, "bfloat16")
    actor, critic = _params(spec, 0)
    obs, act = _inputs()
    mu, log_std = spec.actor_apply(actor, obs)
    assert mu.dtype == log_std.dtype == jnp.float32
    layers = npref._dense_layers(npref.f64(actor)["MLP_0"])
    out = _mlp_bf16(layers, np.asarray(obs, np.float64))
    np.testing.assert_allclose(mu, out[:, :ACT], rtol=1e-5, atol=1e-5)
    assert np.max(np.abs(mu - npref.actor(npref.f64(actor), obs)[0])) > 1e-3  # rounding is real
    x = np.concatenate([np.asarray(obs, np.float64), np.asarray(act, np.float64)], -1)
    heads = npref._dense_layers(npref.f64(critic)["VmapMLP_0"])
    for copy_input in (False, True):
        q = spec.critic_apply(critic, obs, act, copy_input=copy_input)
        assert q.dtype == jnp.float32
        ref = np.stack([_mlp_bf16([(w[h], b[h]) for w, b in heads], x, copy_input)[:, 0] for h in range(2)])
        np.testing.assert_allclose(q, ref, rtol=1e-5, atol=1e-5)
    grads = jax.grad(lambda c: jnp.sum(spec.critic_apply(c, obs, act)))(critic)
    assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(grads))


def test_an_unknown_precision_is_refused_with_the_valid_ones():
    with pytest.raises(ValueError, match="unknown matmul precision 'fp8'; valid: default, float32, bfloat16"):
        AgentSpec(OBS, ACT, HIDDEN, "fp8")
    with pytest.raises(ValueError, match="unknown matmul precision"):
        dot_general_for("tf32")
