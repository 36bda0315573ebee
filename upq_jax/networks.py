"""Flax modules: an MLP torso, the tanh-Gaussian actor head and the twin-Q critic.

Parameters of an ensemble are these modules' parameters stacked on a leading member axis
(see `upq_jax.agents.ensemble.init_members` / `apply_members`).

Matmul precision (`Precision`): "default" is JAX's (TF32 on NVIDIA GPUs since Ampere, float32 on
a CPU); "float32" asks for full float32 products; "bfloat16" multiplies bfloat16-rounded inputs
and weights with float32 accumulation and a float32 result; "bfloat16-activations" and
"float16-activations" also keep the hidden layers' results in bfloat16 / float16 (their matmuls
accumulate in float32, their bias and relu run on the low-precision values), so the passes over
the activations move half the bytes, and only the output layer's result is float32 again.
float16 keeps 11 significant bits (TF32's) where bfloat16 keeps 8, within a range of about
6e-5 to 65504 for normal numbers, so these two modes compute every weight and bias gradient in
float32 from the low-precision activations and their gradients (`LowPrecisionDense`): only the
per-row activations and their gradients are stored in low precision (in float16 a hidden
activation beyond 65504 would become inf; the shipped hopper-medium critics' largest layer output
on their data is about 330). Parameters, weight gradients, losses and optimiser states stay
float32 in every mode, and so do the activations in the first three.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from functools import partial
from typing import Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0

Precision = Literal["default", "float32", "bfloat16", "bfloat16-activations", "float16-activations"]
PRECISIONS = ("default", "float32", "bfloat16", "bfloat16-activations", "float16-activations")
# the modes whose hidden layers' results are stored in a low-precision dtype
LOW_PRECISION_ACTIVATIONS = {"bfloat16-activations": jnp.bfloat16, "float16-activations": jnp.float16}


def check_precision(precision: str) -> None:
    """A one-line error unless `precision` is one of `PRECISIONS`."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown matmul precision {precision!r}; valid: {', '.join(PRECISIONS)}")


def dot_general_for(precision: Precision):
    """The `jax.lax.dot_general` of "default", "float32" or "bfloat16" (see the module
    docstring); the low-precision-activation modes compute their layers with `LowPrecisionDense`."""
    check_precision(precision)
    if precision in LOW_PRECISION_ACTIVATIONS:
        raise ValueError(f"{precision} computes its layers with LowPrecisionDense, not with a dot_general")
    if precision == "bfloat16":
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

# PyTorch's nn.Linear default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)). rlkit's `fanin_init` (the
# references' networks) reads a torch weight's first dimension, its output width, so their first
# layers start narrower, U(-1/16, 1/16) at width 256; the later layers are the same
# (docs/implementation.md).
_hidden_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")

InitScheme = Literal["torch", "rlkit"]
"""how a network's hidden kernels start: "torch" U(+-1/sqrt(fan_in)) (PyTorch's nn.Linear), "rlkit"
as the references' rlkit networks (`rlkit_fanin_init`)"""
INIT_SCHEMES = get_args(InitScheme)


def check_init_scheme(scheme: str, what: str = "initialisation") -> None:
    """A one-line error unless `scheme` is one of `INIT_SCHEMES` (`what` names the setting)."""
    if scheme not in INIT_SCHEMES:
        raise ValueError(f"unknown {what} {scheme!r}; valid: {', '.join(INIT_SCHEMES)}")


def rlkit_fanin_init(key, shape, dtype=jnp.float32):
    """rlkit's `fanin_init` of a hidden kernel: U(+-1/sqrt(torch weight.size()[0])), which for an
    nn.Linear weight [out, in] is its output width (so U(+-1/16) at width 256, whatever the input
    width); `shape` is flax's [in, out]."""
    bound = 1.0 / math.sqrt(shape[-1])
    return jax.random.uniform(key, shape, dtype, -bound, bound)


def _uniform(scale: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -scale, scale)

    return init


def rlkit_mlp_params(key, params: dict, hidden_bias: float, out_scale: float) -> dict:
    """An `MLP`'s parameters ({"Dense_0": ..., "Dense_L": ...}, kernels [..., in, out], e.g. the
    twin critic's [2, in, out]) drawn again as an rlkit `Mlp` draws its own: hidden kernels by
    `rlkit_fanin_init`, hidden biases `hidden_bias`, the output layer's kernel and bias
    U(+-out_scale). The official CQL code's networks: hidden biases 0.1, the critics' output
    3e-3, the policy's (its mean and log-std heads) 1e-3."""
    names = sorted(params, key=lambda n: int(n.rsplit("_", 1)[1]))
    if not names or any(not n.startswith("Dense_") or set(params[n]) != {"kernel", "bias"} for n in names):
        raise ValueError(f"not an MLP's parameters: {sorted(params)}")
    keys = jax.random.split(key, 2 * len(names))
    out = {}
    for i, name in enumerate(names):
        kernel, bias = params[name]["kernel"], params[name]["bias"]
        if i < len(names) - 1:
            out[name] = {"kernel": rlkit_fanin_init(keys[2 * i], kernel.shape, kernel.dtype),
                         "bias": jnp.full(bias.shape, hidden_bias, bias.dtype)}
        else:
            draw = _uniform(out_scale)
            out[name] = {"kernel": draw(keys[2 * i], kernel.shape, kernel.dtype),
                         "bias": draw(keys[2 * i + 1], bias.shape, bias.dtype)}
    return out


