"""Independent numpy references (float64) for the networks and the paper's equations."""

from __future__ import annotations

import numpy as np


def _dense_layers(tree):
    names = sorted(tree, key=lambda n: int(n.split("_")[-1]))
    return [(np.asarray(tree[n]["kernel"], np.float64), np.asarray(tree[n]["bias"], np.float64)) for n in names]


def mlp(layers, x):
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return x


def actor(params, obs):
    """flax Actor params -> (mu, log_std) in numpy."""
    out = mlp(_dense_layers(params["MLP_0"]), np.asarray(obs, np.float64))
    a = out.shape[-1] // 2
    return out[..., :a], np.clip(out[..., a:], -20.0, 2.0)


def twin_q(params, obs, act):
    """flax TwinCritic params -> q [2, B] in numpy."""
    layers = _dense_layers(params["VmapMLP_0"])
    x = np.concatenate([np.asarray(obs, np.float64), np.asarray(act, np.float64)], -1)
    return np.stack([mlp([(w[h], b[h]) for w, b in layers], x)[..., 0] for h in range(2)])


def member(tree, i):
    import jax

    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def mixture_moments(mu, std):
    """Eq. 2 from the paper's formula literally: mu [N,B,A], std [N,B,A]."""
    mu_e = mu.mean(0)
    var_e = (std**2 + mu**2).mean(0) - mu_e**2
    return mu_e, np.sqrt(var_e)


def tanh_gaussian_logp(u, mu, std):
    """log density of a = tanh(u), u ~ N(mu, std^2): change of variables, summed over dims."""
    logn = -0.5 * ((u - mu) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    return (logn - np.log(1.0 - np.tanh(u) ** 2)).sum(-1)


def arrays(tree):
    """A pytree's leaves as numpy arrays (typed PRNG keys as their raw data)."""
    import jax
    import jax.numpy as jnp

    def conv(x):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [conv(x) for x in jax.tree.leaves(tree)]
