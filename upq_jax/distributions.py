"""The tanh-squashed diagonal Gaussian: sampling and exact log-densities (one copy, used by all)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

_LOG_2PI = float(jnp.log(2.0 * jnp.pi))
_LOG_2 = float(jnp.log(2.0))


def gaussian_log_prob(u: jax.Array, mu: jax.Array, std: jax.Array) -> jax.Array:
    """log N(u; mu, diag std^2), summed over the last axis: ``[..., A] -> [...]``."""
    z = (u - mu) / std
    return jnp.sum(-0.5 * z**2 - jnp.log(std) - 0.5 * _LOG_2PI, axis=-1)


def tanh_log_det(u: jax.Array) -> jax.Array:
    """sum log(1 - tanh(u)^2) over the last axis, in the overflow-free form 2(log2 - u - softplus(-2u))."""
    return jnp.sum(2.0 * (_LOG_2 - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def tanh_gaussian_log_prob_pre_tanh(u: jax.Array, mu: jax.Array, std: jax.Array) -> jax.Array:
    """log-density of a = tanh(u) when u ~ N(mu, std^2): ``[..., A] -> [...]``."""
    return gaussian_log_prob(u, mu, std) - tanh_log_det(u)


def tanh_gaussian_log_prob(
    action: jax.Array, mu: jax.Array, std: jax.Array, eps: float = 1e-6
) -> jax.Array:
    """log-density of a given squashed action (clipped into (-1, 1) before atanh)."""
    a = jnp.clip(action, -1.0 + eps, 1.0 - eps)
    return tanh_gaussian_log_prob_pre_tanh(jnp.arctanh(a), mu, std)


def tanh_gaussian_sample(
    key: jax.Array, mu: jax.Array, std: jax.Array, sample_shape: tuple[int, ...] = ()
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample: returns (action [*sample_shape, ..., A], log_prob [*sample_shape, ...])."""
    eps = jax.random.normal(key, sample_shape + mu.shape, mu.dtype)
    u = mu + std * eps
    return jnp.tanh(u), tanh_gaussian_log_prob_pre_tanh(u, mu, std)
