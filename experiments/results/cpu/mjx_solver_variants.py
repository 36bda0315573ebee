"""MJX halfcheetah under other constraint solvers (CG against the default Newton), on this CPU:
the float32 short-horizon parity check of tests/test_envs.py (3 steps from every state of 5
gymnasium episodes of random actions) and the time of a batched step at batch 256.

    .venv/bin/python experiments/results/cpu/mjx_solver_variants.py OUT.json

CPU timings only rank the variants' work; GPU throughput needs a GPU run.
"""

import copy
import json
import sys
import time
from pathlib import Path

import jax
import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).parents[3] / "tests"))
import test_envs as T  # noqa: E402  (the parity reference and rollout helpers)

from upq_jax.envs import core  # noqa: E402
from upq_jax.envs import mjx_backend as MB  # noqa: E402
from upq_jax.envs.spec import load_model  # noqa: E402

VARIANTS = [("newton", 4, 4), ("cg", 4, 4), ("cg", 8, 4), ("cg", 16, 4), ("cg", 4, 1)]
SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}


def make(name, solver, iterations, ls):
    model = copy.copy(load_model(name))
    model.opt.solver = SOLVERS[solver]
    original, MB.load_model = MB.load_model, lambda n: model
    try:
        impl = MB.MjxBackend(name, iterations, ls)
    finally:
        MB.load_model = original
    return core.Env(name=name, backend="mjx", obs_dim=impl.nq - 1 + impl.nv, action_dim=impl.nu, nq=impl.nq,
                    nv=impl.nv, dt=impl.dt, impl=impl, max_episode_steps=1000)


def parity(env, ref, k=3):
    starts = [(e, t) for e in range(T.EPISODES) for t in range(ref["length"][e] - k + 1)]
    ei, ti = np.array(starts).T
    state = env.reset_to(ref["qpos"][ei, ti], ref["qvel"][ei, ti], jax.random.key(0))
    actions = np.stack([ref["actions"][ei, ti + j] for j in range(k)], axis=1)
    _, tr = T.rollout(env, state, actions)
    out = {}
    for j in range(k):
        err = np.abs(np.asarray(tr.next_obs[:, j]) - ref["obs"][ei, ti + j]).max(-1)
        out[f"step{j}_max"], out[f"step{j}_q99"] = float(np.nanmax(err)), float(np.nanquantile(err, 0.99))
    out["passes_test"] = bool(out["step0_max"] < 1e-3 and out["step1_max"] < 1e-2 and out["step2_max"] < 1e-2
                              and all(out[f"step{j}_q99"] < 1e-3 for j in range(k)))
    return out


def step_time(env, batch=256, steps=20):
    state = env.reset(jax.random.key(1), batch)
    actions = jax.random.uniform(jax.random.key(2), (steps, batch, env.action_dim), minval=-1, maxval=1)
    run = jax.jit(lambda s, a: jax.lax.scan(env.step, s, a))
    jax.block_until_ready(run(state, actions))
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(run(state, actions))
        best = min(best, (time.perf_counter() - t0) / steps)
    return best


def main(out):
    ref = T.gym_reference("halfcheetah")
    rows = []
    for solver, it, ls in VARIANTS:
        env = make("halfcheetah", solver, it, ls)
        row = {"env": "halfcheetah", "solver": solver, "iterations": it, "ls_iterations": ls, **parity(env, ref),
               "cpu_ms_per_step_batch256": 1e3 * step_time(env)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    Path(out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main(sys.argv[1])
