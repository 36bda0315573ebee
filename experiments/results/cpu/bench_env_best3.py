"""CPU env latency with more steps than `bench env --small`: best of 3 timed runs per row.

    python experiments/results/cpu/bench_env_best3.py OUT.json
"""

import json
import sys

from upq_jax.envs import bench as B
from upq_jax.envs.core import make_env


def best_of_3(measure) -> dict:
    runs = [measure() for _ in range(3)]
    best = min(runs, key=lambda r: r["ms_per_step"])
    best["ms_per_step_runs"] = [round(r["ms_per_step"], 4) for r in runs]
    print(json.dumps(best), flush=True)
    return best


rows = []
for name in ("hopper", "walker2d", "halfcheetah"):
    for backend in ("mujoco", "mjx"):
        env = make_env(name, backend)
        for b in (1, 16, 256):
            steps = 1000 if (backend == "mujoco" and b <= 16) else 200
            rows.append(best_of_3(lambda env=env, b=b, steps=steps: B._bench_jax(env, b, steps, 0)))
    for b in (1, 16):
        rows.append(best_of_3(lambda name=name, b=b: B._bench_gymnasium(name, b, 1000, 0)))
with open(sys.argv[1], "w") as f:
    json.dump({"machine": "2-core CPU (this repository's development machine)", "jax_platform": "cpu", "rows": rows},
              f, indent=1)
