"""A/B on this 2-core CPU: the C MuJoCo callback's host function before (it called numpy on
the jax Arrays the callback passes, so `np.reshape` dispatched a JAX op every step) and after
(numpy views first). Same process, alternating, best of 3; ms per env step of a jitted
random-action rollout (`upq_jax.envs.bench`). Run: python experiments/results/cpu/host_step_ab.py"""

import json
import math
import subprocess
import sys
import types
from pathlib import Path

from upq_jax.envs.bench import _bench_jax

from upq_jax.envs import make_env
from upq_jax.envs import mujoco_backend as MB

old_src = subprocess.run(["git", "show", "e09ef94:upq_jax/envs/mujoco_backend.py"], capture_output=True,
                         text=True, check=True).stdout
old_mod = types.ModuleType("old_mujoco_backend")
exec(compile(old_src, "old_mujoco_backend", "exec"), old_mod.__dict__)
variants = {"before": old_mod.MujocoBackend._host_step, "after": MB.MujocoBackend._host_step}

res = {}
for name in ("hopper", "walker2d", "halfcheetah"):
    env = make_env(name, "mujoco")
    for batch in (1, 16):
        for _ in range(3):
            for label, fn in variants.items():
                env.impl._host_step = types.MethodType(fn, env.impl)
                ms = _bench_jax(env, batch, 500, 0)["ms_per_step"]
                key = f"{name}/{batch}/{label}"
                res[key] = min(res.get(key, math.inf), ms)
        del env.impl._host_step
        b, a = res[f"{name}/{batch}/before"], res[f"{name}/{batch}/after"]
        print(f"{name} batch {batch}: {b:.3f} -> {a:.3f} ms per step ({b / a:.2f}x)", flush=True)
out = Path(__file__).with_suffix(".json")
out.write_text(json.dumps({"machine": "2-core CPU (this repo's dev machine)", "ms_per_step_best_of_3": res},
                          indent=1) + "\n")
print("wrote", out, file=sys.stderr)
