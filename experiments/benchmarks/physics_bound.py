"""The host's physics floor under a fine-tuning epoch: ms per batched env step of the C MuJoCo
backend's host function (`MujocoBackend._host_step`: the physics at the timed thread count
plus its numpy work, without the JAX callback around it) at the batch sizes an epoch steps:
1 + 10 (one run: collection + evaluation), 16 (16 runs' collection), 160 (their evaluation),
176 (both). A 1000-step epoch cannot take less host time than 1000 such steps, whatever the
device does beside them. Random actions in [-1, 1]; ended episodes restart as in training.

    python3 experiments/benchmarks/physics_bound.py OUT.jsonl [--envs hopper] [--batches 1 11 16 160 176]
"""

from __future__ import annotations

import argparse
import json
import time

import jax.numpy as jnp
import numpy as np

from upq_jax import bench
from upq_jax.envs.mujoco_backend import MujocoBackend


def host_step_ms(backend: MujocoBackend, n: int, steps: int, repeats: int, seed: int = 0) -> tuple[float, int]:
    """Best-of-`repeats` ms per `_host_step` call over `steps` steps of n envs; the thread count."""
    q0 = np.broadcast_to(np.asarray(backend.model.qpos0, np.float32), (n, backend.nq))
    v0 = np.zeros((n, backend.nv), np.float32)
    phys = backend.init(q0.astype(np.float64), v0.astype(np.float64))
    op = np.array(backend._operand(phys, jnp.zeros((n, backend.nu)), jnp.zeros(n, bool), jnp.asarray(q0),
                                   jnp.asarray(v0)))
    width, nu = 2 * backend.nstate, backend.nu
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, n, nu)).astype(np.float32)
    backend._host_step(op)  # builds the batch (times its thread counts) before the clock starts
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for t in range(steps):
            op[:, width : width + nu] = actions[t].view(np.uint32)
            rows, _ = backend._host_step(op)
            op[:, :width] = rows.reshape(n, width)
        best = min(best, (time.perf_counter() - t0) / steps * 1e3)
    return best, backend.threads(n)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out")
    p.add_argument("--envs", nargs="+", default=["hopper", "walker2d", "halfcheetah"])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 11, 16, 160, 176])
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    for name in args.envs:
        backend = MujocoBackend(name)
        for n in args.batches:
            ms, threads = host_step_ms(backend, n, args.steps, args.repeats)
            row = {"bench": "physics_bound", "env": name, "batch": n, "threads": threads,
                   "ms_per_step": ms, **bench.device_info()}
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
