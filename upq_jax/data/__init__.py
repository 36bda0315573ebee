"""Offline datasets: D4RL/Minari readers, the D4RL writer, resolution, the on-device `Dataset`;
dataset generation from behaviour policies lives in `upq_jax.data.generate`."""

from upq_jax.data.d4rl import check_arrays, d4rl_filename, describe, read_d4rl, to_transitions, write_d4rl
from upq_jax.data.dataset import Dataset, DatasetError, DatasetInfo, episode_returns_from_rows, return_stats, sample
from upq_jax.data.minari import read_minari
from upq_jax.data.resolve import default_paths, resolve_dataset

__all__ = [
    "Dataset",
    "DatasetError",
    "DatasetInfo",
    "check_arrays",
    "d4rl_filename",
    "default_paths",
    "describe",
    "episode_returns_from_rows",
    "read_d4rl",
    "read_minari",
    "resolve_dataset",
    "return_stats",
    "sample",
    "to_transitions",
    "write_d4rl",
]
