"""Spread the runs axis of a sweep (or the agents axis of pretraining) over all devices.

A function vmapped over a leading runs axis is wrapped in `jax.shard_map` over a 1-D mesh
named "runs": each device runs its own slice of the runs (host callbacks of the C MuJoCo
backend included), shared arguments are replicated, and the algorithm code is unchanged. On
one device `default_mesh` returns None and callers use the function as it is.

Multi-host: call ``jax.distributed.initialize()`` in every process before anything else
(e.g. one process per host under SLURM or with JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES /
JAX_PROCESS_ID set); `jax.devices()` then lists every host's devices and the same mesh spans
them, so R runs are split over all GPUs of all hosts (R must divide evenly).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

AXIS = "runs"


def runs_mesh(devices: Sequence | None = None) -> Mesh:
    return Mesh(np.asarray(list(devices) if devices is not None else jax.devices()), (AXIS,))


def shard_runs(fn: Callable, mesh: Mesh, sharded: Sequence[bool], n_out: int) -> Callable:
    """shard_map `fn` over the runs axis: arguments flagged in `sharded` are split on axis 0,
    the others replicated; all `n_out` outputs are split on axis 0."""
    in_specs = tuple(P(AXIS) if s else P() for s in sharded)
    out_specs = tuple(P(AXIS) for _ in range(n_out)) if n_out > 1 else P(AXIS)
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)


def check_divisible(n_runs: int, mesh: Mesh, what: str = "runs") -> None:
    if n_runs % mesh.size:
        raise ValueError(
            f"{n_runs} {what} cannot be split evenly over {mesh.size} devices; use a multiple of "
            f"{mesh.size} (e.g. more seeds) or limit the devices (CUDA_VISIBLE_DEVICES)"
        )


def default_mesh(n_runs: int) -> Mesh | None:
    """A runs mesh over all devices when there are several and they divide n_runs, else None."""
    if jax.device_count() < 2 or n_runs % jax.device_count():
        return None
    return runs_mesh()
