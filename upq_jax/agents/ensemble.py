"""The ensemble of N agents (paper Eq. 1-3), as pure functions over a leading member axis N.

Member parameters are pytrees whose every leaf has a leading axis of size N; Q values of
the ensemble are ``[N, ...]``. Nothing here knows about optimisers or losses.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from upq_jax.distributions import tanh_gaussian_sample
from upq_jax.networks import LOG_STD_MAX, LOG_STD_MIN


def init_members(init_fn: Callable[[jax.Array], object], key: jax.Array, n: int):
    """Initialise N members with independent keys; leaves get a leading axis N."""
    return jax.vmap(init_fn)(jax.random.split(key, n))


def apply_members(apply_fn: Callable, params, *args):
    """Apply every member to the same inputs: params ``[N, ...]`` -> outputs ``[N, ...]``."""
    return jax.vmap(apply_fn, in_axes=(0,) + (None,) * len(args))(params, *args)


def num_members(params) -> int:
    """N, read off the leading axis; raises when the leaves disagree."""
    sizes = {leaf.shape[0] if leaf.ndim else None for leaf in jax.tree.leaves(params)}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"ensemble parameters must share one leading member axis, got {sizes}")
    return sizes.pop()


def ensemble_q(q: jax.Array) -> jax.Array:
    """Eq. 1: Q_E = mean_i Q_i; ``[N, ...] -> [...]``."""
    return jnp.mean(q, axis=0)


def member_q(twin_q: jax.Array) -> jax.Array:
    """A member's Q is the min of its twin heads: ``[N, 2, ...] -> [N, ...]``."""
    return jnp.min(twin_q, axis=1)


def uncertainty(q: jax.Array) -> jax.Array:
    """Eq. 3: U = population std over members of (target) Q values: ``[N, ...] -> [...]``."""
    mean = jnp.mean(q, axis=0, keepdims=True)
    return jnp.sqrt(jnp.mean((q - mean) ** 2, axis=0))


def ensemble_gaussian(mu: jax.Array, log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eq. 2: moments of the Gaussian mixture (1/N) sum_i N(mu_i, sigma_i^2).

    mu, log_std ``[N, ..., A]`` -> (mu_E, std_E) ``[..., A]`` with
    sigma_E^2 = mean_i(sigma_i^2 + mu_i^2) - mu_E^2, computed as
    mean_i sigma_i^2 + mean_i (mu_i - mu_E)^2 (the same value, without cancellation),
    and std_E clipped to [exp(LOG_STD_MIN), exp(LOG_STD_MAX)] as Off2OnRL does.
    """
    mu_e = jnp.mean(mu, axis=0)
    var_e = jnp.mean(jnp.exp(2.0 * log_std), axis=0) + jnp.mean((mu - mu_e) ** 2, axis=0)
    std_e = jnp.clip(jnp.sqrt(var_e), jnp.exp(LOG_STD_MIN), jnp.exp(LOG_STD_MAX))
    return mu_e, std_e


def ensemble_policy(actor_apply: Callable, actor_params, obs: jax.Array):
    """(mu_E, std_E) ``[..., A]`` of the ensemble policy at obs ``[..., O]``."""
    mu, log_std = apply_members(actor_apply, actor_params, obs)
    return ensemble_gaussian(mu, log_std)


def sample_ensemble_action(
    actor_apply: Callable, actor_params, obs: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """a ~ tanh(N(mu_E, std_E)) reparameterised: (action [..., A], log pi_E(a|s) [...])."""
    mu_e, std_e = ensemble_policy(actor_apply, actor_params, obs)
    return tanh_gaussian_sample(key, mu_e, std_e)


def deterministic_ensemble_action(actor_apply: Callable, actor_params, obs: jax.Array):
    """Evaluation action tanh(mu_E): ``[..., O] -> [..., A]``."""
    mu, _ = apply_members(actor_apply, actor_params, obs)
    return jnp.tanh(jnp.mean(mu, axis=0))
