"""Optimiser pieces shared by every algorithm: Adam with a traced learning rate, soft updates.

The learning rate is an argument (an array leaf of the caller's hparams), never baked into the
optimiser, so changing it never recompiles and it can be vmapped over runs.
"""

from __future__ import annotations

import jax
import optax

_adam = optax.scale_by_adam()  # PyTorch's defaults: b1=0.9, b2=0.999, eps=1e-8


def adam_init(params) -> optax.OptState:
    return _adam.init(params)


def adam_step(params, grads, opt_state: optax.OptState, lr: jax.Array):
    """One Adam step with learning rate `lr`: returns (new_params, new_opt_state)."""
    updates, opt_state = _adam.update(grads, opt_state, params)
    params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state


def soft_update(target, online, tau: jax.Array):
    """Polyak averaging: target <- (1 - tau) target + tau online."""
    return jax.tree.map(lambda t, o: t + tau * (o - t), target, online)
