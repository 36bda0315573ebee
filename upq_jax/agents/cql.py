"""CQL(H) for one agent (offline pretraining); N agents are ``jax.vmap(update)`` over states.

SAC with twin Q and automatic temperature, plus the conservative term of the official CQL
code: an importance-sampled logsumexp over `num_random` uniform actions, `num_random` actions
from pi(.|s) and `num_random` from pi(.|s') minus Q at the dataset actions, weighted by
`min_q_weight` (optionally the Lagrange version with a threshold). The actions a' ~ pi(.|s')
are scored at s, Q(s, a') - log pi(a'|s'), as the official CQL code, young-geng's JAX CQL and
CORL all do (`next_actions_at="obs"`, the default): an importance-sampled proposal for the
logsumexp at s. `next_actions_at="next_obs"` scores them at s' instead (mixing another state's
Q into s's logsumexp; kept for comparison with ensembles pretrained that way). The policy is
behaviour-cloned for the first `bc_steps` updates (official `policy_eval_start`), and the
backup is deterministic (no entropy term in the target) unless `deterministic_backup=False`.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import optax
from flax import struct

from upq_jax.agents.checks import check_batch, check_scalar_hparams
from upq_jax.distributions import tanh_gaussian_log_prob, tanh_gaussian_sample
from upq_jax.networks import AgentSpec, InitScheme, check_init_scheme, rlkit_mlp_params
from upq_jax.optim import actor_critic_step, adam_init, adam_step
from upq_jax.types import Transition

RLKIT_HIDDEN_BIAS = 0.1  # the official CQL code's rlkit Mlp: b_init_value
RLKIT_POLICY_OUT = 1e-3  # its TanhGaussianPolicy's init_w (mean and log-std heads)
RLKIT_CRITIC_OUT = 3e-3  # its critics' (FlattenMlp) init_w


@dataclasses.dataclass(frozen=True)
class CQLConfig:
    """Static CQL settings."""

    spec: AgentSpec
    num_random: int = 10
    with_lagrange: bool = False
    deterministic_backup: bool = True
    next_actions_at: Literal["obs", "next_obs"] = "obs"
    bc_steps: int = 40_000
    init_scheme: InitScheme = "torch"
    """how the networks start: torch (`AgentSpec`'s: PyTorch's nn.Linear) or rlkit (the official
    CQL code's, `networks.rlkit_mlp_params`)"""

    def __post_init__(self):
        check_init_scheme(self.init_scheme)
        if self.next_actions_at not in ("next_obs", "obs"):
            raise ValueError(f"next_actions_at must be 'next_obs' or 'obs', got {self.next_actions_at!r}")
        if self.num_random < 1:
            raise ValueError(f"num_random must be >= 1, got {self.num_random}")


@struct.dataclass
class CQLHParams:
    """Traced CQL hyperparameters (official defaults)."""

    gamma: jax.Array
    tau: jax.Array
    actor_lr: jax.Array
    critic_lr: jax.Array
    alpha_lr: jax.Array
    alpha_prime_lr: jax.Array
    target_entropy: jax.Array
    min_q_weight: jax.Array
    lagrange_threshold: jax.Array
    temperature: jax.Array

    @classmethod
    def create(
        cls,
        action_dim: int,
        gamma: float = 0.99,
        tau: float = 5e-3,
        actor_lr: float = 1e-4,
        critic_lr: float = 3e-4,
        alpha_lr: float = 1e-4,
        alpha_prime_lr: float = 3e-4,
        target_entropy: float | None = None,
        min_q_weight: float = 5.0,
        lagrange_threshold: float = 10.0,
        temperature: float = 1.0,
    ) -> CQLHParams:
        te = -float(action_dim) if target_entropy is None else target_entropy
        vals = (gamma, tau, actor_lr, critic_lr, alpha_lr, alpha_prime_lr, te, min_q_weight,
                lagrange_threshold, temperature)
        return cls(*(jnp.asarray(v, jnp.float32) for v in vals))


@struct.dataclass
class CQLState:
    """One CQL agent (stack on a leading axis N for an ensemble)."""

    actor: dict
    critic: dict
    target_critic: dict
    log_alpha: jax.Array
    log_alpha_prime: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    alpha_prime_opt: optax.OptState
    step: jax.Array
    config: CQLConfig = struct.field(pytree_node=False)


def init(key: jax.Array, config: CQLConfig) -> CQLState:
    """A fresh agent: target critic = critic, log alpha = log alpha' = 0; the networks drawn by
    `config.init_scheme`."""
    k_actor, k_critic = jax.random.split(key)
    actor = config.spec.init_actor(k_actor)
    critic = config.spec.init_critic(k_critic)
    if config.init_scheme == "rlkit":  # the official CQL code's rlkit networks
        k_a, k_c = jax.random.split(jax.random.fold_in(key, 1))
        actor = {"MLP_0": rlkit_mlp_params(k_a, actor["MLP_0"], RLKIT_HIDDEN_BIAS, RLKIT_POLICY_OUT)}
        critic = {"VmapMLP_0": rlkit_mlp_params(k_c, critic["VmapMLP_0"], RLKIT_HIDDEN_BIAS, RLKIT_CRITIC_OUT)}
    zero = jnp.zeros((), jnp.float32)
    return CQLState(
        actor=actor,
        critic=critic,
        target_critic=jax.tree.map(jnp.array, critic),
        log_alpha=zero,
        log_alpha_prime=zero,
        actor_opt=adam_init(actor),
        critic_opt=adam_init(critic),
        alpha_opt=adam_init(zero),
        alpha_prime_opt=adam_init(zero),
        step=jnp.zeros((), jnp.int32),
        config=config,
    )


def conservative_actions(keys, mu, std, mu_next, std_next, num_random: int):
    """The actions CQL's logsumexp samples per state, ``num_random`` of each kind: uniform in
    [-1, 1]^A ``[K, B, A]``, then (actions, log-probs) ``[K, B, A]``, ``[K, B]`` from pi(.|s) and
    from pi(.|s'), given the policy's mean and std at s (mu, std ``[B, A]``) and at s'.
    keys: (uniform, pi(.|s), pi(.|s')); `update` draws them from its key."""
    k_rand, k_curr, k_next = keys
    b, a_dim = mu.shape
    rand_a = jax.random.uniform(k_rand, (num_random, b, a_dim), minval=-1.0, maxval=1.0)
    return (rand_a, tanh_gaussian_sample(k_curr, mu, std, (num_random,)),
            tanh_gaussian_sample(k_next, mu_next, std_next, (num_random,)))


def critic_values(
    spec: AgentSpec,
    critic,
    obs: jax.Array,
    next_eval_obs: jax.Array,
    data_action: jax.Array,
    random_actions: jax.Array,
    next_actions: jax.Array,
    curr_actions: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Every Q the CQL critic loss needs, in one twin-critic forward over ``(1 + 3K) B`` rows.

    obs / next_eval_obs ``[B, O]``, data_action ``[B, A]``, the sampled actions ``[K, B, A]``
    (uniform and pi(.|s) scored at obs, pi(.|s') at next_eval_obs) -> q_data ``[2, B]`` and
    q_random, q_next, q_curr ``[2, K, B]``.
    """
    k, b = random_actions.shape[:2]
    tile = lambda x: jnp.broadcast_to(x, (k,) + x.shape)  # noqa: E731
    rows = lambda x: x.reshape((-1, x.shape[-1]))  # noqa: E731  [(1 + 3K) B, D]: one flat GEMM axis
    q = spec.critic_apply(
        critic,
        rows(jnp.concatenate([obs[None], tile(obs), tile(next_eval_obs), tile(obs)])),
        rows(jnp.concatenate([data_action[None], random_actions, next_actions, curr_actions])),
        copy_input=True,
    ).reshape((2, 1 + 3 * k, b))
    return q[:, 0], q[:, 1 : 1 + k], q[:, 1 + k : 1 + 2 * k], q[:, 1 + 2 * k :]


def conservative_gap(
    q_data: jax.Array,
    q_random: jax.Array,
    q_next: jax.Array,
    q_curr: jax.Array,
    next_log_probs: jax.Array,
    curr_log_probs: jax.Array,
    action_dim: int,
    temperature: jax.Array,
) -> jax.Array:
    """CQL(H) gap per twin head ``[2]``: mean_B temp * logsumexp_k(q_k / temp) - mean_B Q(s, a_data).

    Importance weights: the uniform actions' density is 0.5^A, the policy actions' are their
    log-densities ``[K, B]``. q_data ``[2, B]``, the others ``[2, K, B]`` (see `critic_values`).
    """
    cat = jnp.concatenate(
        [q_random - action_dim * jnp.log(0.5), q_next - next_log_probs[None], q_curr - curr_log_probs[None]],
        axis=1,
    )  # [2, 3K, B]
    lse = temperature * jax.nn.logsumexp(cat / temperature, axis=1)  # [2, B]
    return jnp.mean(lse, axis=-1) - jnp.mean(q_data, axis=-1)


def update(
    state: CQLState, batch: Transition, key: jax.Array, hparams: CQLHParams
) -> tuple[CQLState, dict[str, jax.Array]]:
    """One CQL step for one agent on a dataset batch ``[B, ...]``."""
    cfg, spec = state.config, state.config.spec
    b = check_batch(batch, spec)
    check_scalar_hparams(hparams)
    k_pi, k_next, k_rand, k_curr, k_nrep = jax.random.split(key, 5)
    alpha = jnp.exp(state.log_alpha)
    alpha_prime = jnp.clip(jnp.exp(state.log_alpha_prime), 0.0, 1e6)
    not_done = 1.0 - batch.terminated.astype(jnp.float32)

    def actor_loss_fn(actor):
        # one forward over [obs; next_obs]: the loss uses the obs half, the rest feeds the critic
        mu2, log_std2 = spec.actor_apply(actor, jnp.concatenate([batch.obs, batch.next_obs]))
        mu_a, std_a = mu2[:b], jnp.exp(log_std2[:b])
        a, logp = tanh_gaussian_sample(k_pi, mu_a, std_a)
        in_bc = state.step < cfg.bc_steps
        # while cloning, no gradient reaches the actor through the critic (a select, not a product
        # by zero, so a non-finite critic cannot turn the cloning step into NaN; official: the
        # cloning loss has no Q term)
        a_q = jnp.where(in_bc, jax.lax.stop_gradient(a), a)
        q_pi = jnp.min(spec.critic_apply(state.critic, batch.obs, a_q), axis=0)
        bc_logp = tanh_gaussian_log_prob(batch.action, mu_a, std_a)
        loss = jnp.mean(alpha * logp - jnp.where(in_bc, bc_logp, q_pi))
        return loss, (logp, mu2, jnp.exp(log_std2))

    (actor_loss, (logp, mu2, std2)), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor)
    mu2, std2 = jax.lax.stop_gradient((mu2, std2))
    mu, std, mu_n, std_n = mu2[:b], std2[:b], mu2[b:], std2[b:]

    a_next, logp_next = tanh_gaussian_sample(k_next, mu_n, std_n)
    q_targ = jnp.min(spec.critic_apply(state.target_critic, batch.next_obs, a_next), axis=0)
    if not cfg.deterministic_backup:
        q_targ = q_targ - alpha * logp_next
    y = jax.lax.stop_gradient(batch.reward + hparams.gamma * not_done * q_targ)

    rand_a, (curr_a, curr_logp), (nrep_a, nrep_logp) = conservative_actions(
        (k_rand, k_curr, k_nrep), mu, std, mu_n, std_n, cfg.num_random)
    next_eval_obs = batch.next_obs if cfg.next_actions_at == "next_obs" else batch.obs

    def critic_loss_fn(critic):
        q, q_rand, q_next, q_curr = critic_values(spec, critic, batch.obs, next_eval_obs, batch.action,
                                                  rand_a, nrep_a, curr_a)
        td = jnp.sum(jnp.mean((q - y) ** 2, axis=-1))
        gap = conservative_gap(q, q_rand, q_next, q_curr, nrep_logp, curr_logp, spec.action_dim,
                               hparams.temperature)
        penalty = hparams.min_q_weight * gap  # [2]
        if cfg.with_lagrange:
            penalty = alpha_prime * (penalty - hparams.lagrange_threshold)
        return td + jnp.sum(penalty), (td, penalty, gap, q, q_rand)

    (_, (td, penalty, gap, q_data, q_rand)), critic_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
        state.critic
    )
    new_state = actor_critic_step(state, critic_grads, actor_grads, logp, hparams)
    if cfg.with_lagrange:
        gap_c = jax.lax.stop_gradient(hparams.min_q_weight * gap - hparams.lagrange_threshold)
        ap_grad = jax.grad(
            lambda lap: -0.5 * jnp.sum(jnp.clip(jnp.exp(lap), 0.0, 1e6) * gap_c)
        )(state.log_alpha_prime)
        log_alpha_prime, alpha_prime_opt = adam_step(
            state.log_alpha_prime, ap_grad, state.alpha_prime_opt, hparams.alpha_prime_lr
        )
        new_state = new_state.replace(log_alpha_prime=log_alpha_prime, alpha_prime_opt=alpha_prime_opt)
    metrics = {
        "critic_loss": td / 2.0,
        "cql_penalty": jnp.sum(penalty),
        "cql_gap": jnp.mean(gap),
        "actor_loss": actor_loss,
        "alpha": alpha,
        "alpha_prime": alpha_prime,
        "q_data": jnp.mean(q_data),
        "q_random": jnp.mean(q_rand),
        "entropy": -jnp.mean(jax.lax.stop_gradient(logp)),
    }
    return new_state, metrics