def _bias_as_row(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``([x, 1], [kernel; bias])``: the bias as one more row of the kernel."""
    return jnp.concatenate([x, jnp.ones(x.shape[:-1] + (1,), x.dtype)], axis=-1), jnp.concatenate(
        [kernel, bias[None]], axis=0)


def _rows(x: jax.Array) -> jax.Array:
    return x.reshape((-1, x.shape[-1]))


@partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def low_precision_dense(x, kernel, bias, dtype, out_dtype, relu: bool):
    """``relu?(x @ kernel + bias)``: operands rounded to `dtype`, float32 accumulation, the
    result (and the bias added to it) in `out_dtype`; `bias` may be None.

    Its gradient keeps what the low precision must not round: the weight and bias gradients are
    float32 sums of the low-precision products (a float16 result would flush the smallest
    ones, below about 6e-8, to zero and round those below 6e-5 coarsely), and the input's
    gradient is accumulated in float32 and then stored in the input's dtype.
    """
    return _low_precision_dense_fwd(x, kernel, bias, dtype, out_dtype, relu)[0]


def _low_precision_dense_fwd(x, kernel, bias, dtype, out_dtype, relu):
    y = jax.lax.dot_general(x.astype(dtype), kernel.astype(dtype), (((x.ndim - 1,), (0,)), ((), ())),
                            preferred_element_type=out_dtype)
    if bias is not None:
        y = y + bias.astype(out_dtype)
    if relu:
        y = nn.relu(y)
    return y, (x, kernel, bias, y if relu else None)


def _low_precision_dense_bwd(dtype, out_dtype, relu, res, g):
    x, kernel, bias, y = res
    if relu:
        g = jnp.where(y > 0, g, jnp.zeros_like(g))
    g_low = g.astype(dtype)
    dx = jax.lax.dot_general(g_low, kernel.astype(dtype), (((g.ndim - 1,), (1,)), ((), ())),
                             preferred_element_type=jnp.float32).astype(x.dtype)
    dk = jax.lax.dot_general(_rows(x.astype(dtype)), _rows(g_low), (((0,), (0,)), ((), ())),
                             preferred_element_type=jnp.float32).astype(kernel.dtype)
    db = None if bias is None else jnp.sum(_rows(g).astype(jnp.float32), axis=0).astype(bias.dtype)
    return dx, dk, db


low_precision_dense.defvjp(_low_precision_dense_fwd, _low_precision_dense_bwd)


class LowPrecisionDense(nn.Module):
    """`nn.Dense` (or `BiasInMatmulDense`: same parameters, names and init) computed by
    `low_precision_dense`, with the relu of a hidden layer inside it."""

    features: int
    dtype: object  # the operands' (and, in a hidden layer, the result's) dtype
    hidden: bool = True  # a hidden layer: relu, result in `dtype`; else no relu, result float32
    bias_in_matmul: bool = False  # the bias as one more row of the kernel (`BiasInMatmulDense`)
    kernel_init: nn.initializers.Initializer = _hidden_init
    bias_init: nn.initializers.Initializer = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], self.features))
        bias = self.param("bias", self.bias_init, (self.features,))
        out_dtype = self.dtype if self.hidden else jnp.float32
        if self.bias_in_matmul:
            (x, kernel), bias = _bias_as_row(x, kernel, bias), None
        return low_precision_dense(x, kernel, bias, self.dtype, out_dtype, self.hidden)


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

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        lhs, rhs = _bias_as_row(*nn.dtypes.promote_dtype(x, kernel, bias))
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
        low = LOW_PRECISION_ACTIVATIONS.get(self.precision)
        init = _uniform(self.out_init_scale)
        out_name = f"Dense_{len(self.hidden)}"
        if low is not None:
            for i, width in enumerate(self.hidden):
                x = LowPrecisionDense(width, low, bias_in_matmul=i == 0 and self.bias_in_matmul, name=f"Dense_{i}")(x)
            return LowPrecisionDense(self.out_dim, low, hidden=False, kernel_init=init, bias_init=init,
                                     name=out_name)(x)
        dot = dot_general_for(self.precision)
        for i, width in enumerate(self.hidden):
            dense = BiasInMatmulDense if (i == 0 and self.bias_in_matmul) else nn.Dense
            x = nn.relu(dense(width, kernel_init=_hidden_init, name=f"Dense_{i}", dot_general=dot)(x))
        return nn.Dense(self.out_dim, kernel_init=init, bias_init=init, name=out_name, dot_general=dot)(x)


class Actor(nn.Module):
    """Tanh-Gaussian policy head: ``obs [..., O] -> (mu [..., A], log_std [..., A])``.

    log_std is clipped to [log_std_min, LOG_STD_MAX]; actions are tanh of a Gaussian sample.
    """

    action_dim: int
    hidden: Sequence[int] = (256, 256)
    precision: Precision = "default"
    log_std_min: float = LOG_STD_MIN

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_dim, precision=self.precision)(obs)
        mu, log_std = jnp.split(out, 2, axis=-1)
        return mu, jnp.clip(log_std, self.log_std_min, LOG_STD_MAX)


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
    """Off2OnRL's density-ratio net: ``(obs, action) -> w [...] >= 0`` (relu output, bias 1).

    `init_scheme` draws the hidden kernels: "torch" U(+-1/sqrt(fan_in)) (PyTorch's nn.Linear
    default, this package's other networks'), "rlkit" Off2OnRL's own (`rlkit_fanin_init`: the
    first layer U(+-1/16) at width 256 instead of U(+-1/sqrt(obs + action dims))); hidden biases
    start at 0 in both, as in Off2OnRL's rlkit."""

    hidden: Sequence[int] = (256, 256)
    init_scheme: InitScheme = "torch"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        kernel_init = rlkit_fanin_init if self.init_scheme == "rlkit" else _hidden_init
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, kernel_init=kernel_init)(x))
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
    the same in every precision. `log_std_min` is the floor of the actor's log std (rlkit's SAC,
    Off2OnRL's: -20; the official CQL code's actor: -5); the parameters are the same for any.
    `obs_mean` / `obs_std` (both or neither, one value per observation dimension): the actor and
    the critics see ``(obs - obs_mean) / obs_std`` (CORL's state normalisation; the constants
    are part of the agent, not parameters, so a fine-tuned ensemble keeps its pretraining's)."""

    obs_dim: int
    action_dim: int
    hidden: tuple[int, ...] = (256, 256)
    precision: Precision = "default"
    log_std_min: float = LOG_STD_MIN
    obs_mean: tuple[float, ...] | None = None
    obs_std: tuple[float, ...] | None = None

    def __post_init__(self):
        object.__setattr__(self, "hidden", validate_dims("AgentSpec", self.obs_dim, self.action_dim, self.hidden))
        check_precision(self.precision)
        if not self.log_std_min < LOG_STD_MAX:
            raise ValueError(f"AgentSpec.log_std_min must be below the log std's ceiling {LOG_STD_MAX}, "
                             f"got {self.log_std_min}")
        if (self.obs_mean is None) != (self.obs_std is None):
            raise ValueError("AgentSpec needs both obs_mean and obs_std, or neither")
        if self.obs_mean is not None:
            mean, std = tuple(float(x) for x in self.obs_mean), tuple(float(x) for x in self.obs_std)
            if not len(mean) == len(std) == self.obs_dim:
                raise ValueError(f"AgentSpec.obs_mean and obs_std need obs_dim = {self.obs_dim} values each, "
                                 f"got {len(mean)} and {len(std)}")
            if not all(math.isfinite(x) for x in mean + std) or min(std) <= 0:
                raise ValueError("AgentSpec.obs_std must be positive and finite and obs_mean finite")
            object.__setattr__(self, "obs_mean", mean)
            object.__setattr__(self, "obs_std", std)

    def normalize(self, obs: jax.Array) -> jax.Array:
        """What the networks see of `obs` [..., obs_dim]: itself, or ``(obs - obs_mean) / obs_std``."""
        if self.obs_mean is None:
            return obs
        return (obs - jnp.asarray(self.obs_mean, obs.dtype)) / jnp.asarray(self.obs_std, obs.dtype)

    @property
    def actor(self) -> Actor:
        return Actor(self.action_dim, self.hidden, self.precision, self.log_std_min)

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
        return self.actor.apply({"params": params}, self.normalize(obs))

    def critic_apply(self, params, obs: jax.Array, action: jax.Array, copy_input: bool = False) -> jax.Array:
        """q [2, ...]; `copy_input` pays off for many rows (see `TwinCritic`)."""
        return TwinCritic(self.hidden, copy_input, self.precision).apply({"params": params}, self.normalize(obs),
                                                                         action)
