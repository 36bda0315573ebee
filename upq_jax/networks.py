"""Flax modules: an MLP torso, the tanh-Gaussian actor head and the twin-Q critic.

Parameters of an ensemble are these modules' parameters stacked on a leading member axis
(see `upq_jax.agents.ensemble.init_members` / `apply_members`).

Matmul precision (`Precision`): "default" is JAX's (TF32 on NVIDIA GPUs since Ampere, float32 on
a CPU); "float32" asks for full float32 products; "bfloat16" multiplies bfloat16-rounded inputs
and weights with float32 accumulation and a float32 result; "bfloat16-activations" also keeps
the hidden layers' results in bfloat16 (their matmuls accumulate in float32, their bias and relu
run on bfloat16 values), so the passes over the activations move half the bytes, and only the
output layer's result is float32 again. Parameters, gradients, losses and optimiser states stay
float32 in every mode, and so do the activations in the first three.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0

Precision = Literal["default", "float32", "bfloat16", "bfloat16-activations"]
PRECISIONS = ("default", "float32", "bfloat16", "bfloat16-activations")


def dot_general_for(precision: Precision):
    """The `jax.lax.dot_general` of a matmul precision (see the module docstring); in
    "bfloat16-activations" that of its output layer, whose result is float32."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown matmul precision {precision!r}; valid: {', '.join(PRECISIONS)}")
    if precision in ("bfloat16", "bfloat16-activations"):
        def bf16(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
            return jax.lax.dot_general(lhs.astype(jnp.bfloat16), rhs.astype(jnp.bfloat16), dimension_numbers,
                                       preferred_element_type=jnp.float32)

        return bf16
    if precision == "float32":
        def f32(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
            return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=jax.lax.Precision.HIGHEST,
                                       preferred_element_type=preferred_element_type)

        return f32
    return jax.lax.dot_general

# PyTorch's (and rlkit's fan-in) default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
_hidden_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _uniform(scale: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -scale, scale)

    return init


class BiasInMatmulDense(nn.Module):
    """`nn.Dense` (same parameters, names and init) computed as ``[x, 1] @ [kernel; bias]``.

    The bias rides in the matmul as one more input row, so no separate pass over the
    ``[..., features]`` output adds it, and its gradient comes out of the weight-gradient
    matmul instead of a reduction over the rows. Worth it only for a narrow input with many
    rows (the critic's first layer on CQL's conservative rows; docs/performance.md); the
    function is nn.Dense's,
    except that where matmuls run in TF32 (JAX's GPU default) the bias is rounded to TF32 like
    the kernel, instead of being added in float32.
    """

    features: int
    kernel_init: nn.initializers.Initializer = _hidden_init
    dot_general: object = jax.lax.dot_general
    dtype: object = None  # as nn.Dense's: the computation's dtype (None: the inputs' and parameters')

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        ones = jnp.ones(x.shape[:-1] + (1,), x.dtype)
        lhs, rhs = jnp.concatenate([x, ones], axis=-1), jnp.concatenate([kernel, bias[None]], axis=0)
        return self.dot_general(lhs, rhs, (((lhs.ndim - 1,), (0,)), ((), ())))


class MLP(nn.Module):
    """relu MLP: ``x [..., D] -> [..., out_dim]``; the output layer starts near zero.

    `bias_in_matmul` computes the first layer with `BiasInMatmulDense` (same parameters).
    """

    hidden: Sequence[int]
    out_dim: int
    out_init_scale: float = 3e-3
    bias_in_matmul: bool = False
    precision: Precision = "default"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dot = dot_general_for(self.precision)
        # "bfloat16-activations": bfloat16 hidden layers (the plain dot of bfloat16 operands
        # accumulates in float32 and returns bfloat16), the output layer as in "bfloat16"
        bf16_activations = self.precision == "bfloat16-activations"
        hidden_dtype, hidden_dot = (jnp.bfloat16, jax.lax.dot_general) if bf16_activations else (None, dot)
        for i, width in enumerate(self.hidden):
            dense = BiasInMatmulDense if (i == 0 and self.bias_in_matmul) else nn.Dense
            x = nn.relu(dense(width, kernel_init=_hidden_init, name=f"Dense_{i}", dot_general=hidden_dot,
                              dtype=hidden_dtype)(x))
        init = _uniform(self.out_init_scale)
        return nn.Dense(self.out_dim, kernel_init=init, bias_init=init, name=f"Dense_{len(self.hidden)}",
                        dot_general=dot)(x)


class Actor(nn.Module):
    """Tanh-Gaussian policy head: ``obs [..., O] -> (mu [..., A], log_std [..., A])``.

    log_std is clipped to [LOG_STD_MIN, LOG_STD_MAX]; actions are tanh of a Gaussian sample.
    """

    action_dim: int
    hidden: Sequence[int] = (256, 256)
    precision: Precision = "default"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_dim, precision=self.precision)(obs)
        mu, log_std = jnp.split(out, 2, axis=-1)
        return mu, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class TwinCritic(nn.Module):
    """Two independent Q heads: ``(obs [..., O], action [..., A]) -> q [2, ...]``.

    `copy_input` gives each head its own copy of the input (``[2, ..., O + A]``) instead of
    sharing it. With a shared input XLA merges the heads' first layers into one 2 x wider
    matmul and then transposes its [..., 2, H] output to [2, ..., H] (and back in the backward
    pass): cheap for a batch of 256 rows, but for CQL's (1 + 3K) B rows the copy is faster
    (docs/performance.md has the measurements). With the copy, the
    first layer also carries its bias in the matmul (`BiasInMatmulDense`). The parameters
    are the same either way.
    """

    hidden: Sequence[int] = (256, 256)
    copy_input: bool = False
    precision: Precision = "default"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        heads = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=0 if self.copy_input else None,
            out_axes=0,
            axis_size=2,
        )(self.hidden, 1, bias_in_matmul=self.copy_input, precision=self.precision)
        x = jnp.concatenate([obs, action], axis=-1)
        return heads(jnp.broadcast_to(x, (2,) + x.shape) if self.copy_input else x)[..., 0]


