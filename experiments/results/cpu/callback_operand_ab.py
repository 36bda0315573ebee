"""A/B on this 2-core CPU: the C MuJoCo callback with two operands (the state rows and the
packed action / reset inputs, as at commit b3563aa) against one operand (both in one uint32
array, the current code). `jax.pure_callback` converts every operand into a jax Array before
the callback runs, and on the CPU client that costs about 0.1 ms per operand per step. Same
process, alternating, best of 5; ms per env step of a jitted random-action rollout
(`upq_jax.envs.bench`), and a check that both give bit-identical states.
Run: python experiments/results/cpu/callback_operand_ab.py [OLD_BACKEND.py [OUT.json]] (the old module's
source; default `git show b3563aa:...`, which needs the git history: elsewhere pass a file
written by that command)."""

import dataclasses
import json
import math
import subprocess
import sys
import types
from pathlib import Path

import jax
import numpy as np
from upq_jax.envs.bench import _bench_jax, _rollout_fn

from upq_jax.envs import make_env

old_src = (Path(sys.argv[1]).read_text() if len(sys.argv) > 1 else
           subprocess.run(["git", "show", "b3563aa:upq_jax/envs/mujoco_backend.py"], capture_output=True,
                          text=True, check=True).stdout)
old_mod = types.ModuleType("old_mujoco_backend")
exec(compile(old_src, "old_mujoco_backend", "exec"), old_mod.__dict__)

res, identical = {}, {}
for name in ("hopper", "walker2d", "halfcheetah"):
    new = make_env(name, "mujoco")
    variants = {"two operands": dataclasses.replace(new, impl=old_mod.MujocoBackend(name)), "one operand": new}
    key = jax.random.key(3)
    start = new.reset(key, 4)
    finals = [np.asarray(_rollout_fn(e, 300)(start, key)[0].physics.rows) for e in variants.values()]
    identical[name] = bool(np.array_equal(*finals))
    for batch in (1, 16):
        for _ in range(5):
            for label, env in variants.items():
                k = f"{name}/{batch}/{label}"
                res[k] = min(res.get(k, math.inf), _bench_jax(env, batch, 1000, 0)["ms_per_step"])
        b, a = res[f"{name}/{batch}/two operands"], res[f"{name}/{batch}/one operand"]
        print(f"{name} batch {batch}: {b:.3f} -> {a:.3f} ms per step ({b / a:.2f}x); identical states: "
              f"{identical[name]}", flush=True)
out = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).with_suffix(".json")
out.write_text(json.dumps({"machine": "2-core CPU (this repo's dev machine)", "jax": jax.__version__,
                           "ms_per_step_best_of_5": res, "bit_identical_states_300_steps": identical},
                          indent=1) + "\n")
print("wrote", out, file=sys.stderr)
