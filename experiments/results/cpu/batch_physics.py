"""Is the C MuJoCo backend's batched step physics-bound? `mujoco.batch.Batch.step` (what the
backend calls inside its callback) against a plain `mj_step` loop on one MjData, per env step
(the env's frame skip of 4 substeps), best of 3 x 200 steps, random controls:

    .venv/bin/python experiments/results/cpu/batch_physics.py experiments/results/cpu/batch_physics.json
"""

import json
import os
import sys
import time

import mujoco
import numpy as np
from mujoco import batch as mj_batch

from upq_jax.envs.spec import SPECS, load_model

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def best_of(fn, reps=3, steps=200):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        ts.append((time.perf_counter() - t0) / steps)
    return min(ts)


def main(out):
    rows = []
    for env in ("hopper", "walker2d", "halfcheetah"):
        m, skip = load_model(env), SPECS[env].frame_skip
        d = mujoco.MjData(m)
        row0 = np.empty(mujoco.mj_stateSize(m, _STATE))
        mujoco.mj_getState(m, d, row0, _STATE)
        rng = np.random.default_rng(0)

        def plain():
            d.ctrl[:] = rng.uniform(-1, 1, m.nu)
            mujoco.mj_step(m, d, nstep=skip)

        plain_s = best_of(plain)
        for n in (1, 16, 256):
            for threads in sorted({1, min(n, os.cpu_count() or 1)}):
                b = mj_batch.Batch(m, nsim=n, nthread=threads)
                b.state[:] = row0

                def batched():
                    b.ctrl[:] = rng.uniform(-1, 1, (n, m.nu))
                    b.step(nstep=skip)

                s = best_of(batched)
                rows.append({"env": env, "batch": n, "threads": threads, "ms_per_step": s * 1e3,
                             "us_per_env_step": s / n * 1e6, "plain_mj_step_us_per_env_step": plain_s * 1e6,
                             "cpus": os.cpu_count()})
                print(json.dumps(rows[-1]), flush=True)
    with open(out, "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
