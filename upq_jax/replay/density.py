"""Off2OnRL's density-ratio net w(s, a) ~ d_online / d_offline, its loss and the replay priorities.

The net is `DensityRatioNet` (relu output, last bias 1). It is trained on the Jensen-Shannon
form of the ratio-estimation loss, on a batch of online (FIFO buffer) and one of offline samples:

    L = mean_offline[-log(2 / (w + 1) + eps)] - mean_online[log(2 w / (w + 1) + eps)],

whose minimiser is w = d_online / d_offline. A sampled transition's priority is
``clip(w^(1/T) / (mean_offline(w^(1/T)) + eps), 0.001, 1000)``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from upq_jax.networks import DensityRatioNet, InitScheme, check_init_scheme, validate_dims
from upq_jax.optim import adam_init, adam_step
from upq_jax.types import Transition

PRIORITY_MIN = 1e-3
PRIORITY_MAX = 1e3


@dataclasses.dataclass(frozen=True)
class DensityConfig:
    """Static settings of the density-ratio net (hashable)."""

    obs_dim: int
    action_dim: int
    hidden: tuple[int, ...] = (256, 256)
    init_scheme: InitScheme = "torch"  # the hidden kernels' initialisation (`DensityRatioNet`)

    def __post_init__(self):
        hidden = validate_dims("DensityConfig", self.obs_dim, self.action_dim, self.hidden)
        object.__setattr__(self, "hidden", hidden)
        check_init_scheme(self.init_scheme, "density-net initialisation")

    @property
    def net(self) -> DensityRatioNet:
        return DensityRatioNet(self.hidden, self.init_scheme)

    def apply(self, params, obs: jax.Array, action: jax.Array) -> jax.Array:
        """w(obs [..., O], action [..., A]) -> [...] >= 0."""
        return self.net.apply({"params": params}, obs, action)


@struct.dataclass
class DensityHParams:
    """Traced hyperparameters; float32 scalars (or ``[R]`` across a sweep)."""

    lr: jax.Array
    temperature: jax.Array
    eps: jax.Array

    @classmethod
    def create(cls, lr: float = 3e-4, temperature: float = 5.0, eps: float = 1e-10):
        f = lambda x: jnp.asarray(x, jnp.float32)
        return cls(f(lr), f(temperature), f(eps))


@struct.dataclass
class DensityState:
    """Density-ratio net parameters and their Adam state (leaves gain ``[R]`` across runs)."""

    params: dict
    opt_state: optax.OptState
    config: DensityConfig = struct.field(pytree_node=False)


def init(key: jax.Array, config: DensityConfig) -> DensityState:
    """A fresh net (w = 1 everywhere up to its small output-layer init) and Adam state."""
    params = config.net.init(
        key, jnp.zeros((1, config.obs_dim)), jnp.zeros((1, config.action_dim))
    )["params"]
    return DensityState(params=params, opt_state=adam_init(params), config=config)


def _check_inputs(config: DensityConfig, obs: jax.Array, action: jax.Array, where: str) -> None:
    if obs.ndim != 2 or action.ndim != 2 or obs.shape[0] != action.shape[0]:
        raise ValueError(
            f"{where}: obs and action must be [B, dim] with one B, got {tuple(obs.shape)}, "
            f"{tuple(action.shape)} (vmap over extra leading axes)"
        )
    if obs.shape[1] != config.obs_dim or action.shape[1] != config.action_dim:
        raise ValueError(
            f"{where}: expected obs dim {config.obs_dim} and action dim {config.action_dim}, "
            f"got {obs.shape[1]}, {action.shape[1]}"
        )


def _check_hparams(hparams: DensityHParams) -> None:
    for name in DensityHParams.__dataclass_fields__:
        if jnp.ndim(getattr(hparams, name)) != 0:
            raise ValueError(
                f"hparams.{name} must be a scalar inside update (vmap the update to sweep)"
            )


def js_loss(w_offline: jax.Array, w_online: jax.Array, eps: jax.Array) -> jax.Array:
    """The Jensen-Shannon ratio loss from w on offline [B_off] and online [B_on] samples: []."""
    offline_term = -jnp.log(2.0 / (w_offline + 1.0) + eps)
    online_term = jnp.log(2.0 * w_online / (w_online + 1.0) + eps)
    return jnp.mean(offline_term) - jnp.mean(online_term)


def update(
    state: DensityState,
    offline_batch: Transition,
    online_batch: Transition,
    hparams: DensityHParams,
) -> tuple[DensityState, dict[str, jax.Array]]:
    """One Adam step on `js_loss`; batches are `Transition` [B, ...] (only obs, action are read).

    metrics: loss, w_offline_mean, w_offline_std, w_online_mean, w_online_std (before the step).
    """
    cfg = state.config
    _check_inputs(cfg, offline_batch.obs, offline_batch.action, "offline_batch")
    _check_inputs(cfg, online_batch.obs, online_batch.action, "online_batch")
    _check_hparams(hparams)

    def loss_fn(params):
        w_off = cfg.apply(params, offline_batch.obs, offline_batch.action)
        w_on = cfg.apply(params, online_batch.obs, online_batch.action)
        return js_loss(w_off, w_on, hparams.eps), (w_off, w_on)

    (loss, (w_off, w_on)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    params, opt_state = adam_step(state.params, grads, state.opt_state, hparams.lr)
    metrics = {
        "loss": loss,
        "w_offline_mean": jnp.mean(w_off),
        "w_offline_std": jnp.std(w_off),
        "w_online_mean": jnp.mean(w_on),
        "w_online_std": jnp.std(w_on),
    }
    return state.replace(params=params, opt_state=opt_state), metrics


def priorities(
    state: DensityState,
    obs: jax.Array,
    action: jax.Array,
    offline_obs: jax.Array,
    offline_action: jax.Array,
    hparams: DensityHParams,
) -> jax.Array:
    """Replay priorities of (obs [B, O], action [B, A]) -> [B] in [0.001, 1000].

    ``clip(w^(1/T) / (mean(w_offline^(1/T)) + eps), 0.001, 1000)``, the mean over the offline
    batch (offline_obs [B', O], offline_action [B', A]); pass the state from before `update`.
    """
    cfg = state.config
    _check_inputs(cfg, obs, action, "priorities")
    _check_inputs(cfg, offline_obs, offline_action, "priorities (offline)")
    _check_hparams(hparams)
    inv_t = 1.0 / hparams.temperature
    w = cfg.apply(state.params, obs, action) ** inv_t
    w_off = cfg.apply(state.params, offline_obs, offline_action) ** inv_t
    p = w / (jnp.mean(w_off) + hparams.eps)
    return jnp.clip(p, PRIORITY_MIN, PRIORITY_MAX)
