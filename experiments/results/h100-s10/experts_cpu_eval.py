"""The tenth lease's SAC experts (committed in upq_jax/policies/, float16) evaluated on the 2-core
CPU machine with the C MuJoCo backend: deterministic policy (tanh of the mean), 20 episodes, two
seeds, raw return and D4RL normalised score; also the share of D4RL's expert reference return.

    .venv/bin/python experiments/results/h100-s10/experts_cpu_eval.py
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
from upq_jax.evaluate import many_episode_returns
from upq_jax.policies import load_policy

from upq_jax.envs import make_env, normalized_score

D4RL_EXPERT = {"hopper": 3234.3, "walker2d": 4592.3, "halfcheetah": 12135.0}  # REFERENCE.md
out = {}
for name in ["hopper", "walker2d", "halfcheetah"]:
    spec, params, meta = load_policy(name, "expert")
    env = make_env(name, "mujoco")
    act = lambda p, obs, spec=spec: jnp.tanh(spec.actor_apply(p, obs)[0])  # noqa: E731
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32)[None], params)
    rows = []
    for seed in (1, 2):
        ret = np.asarray(jax.jit(lambda p, k: many_episode_returns(env, act, p, k, 20))(
            params, jax.random.key(seed)[None]))[0]
        rows.append({"seed": seed, "return_mean": float(ret.mean()), "return_std": float(ret.std()),
                     "return_min": float(ret.min()), "score": float(normalized_score(name, ret.mean())),
                     "share_of_d4rl_expert": float(ret.mean() / D4RL_EXPERT[name])})
    out[name] = {"sha256": meta["sha256"], "env_steps": meta["env_steps"], "training_device": meta["device"],
                 "training_eval_return": meta["eval_return"], "cpu": rows}
    print(name, json.dumps(out[name]), flush=True)
with open("experiments/results/h100-s10/experts_cpu_eval.json", "w") as f:
    json.dump(out, f, indent=1)
