"""What every benchmark shares: the device record, a record's header, a median timer, synthetic
batches and datasets (speed does not depend on the values), the environment of processes that
share one accelerator."""

from __future__ import annotations

import datetime
import os
import platform
import time
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax.data import Dataset
from upq_jax.networks import AgentSpec
from upq_jax.types import Transition
from upq_jax.version import source_commit


def device_info() -> dict:
    d = jax.devices()[0]
    return {
        "platform": d.platform,
        "device": getattr(d, "device_kind", str(d)),
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "host": platform.node(),
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
        "upq_jax_dir": os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    }


def record_header(bench: str) -> dict:
    """The head of a benchmark record: its name, today's date, the checkout's short commit ("+dirty"
    where tracked files differ from it; None outside a git checkout) and `device_info()`."""
    return {"bench": bench, "date": datetime.date.today().isoformat(), "commit": source_commit(mark_dirty=True),
            **device_info()}


def time_fn(fn: Callable[[], object], repeats: int = 5) -> tuple[float, list[float]]:
    """Median wall seconds of ``fn()`` (blocked until ready) over `repeats`, after one warm call."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times)), times


def random_batch(key: jax.Array, spec: AgentSpec, batch: int, done_frac: float = 0.0) -> Transition:
    """Synthetic `Transition` [batch, ...] (benchmarks and tests; speed does not depend on values)."""
    k = jax.random.split(key, 5)
    return Transition(
        obs=jax.random.normal(k[0], (batch, spec.obs_dim)),
        action=jnp.tanh(jax.random.normal(k[1], (batch, spec.action_dim))),
        reward=jax.random.normal(k[2], (batch,)),
        next_obs=jax.random.normal(k[3], (batch, spec.obs_dim)),
        terminated=jax.random.uniform(k[4], (batch,)) < done_frac,
        truncated=jnp.zeros((batch,), bool),
    )


def random_dataset(key: jax.Array, obs_dim: int, action_dim: int, size: int):
    """A synthetic on-device dataset (benchmarks only: speed does not depend on the values)."""
    return Dataset(random_batch(key, AgentSpec(obs_dim, action_dim), size))


MEMORY_FRACTION = 0.9
"""the share of one accelerator's memory that processes started side by side split between them"""


def share_accelerator(processes: int, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """`env` (default ``os.environ``) for one of `processes` processes run side by side on one
    accelerator: each may take ``MEMORY_FRACTION / processes`` of its memory
    (``XLA_PYTHON_CLIENT_MEM_FRACTION``), unless `env` sets that already."""
    share = {"XLA_PYTHON_CLIENT_MEM_FRACTION": f"{MEMORY_FRACTION / processes:.3f}"}
    return {**share, **(os.environ if env is None else env)}
