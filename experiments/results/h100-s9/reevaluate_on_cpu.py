"""The committed hopper-medium and halfcheetah-medium ensembles evaluated again on the 2-core CPU
machine (C MuJoCo, 10 episodes per agent and for the ensemble policy, two seeds):

    .venv/bin/python experiments/results/h100-s9/reevaluate_on_cpu.py
"""

import json

import jax
import numpy as np

from upq_jax import pretrain
from upq_jax.envs import make_env

HERE = "experiments/results/h100-s9"
out = {}
for task in ["hopper-medium", "halfcheetah-medium"]:
    spec, params, meta = pretrain.load_ensemble(f"{HERE}/{task}/ensemble.msgpack")
    evaluate = pretrain.make_eval_fn(make_env(task, "mujoco"), spec, 10)
    res = []
    for seed in (1, 2):
        agents, ens = evaluate(params["actor"], jax.random.key(seed))
        res.append({"seed": seed, "agents_mean": float(np.mean(agents)),
                    "agents": np.mean(agents, 1).round(1).tolist(), "ensemble": float(np.mean(ens))})
    out[task] = res
    print(task, res, flush=True)
with open(f"{HERE}/reevaluate_on_cpu.json", "w") as f:
    json.dump(out, f, indent=1)
