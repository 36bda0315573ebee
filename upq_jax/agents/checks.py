"""Trace-time checks shared by the algorithms' updates: batch shapes and scalar hyperparameters,
each failing with one line that says what was wrong and what is valid."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from upq_jax.networks import AgentSpec
from upq_jax.types import Transition


def check_batch(batch: Transition, spec: AgentSpec, where: str = "batch") -> int:
    """Validate a batch against the agent's dims at trace time; returns the batch size B."""
    if batch.obs.ndim != 2 or batch.next_obs.ndim != 2 or batch.action.ndim != 2:
        raise ValueError(
            f"{where}: obs/next_obs/action must be [B, dim] inside an update, got shapes "
            f"{batch.obs.shape}, {batch.next_obs.shape}, {batch.action.shape} "
            "(vmap over extra leading axes)"
        )
    b = batch.obs.shape[0]
    for name, shape, want in (
        ("obs", batch.obs.shape, (b, spec.obs_dim)),
        ("next_obs", batch.next_obs.shape, (b, spec.obs_dim)),
        ("action", batch.action.shape, (b, spec.action_dim)),
        ("reward", batch.reward.shape, (b,)),
        ("terminated", batch.terminated.shape, (b,)),
    ):
        if tuple(shape) != want:
            raise ValueError(f"{where}.{name} has shape {tuple(shape)}, expected {want}")
    return b


def check_scalar_hparams(hparams, what: str = "hparams") -> None:
    for name, leaf in zip(hparams.__dataclass_fields__, jax.tree.leaves(hparams), strict=True):
        if jnp.ndim(leaf) != 0:
            raise ValueError(
                f"{what}.{name} has shape {jnp.shape(leaf)}; inside update every hparam is a "
                "scalar (stack hparams and jax.vmap the update to sweep)"
            )
