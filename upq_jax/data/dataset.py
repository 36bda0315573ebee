"""The on-device offline `Dataset`, uniform sampling from it, and its host-side `DatasetInfo`."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from upq_jax.envs import REF_SCORES, normalized_score
from upq_jax.types import Transition


class DatasetError(ValueError):
    """A dataset that cannot be used; the message is one line naming the file and the problem."""


@struct.dataclass
class Dataset:
    """Offline transitions `[M, ...]` on device (time-out transitions already dropped).

    transitions.obs / next_obs [M, O] float32 · action [M, A] float32 · reward [M] float32 ·
    terminated [M] bool · truncated [M] bool.
    """

    transitions: Transition

    @property
    def size(self) -> int:
        return int(self.transitions.reward.shape[0])

    @classmethod
    def from_numpy(cls, arrays: dict[str, np.ndarray]) -> Dataset:
        """Build from host arrays keyed by the `Transition` field names."""
        fields = {f.name for f in dataclasses.fields(Transition)}
        return cls(Transition(**{k: jnp.asarray(arrays[k]) for k in fields}))


def sample(dataset: Dataset, key: jax.Array, batch_size: int) -> Transition:
    """A uniform batch `Transition [batch_size, ...]` drawn with replacement (jit/vmap-able)."""
    idx = jax.random.randint(key, (batch_size,), 0, dataset.size)
    return jax.tree.map(lambda x: x[idx], dataset.transitions)


def episode_returns_from_rows(rewards: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Returns [E] of the raw D4RL rows [N]; an episode ends at a terminal, a time-out or the end.

    A trailing run of rows with neither flag (data cut mid-episode) counts as one episode.
    """
    rewards = np.asarray(rewards, np.float64).reshape(-1)
    ends = np.flatnonzero(np.logical_or(terminals, timeouts).reshape(-1))
    if rewards.size and (ends.size == 0 or ends[-1] != rewards.size - 1):
        ends = np.append(ends, rewards.size - 1)
    if ends.size == 0:
        return np.zeros(0)
    cumulative = np.concatenate([[0.0], np.cumsum(rewards)])
    starts = np.concatenate([[0], ends[:-1] + 1])
    return cumulative[ends + 1] - cumulative[starts]


def return_stats(env_name: str | None, rows: dict[str, np.ndarray]) -> dict[str, Any]:
    """Episode statistics of raw D4RL rows: n_episodes, return mean/std, and the D4RL normalised
    score mean/std (None for an environment without reference scores)."""
    returns = episode_returns_from_rows(rows["rewards"], rows["terminals"], rows["timeouts"])
    scores = np.asarray(normalized_score(env_name, returns)) if env_name in REF_SCORES else None
    return {
        "n_episodes": len(returns),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "score_mean": None if scores is None else float(scores.mean()),
        "score_std": None if scores is None else float(scores.std()),
    }


@dataclasses.dataclass
class DatasetInfo:
    """Where a dataset came from and what it holds (host side, for logs and results).

    source: "path" | "d4rl" | "minari" | "generated". Returns are over raw episodes (time-out
    rows included); scores are D4RL normalised scores, None where no reference exists.
    """

    task: str
    env_name: str
    kind: str
    source: str
    path: str
    n_transitions: int
    n_episodes: int
    return_mean: float
    return_std: float
    score_mean: float | None = None
    score_std: float | None = None
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
