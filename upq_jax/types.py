"""Pytrees shared by every floor: a `Transition` is one step (or a batch of steps) of experience."""

from __future__ import annotations

import jax
from flax import struct


@struct.dataclass
class Transition:
    """One environment step; every field may carry leading batch axes ``[...]``.

    obs [..., O] float32 · action [..., A] float32 · reward [...] float32 ·
    next_obs [..., O] float32 (the true next observation, also at episode ends) ·
    terminated [...] bool (an absorbing end: no bootstrap) · truncated [...] bool (time limit).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.reward.shape)