class DensityRatioNet(nn.Module):
    """Off2OnRL's density-ratio net: ``(obs, action) -> w [...] >= 0`` (relu output, bias 1)."""

    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, kernel_init=_hidden_init)(x))
        out = nn.Dense(1, kernel_init=_uniform(3e-3), bias_init=nn.initializers.constant(1.0))(x)
        return nn.relu(out[..., 0])


def validate_dims(owner: str, obs_dim: int, action_dim: int, hidden) -> tuple[int, ...]:
    """One-line error unless both dims are positive; returns hidden as a tuple of ints."""
    if obs_dim <= 0 or action_dim <= 0:
        raise ValueError(f"{owner} needs positive obs_dim and action_dim, got {obs_dim}, {action_dim}")
    return tuple(int(h) for h in hidden)


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """Static description of one actor-critic agent (hashable; safe as a static jit argument).
    `precision` is the matmul precision of its networks (module docstring); the parameters are
    the same in every precision."""

    obs_dim: int
    action_dim: int
    hidden: tuple[int, ...] = (256, 256)
    precision: Precision = "default"

    def __post_init__(self):
        object.__setattr__(self, "hidden", validate_dims("AgentSpec", self.obs_dim, self.action_dim, self.hidden))
        dot_general_for(self.precision)  # validates the name

    @property
    def actor(self) -> Actor:
        return Actor(self.action_dim, self.hidden, self.precision)

    @property
    def critic(self) -> TwinCritic:
        return TwinCritic(self.hidden, precision=self.precision)

    def init_actor(self, key: jax.Array):
        return self.actor.init(key, jnp.zeros((1, self.obs_dim)))["params"]

    def init_critic(self, key: jax.Array):
        return self.critic.init(
            key, jnp.zeros((1, self.obs_dim)), jnp.zeros((1, self.action_dim))
        )["params"]

    def actor_apply(self, params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.actor.apply({"params": params}, obs)

    def critic_apply(self, params, obs: jax.Array, action: jax.Array, copy_input: bool = False) -> jax.Array:
        """q [2, ...]; `copy_input` pays off for many rows (see `TwinCritic`)."""
        return TwinCritic(self.hidden, copy_input, self.precision).apply({"params": params}, obs, action)
