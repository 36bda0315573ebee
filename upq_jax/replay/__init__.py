"""Replay for fine-tuning: the balanced buffer (offline data + online ring, exact proportional
sampling; `upq_jax.replay.buffer`) and the density-ratio net that sets its priorities
(`upq_jax.replay.density`). The buffer's functions are this package's API:
``replay.init / add / sample / set_priorities / ...``."""

from upq_jax.replay.buffer import (
    ReplayState,
    SampleMode,
    add,
    gather,
    init,
    is_online,
    online_mass_fraction,
    sample,
    sample_offline,
    sample_online,
    sample_prioritized,
    set_priorities,
)

__all__ = [
    "ReplayState",
    "SampleMode",
    "add",
    "gather",
    "init",
    "is_online",
    "online_mass_fraction",
    "sample",
    "sample_offline",
    "sample_online",
    "sample_prioritized",
    "set_priorities",
]
