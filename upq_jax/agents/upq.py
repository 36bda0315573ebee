"""The UPQ update (paper Eq. 4-6) over an ensemble of N twin-Q SAC agents.

``update(state, batch, key, hparams) -> (state, metrics)`` is pure and jittable. Everything
that may change between runs of a sweep (beta, gamma, tau, target entropy, learning rates)
is an array leaf of `UPQHParams`, so ``jax.vmap(update)`` over stacked states and hparams is
a sweep, and a new beta never recompiles. beta = 0 is exactly Off2OnRL's ensemble SAC update
(official code: one shared policy pi_E and temperature, every member i regressed on its own
target min_j Q^targ_{i,j}(s', a') - alpha log pi_E(a'|s'), a' ~ pi_E(s') shared). N = 1,
beta = 0 is plain twin-Q SAC.

Target modes (`UPQConfig.target`):
- "member" (default): y_i = r + gamma (1 - d) (Q^targ_i(s',a') - alpha log pi_E - beta U(s',a')),
  i.e. Off2OnRL's code path plus the uncertainty penalty.
- "ensemble": the paper's Eq. 4 read literally, one shared target built on Q^targ_E = mean_i Q^targ_i.
Both regress every member (both twin heads) on its target (Eq. 5) and train the actor on
alpha log pi_E(a|s) - Q_E(s, a), a ~ pi_E(s) reparameterised (Eq. 6).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import optax
from flax import struct

from upq_jax.agents.checks import check_batch, check_scalar_hparams
from upq_jax.agents.ensemble import (
    apply_members,
    ensemble_q,
    init_members,
    member_q,
    num_members,
    sample_ensemble_action,
    uncertainty,
)
from upq_jax.networks import AgentSpec
from upq_jax.optim import actor_critic_step, adam_init
from upq_jax.types import Transition

TargetMode = Literal["member", "ensemble"]


@dataclasses.dataclass(frozen=True)
class UPQConfig:
    """Static (compile-time) settings: network shapes, ensemble size, target mode."""

    spec: AgentSpec
    n_members: int = 4
    target: TargetMode = "member"

    def __post_init__(self):
        if self.n_members < 1:
            raise ValueError(f"n_members must be >= 1, got {self.n_members}")
        if self.target not in ("member", "ensemble"):
            raise ValueError(f"target must be 'member' or 'ensemble', got {self.target!r}")


@struct.dataclass
class UPQHParams:
    """Traced hyperparameters; each leaf is a float32 scalar (or ``[R]`` across a sweep)."""

    beta: jax.Array
    gamma: jax.Array
    tau: jax.Array
    target_entropy: jax.Array
    actor_lr: jax.Array
    critic_lr: jax.Array
    alpha_lr: jax.Array

    @classmethod
    def create(
        cls,
        action_dim: int,
        beta: float = 0.0,
        gamma: float = 0.99,
        tau: float = 5e-3,
        actor_lr: float = 3e-4,
        critic_lr: float = 3e-4,
        alpha_lr: float = 3e-4,
        target_entropy: float | None = None,
    ) -> UPQHParams:
        """Off2OnRL's defaults; target entropy -|A| unless given."""
        te = -float(action_dim) if target_entropy is None else target_entropy
        f = lambda x: jnp.asarray(x, jnp.float32)
        return cls(f(beta), f(gamma), f(tau), f(te), f(actor_lr), f(critic_lr), f(alpha_lr))


@struct.dataclass
class UPQState:
    """Ensemble learner state; parameter leaves are ``[N, ...]``."""

    actor: dict
    critic: dict
    target_critic: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    step: jax.Array
    config: UPQConfig = struct.field(pytree_node=False)


def from_members(
    config: UPQConfig, actor, critic, target_critic=None, init_alpha: float = 1.0
) -> UPQState:
    """Build a state from stacked member parameters (e.g. N pretrained CQL agents).

    The target critic defaults to a copy of the critic, as Off2OnRL does when it loads agents.
    """
    if target_critic is None:
        target_critic = jax.tree.map(jnp.array, critic)
    for name, tree in (("actor", actor), ("critic", critic), ("target_critic", target_critic)):
        n = num_members(tree)
        if n != config.n_members:
            raise ValueError(
                f"{name} parameters have {n} members on their leading axis, "
                f"but the config says n_members={config.n_members}"
            )
    log_alpha = jnp.log(jnp.asarray(init_alpha, jnp.float32))
    return UPQState(
        actor=actor,
        critic=critic,
        target_critic=target_critic,
        log_alpha=log_alpha,
        actor_opt=adam_init(actor),
        critic_opt=adam_init(critic),
        alpha_opt=adam_init(log_alpha),
        step=jnp.zeros((), jnp.int32),
        config=config,
    )


