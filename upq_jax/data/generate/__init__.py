"""D4RL-style dataset generation from behaviour policies: the collection engine (`rollout`),
D4RL's recipes (`recipes`: random, medium, expert, medium-replay, medium-expert) and the check
of a cached file against what would be generated now (`cache`)."""

from upq_jax.data.generate.cache import cache_mismatch
from upq_jax.data.generate.recipes import build_dataset, generate_arrays
from upq_jax.data.generate.rollout import default_num_envs, effective_num_envs

__all__ = [
    "build_dataset",
    "cache_mismatch",
    "default_num_envs",
    "effective_num_envs",
    "generate_arrays",
]
