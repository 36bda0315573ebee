"""C MuJoCo step latency at the fine-tuning batch sizes (1 run, 16 runs, 16 runs + 160 eval
envs), with the thread count `MujocoBackend` picked for each batch on this host.
Usage: python3 experiments/gpu/env_threads.py OUT.jsonl"""

import json
import sys

from upq_jax.envs import make_env
from upq_jax.envs.bench import _bench_gymnasium, _bench_jax

with open(sys.argv[1], "a") as f:
    for name in ("hopper", "walker2d"):
        env = make_env(name, "mujoco")
        for batch in (1, 11, 16, 176):
            row = _bench_jax(env, batch, 300, 0)  # names the thread count picked ("nthread")
            f.write(json.dumps(row) + "\n")
            print(name, batch, round(row["ms_per_step"], 3), "ms, threads", row["nthread"], flush=True)
        f.write(json.dumps(_bench_gymnasium(name, 1, 300, 0)) + "\n")
