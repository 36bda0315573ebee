# The committed ensembles evaluated again on the 2-core CPU machine (C MuJoCo, 10 episodes per agent
# and for the ensemble, two seeds): .venv/bin/python experiments/results/h100-s9/reevaluate_on_cpu.py
import json, sys, jax, numpy as np
from upq_jax import pretrain
from upq_jax.envs import make_env
out = {}
for task in ["hopper-medium", "halfcheetah-medium"]:
    spec, params, meta = pretrain.load_ensemble(f"experiments/results/h100-s9/{task}/ensemble.msgpack")
    env = make_env(task, "mujoco")
    ev = pretrain.make_eval_fn(env, spec, 10)
    res = []
    for seed in (1, 2):
        a, e = ev(params["actor"], jax.random.key(seed))
        res.append({"seed": seed, "agents_mean": float(np.mean(a)), "agents": np.mean(a, 1).round(1).tolist(), "ensemble": float(np.mean(e))})
    out[task] = res
    print(task, res, flush=True)
json.dump(out, open("experiments/results/h100-s9/reevaluate_on_cpu.json", "w"), indent=1)