def init(key: jax.Array, config: UPQConfig, init_alpha: float = 1.0) -> UPQState:
    """Freshly initialised members (independent keys per member)."""
    k_actor, k_critic = jax.random.split(key)
    spec = config.spec
    actor = init_members(spec.init_actor, k_actor, config.n_members)
    critic = init_members(spec.init_critic, k_critic, config.n_members)
    return from_members(config, actor, critic, init_alpha=init_alpha)


def _check(state: UPQState, batch: Transition, hparams: UPQHParams) -> None:
    cfg = state.config
    check_batch(batch, cfg.spec)
    check_scalar_hparams(hparams)
    for name in ("actor", "critic", "target_critic"):
        n = num_members(getattr(state, name))
        if n != cfg.n_members:
            raise ValueError(
                f"state.{name} has {n} members but config.n_members={cfg.n_members} "
                "(vmap over the run axis if these are stacked runs)"
            )


def td_target(
    state: UPQState,
    batch: Transition,
    next_action: jax.Array,
    next_log_prob: jax.Array,
    hparams: UPQHParams,
) -> tuple[jax.Array, jax.Array]:
    """Eq. 3-4 for a' = next_action ``[B, A]`` ~ pi_E(s') with log pi_E(a'|s') ``[B]``.

    Returns (y, U): the regression target, ``[N, B]`` in "member" mode or ``[1, B]`` in
    "ensemble" mode (gradient-stopped), and the uncertainty U(s', a') ``[B]``.
    """
    spec = state.config.spec
    q_next = member_q(
        apply_members(spec.critic_apply, state.target_critic, batch.next_obs, next_action)
    )  # [N, B]
    u_next = uncertainty(q_next)
    v_next = q_next if state.config.target == "member" else ensemble_q(q_next)[None]
    v_next = v_next - jnp.exp(state.log_alpha) * next_log_prob - hparams.beta * u_next
    not_done = 1.0 - batch.terminated.astype(jnp.float32)
    y = batch.reward + hparams.gamma * not_done * v_next
    return jax.lax.stop_gradient(y), u_next


def update(
    state: UPQState, batch: Transition, key: jax.Array, hparams: UPQHParams
) -> tuple[UPQState, dict[str, jax.Array]]:
    """One simultaneous gradient step of critics, actors and temperature, then a soft update.

    batch: `Transition` of ``[B, ...]``. All losses use the parameters before the step, as the
    official Off2OnRL trainer does.
    """
    _check(state, batch, hparams)
    spec = state.config.spec
    k_next, k_pi = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)

    a_next, logp_next = sample_ensemble_action(spec.actor_apply, state.actor, batch.next_obs, k_next)
    y, u_next = td_target(state, batch, a_next, logp_next, hparams)

    # Eq. 5: every member's twin heads regress on the target (summed over members, like Off2OnRL).
    def critic_loss_fn(critic):
        q = apply_members(spec.critic_apply, critic, batch.obs, batch.action)  # [N, 2, B]
        per_head = jnp.mean((q - y[:, None, :]) ** 2, axis=-1)  # [N, 2]
        return jnp.sum(per_head), (q, jnp.mean(per_head))

    # Eq. 6: the ensemble actor against the ensemble Q.
    def actor_loss_fn(actor):
        a, logp = sample_ensemble_action(spec.actor_apply, actor, batch.obs, k_pi)
        q_pi = ensemble_q(member_q(apply_members(spec.critic_apply, state.critic, batch.obs, a)))
        return jnp.mean(alpha * logp - q_pi), logp

    (_, (q_data, critic_mse)), critic_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
        state.critic
    )
    (actor_loss, logp), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor)
    new_state = actor_critic_step(state, critic_grads, actor_grads, logp, hparams)
    metrics = {
        "critic_loss": critic_mse,
        "actor_loss": actor_loss,
        "alpha": alpha,
        "q_mean": jnp.mean(ensemble_q(member_q(q_data))),
        "u_mean": jnp.mean(u_next),
        "entropy": -jnp.mean(jax.lax.stop_gradient(logp)),
        "target_mean": jnp.mean(y),
    }
    return new_state, metrics
