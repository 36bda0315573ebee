"""MJX's "warp" implementation (MuJoCo Warp kernels) on the GPU: parity against the exact C MuJoCo
backend, then throughput beside MJX's JAX implementation, in one process.

    source experiments/gpu/setup.sh; bash experiments/gpu/warp_install.sh
    python3 experiments/gpu/warp_env.py OUT.jsonl [--batches 1 16 256 4096] [--steps 100] [--envs ...]

Parity: 64 episodes per env from gymnasium's reset distribution (the C MuJoCo backend's float64
states, given to both backends) under the same random actions: the largest obs error over the
first 50 steps (hopper, walker2d) or the first step (halfcheetah, chaotic: see the tests), the
largest reward error over the same steps, and whether every episode terminates at the same
step. Throughput rows are `upq_jax.envs.bench` rows (ms per batched step, env-steps/s), impl
"warp" then impl "jax".
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax.bench import device_info
from upq_jax.envs import ENV_NAMES, make_env
from upq_jax.envs.bench import bench_envs


def first_end(terminated: np.ndarray) -> np.ndarray:
    """terminated [B, T] -> first terminating step per episode (T where none)."""
    return np.where(terminated.any(1), terminated.argmax(1), terminated.shape[1])


def parity(name: str, episodes: int = 64, steps: int = 200) -> dict:
    exact, warp = make_env(name, "mujoco"), make_env(name, "mjx", impl="warp")
    q64, v64 = exact.impl.qpos_qvel_f64(exact.reset(jax.random.key(0), episodes).physics)
    actions = jax.random.uniform(jax.random.key(1), (steps, episodes, exact.action_dim), jnp.float32, -1, 1)
    out = {}
    for tag, env, q, v in (("mujoco", exact, q64, v64), ("warp", warp, q64.astype(np.float32), v64.astype(np.float32))):
        state = env.reset_to(q, v, jax.random.key(2))
        _, tr = jax.jit(lambda s, a, env=env: jax.lax.scan(env.step, s, a))(state, actions)
        out[tag] = jax.tree.map(lambda x: np.swapaxes(np.asarray(x), 0, 1), tr)  # [B, T, ...]
    a, b = out["mujoco"], out["warp"]
    k = 1 if name == "halfcheetah" else 50
    end = first_end(a.terminated)
    live = np.arange(steps)[None, :k] < np.minimum(end, k - 1)[:, None] + 1  # steps up to the first end
    return {"env": name, "impl": "warp", "episodes": episodes, "compared_steps": k,
            "obs_max_abs_err": float(np.abs(a.next_obs[:, :k] - b.next_obs[:, :k])[live].max()),
            "reward_max_abs_err": float(np.abs(a.reward[:, :k] - b.reward[:, :k])[live].max()),
            "same_termination_steps": bool((end == first_end(b.terminated)).all()),
            "solver": [warp.impl.iterations, warp.impl.ls_iterations]}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 4096])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--envs", nargs="+", default=list(ENV_NAMES), choices=ENV_NAMES)
    args = p.parse_args()
    info = device_info()

    def write(row):
        with open(args.out, "a") as f:
            f.write(json.dumps({**row, **info}) + "\n")
        print(json.dumps(row), flush=True)

    for name in args.envs:  # each env's parity, then its warp and jax rows: a cut run keeps whole envs
        write(parity(name))
        for impl in ("warp", "jax"):
            for row in bench_envs(env_names=(name,), backends=("mjx",), batch_sizes=tuple(args.batches),
                                  steps=args.steps, include_gymnasium=False, env_options={"mjx": {"impl": impl}}):
                write(row)


if __name__ == "__main__":
    main()
