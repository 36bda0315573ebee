"""Optimiser pieces shared by every algorithm: Adam with a traced learning rate, soft updates.

The learning rate is an argument (an array leaf of the caller's hparams), never baked into the
optimiser, so changing it never recompiles and it can be vmapped over runs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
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


def actor_critic_step(state, critic_grads, actor_grads, log_prob: jax.Array, hparams):
    """The SAC parameter step shared by UPQ and CQL states (fields actor, critic, target_critic,
    log_alpha, actor_opt, critic_opt, alpha_opt, step) and hparams (actor_lr, critic_lr,
    alpha_lr, tau, target_entropy): Adam on critic, actor and log alpha (temperature loss
    -mean(log_alpha (log_prob + target_entropy)), log_prob gradient-stopped), then Polyak
    averaging of the target critic towards the new critic."""
    log_prob = jax.lax.stop_gradient(log_prob)
    alpha_grad = jax.grad(lambda la: -jnp.mean(la * (log_prob + hparams.target_entropy)))(state.log_alpha)
    critic, critic_opt = adam_step(state.critic, critic_grads, state.critic_opt, hparams.critic_lr)
    actor, actor_opt = adam_step(state.actor, actor_grads, state.actor_opt, hparams.actor_lr)
    log_alpha, alpha_opt = adam_step(state.log_alpha, alpha_grad, state.alpha_opt, hparams.alpha_lr)
    return state.replace(
        actor=actor,
        critic=critic,
        target_critic=soft_update(state.target_critic, critic, hparams.tau),
        log_alpha=log_alpha,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        alpha_opt=alpha_opt,
        step=state.step + 1,
    )
