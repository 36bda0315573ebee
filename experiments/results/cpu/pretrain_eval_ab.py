"""Same-process A/B of the pretraining evaluation (4 walker2d agents + ensemble, 10 episodes
each, 2 x 256): two scans (the code before) against one batched scan (`pretrain.make_eval_fn`).
Output (one JSON line): experiments/results/cpu/pretrain_eval_ab.json."""

import json
import os
import time

import jax
import jax.numpy as jnp
from upq_jax.ensemble import deterministic_ensemble_action
from upq_jax.evaluate import episode_returns, many_episode_returns

from upq_jax import cql, pretrain
from upq_jax.envs import make_env
from upq_jax.networks import AgentSpec

env = make_env("walker2d", "mujoco")
spec = AgentSpec(env.obs_dim, env.action_dim, (256, 256))
st = pretrain.init_agents(jax.random.key(0), cql.CQLConfig(spec), 4)


@jax.jit
def two_scans(states, key):
    """The evaluation before the change: the agents' episodes, then the ensemble's."""
    single = lambda p, obs: jnp.tanh(spec.actor_apply(p, obs)[0])  # noqa: E731
    ens = lambda p, obs: deterministic_ensemble_action(spec.actor_apply, p, obs)  # noqa: E731
    k_agents, k_ens = jax.random.split(key)
    a = many_episode_returns(env, single, states.actor, jax.random.split(k_agents, 4), 10)
    e, _ = episode_returns(env, ens, states.actor, k_ens, 10)
    return a, e


res = {}
one_batch = lambda s, k: pretrain.make_eval_fn(env, spec, 10)(s.actor, k)  # noqa: E731
for name, fn in (("two_scans", two_scans), ("one_batch", one_batch)) * 2:
    jax.block_until_ready(fn(st, jax.random.key(1)))
    t = time.perf_counter()
    out = jax.block_until_ready(fn(st, jax.random.key(1)))
    res.setdefault(name, []).append(time.perf_counter() - t)
    res[name + "_returns"] = [float(x) for x in jnp.concatenate([out[0].mean(1), out[1].mean()[None]])]
res["device"], res["cpus"] = jax.devices()[0].device_kind, os.cpu_count()
print(json.dumps(res))
