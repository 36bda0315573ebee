"""The networks' matmul precisions (`upq_jax.networks`): the same parameters in every mode, float32
against the float64 numpy reference, bfloat16 against one whose matmul operands are rounded to
bfloat16 (products and sums exact, as float32 accumulation of bfloat16 products nearly is), and
bfloat16- / float16-activations by the dtypes of their programs' matmuls, against the reference to
their rounding, and (float16) by weight gradients below float16's range."""

import re
from functools import partial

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
    ref_mu, ref_ls = npref.actor(npref.f64(actor), obs, mlp_fn=_mlp_bf16)
    np.testing.assert_allclose(mu, ref_mu, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(log_std, ref_ls, rtol=1e-5, atol=1e-5)
    assert np.max(np.abs(mu - npref.actor(npref.f64(actor), obs)[0])) > 1e-3  # rounding is real
    for copy_input in (False, True):
        q = spec.critic_apply(critic, obs, act, copy_input=copy_input)
        assert q.dtype == jnp.float32
        ref = npref.twin_q(npref.f64(critic), obs, act, mlp_fn=partial(_mlp_bf16, bias_in_matmul_first=copy_input))
        np.testing.assert_allclose(q, ref, rtol=1e-5, atol=1e-5)
    grads = jax.grad(lambda c: jnp.sum(spec.critic_apply(c, obs, act)))(critic)
    assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(grads))


def _matmul_dtypes(fn, *args):
    """(lhs, rhs, result) element types of every dot_general in fn's lowered program, in order."""
    text = jax.jit(fn).lower(*args).as_text()
    t = r"tensor<(?:[0-9?]+x)*(\w+)>"  # the element type of a tensor<2x8x16xbf16>
    pattern = rf"stablehlo\.dot_general.*?:\s*\({t}, {t}\) -> {t}"
    return re.findall(pattern, text)


LOW = {"bfloat16-activations": ("bf16", 0.03), "float16-activations": ("f16", 0.004)}  # dtype, tolerance


@pytest.mark.parametrize("precision", list(LOW))
def test_low_precision_activations_keep_the_hidden_layers_low_and_the_output_in_float32(precision):
    low, tol = LOW[precision]
    spec = AgentSpec(OBS, ACT, HIDDEN, precision)
    actor, critic = _params(spec, 0)
    obs, act = _inputs()
    hidden, output = (low, low, low), (low, low, "f32")
    expected = [hidden] * len(HIDDEN) + [output]
    assert _matmul_dtypes(spec.actor_apply, actor, obs) == expected
    for copy_input in (False, True):
        assert _matmul_dtypes(lambda c, o, a: spec.critic_apply(c, o, a, copy_input), critic, obs, act) == expected
    bf16 = AgentSpec(OBS, ACT, HIDDEN, "bfloat16")
    assert _matmul_dtypes(bf16.actor_apply, actor, obs) == [("bf16", "bf16", "f32")] * 3

    mu, log_std = spec.actor_apply(actor, obs)
    assert mu.dtype == log_std.dtype == jnp.float32
    ref_mu = npref.actor(npref.f64(actor), obs)[0]
    scale = np.max(np.abs(ref_mu))
    np.testing.assert_allclose(mu, ref_mu, atol=tol * scale)
    assert np.max(np.abs(mu - ref_mu)) > 1e-5 * scale  # the rounding is real
    dq = np.ones((2, ROWS))
    ref_q, ref_grads, ref_da = npref.twin_q_grad(npref.f64(critic), obs, act, dq)
    for copy_input in (False, True):
        q, (grads, da) = jax.value_and_grad(lambda c, a: jnp.sum(spec.critic_apply(c, obs, a, copy_input)),
                                            argnums=(0, 1))(critic, act)
        np.testing.assert_allclose(q, ref_q.sum(), rtol=tol)
        np.testing.assert_allclose(da, ref_da, atol=2 * tol * np.max(np.abs(ref_da)))
        for g, ref in zip(jax.tree.leaves(grads), jax.tree.leaves(ref_grads), strict=True):
            assert g.dtype == jnp.float32
            np.testing.assert_allclose(g, ref, atol=2 * tol * np.max(np.abs(ref)))


def test_float16_activations_keep_weight_gradients_below_float16s_range():
    """An input feature of 1e-4 with gradients of 1e-4 per row gives its first-layer weights
    gradients of about 1e-8, below float16's smallest subnormal (6e-8): they are float32 sums of
    the float16 products, not float16 results (which would be 0)."""
    spec = AgentSpec(OBS, ACT, HIDDEN, "float16-activations")
    _, critic = _params(spec, 0)
    obs, act = _inputs()
    obs = obs.at[:, 0].multiply(1e-4)
    dq = np.full((2, ROWS), 1e-4)
    _, ref_grads, _ = npref.twin_q_grad(npref.f64(critic), obs, act, dq)
    for copy_input in (False, True):
        grads = jax.grad(lambda c: jnp.sum(1e-4 * spec.critic_apply(c, obs, act, copy_input)))(critic)
        kernel, ref = (t["VmapMLP_0"]["Dense_0"]["kernel"][:, 0] for t in (grads, ref_grads))  # [2 heads, H]
        assert np.max(np.abs(ref)) < 6e-8
        np.testing.assert_allclose(kernel, ref, rtol=0.02, atol=0.01 * np.max(np.abs(ref)))


def test_an_unknown_precision_is_refused_with_the_valid_ones():
    valid = "default, float32, bfloat16, bfloat16-activations, float16-activations"
    with pytest.raises(ValueError, match=f"unknown matmul precision 'fp8'; valid: {valid}$"):
        AgentSpec(OBS, ACT, HIDDEN, "fp8")
    with pytest.raises(ValueError, match="unknown matmul precision"):
        dot_general_for("tf32")
