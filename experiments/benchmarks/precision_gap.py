"""What the matmul precision does to CQL's critic values at fixed weights: the CQL gap and Q of a
pretrained ensemble's critics computed at several precisions on the same states and sampled
actions, against full float32.

    python experiments/benchmarks/precision_gap.py OUT.json [--ensemble hopper-medium]
        [--task hopper-medium] [--size 20000] [--states 4096] [--precisions bfloat16 ...]

For each agent of the ensemble (a task name with a shipped ensemble, or a file): 4096 states of
the task's dataset (generated at --size transitions where it has to be), the CQL loss's
1 + 3 x 10 actions per state drawn once by `cql.conservative_actions` (uniform, pi(.|s) and
pi(.|s') scored at s, the policy's forward pass in float32), then `cql.critic_values` and
`conservative_gap` at each precision. Recorded per agent and precision: the gap, the mean Q on
the data, the error of every Q against float32 (mean and standard deviation), and the error of
the gradients a critic step takes: the CQL critic loss's gradient (a TD term towards float32's
backup r + 0.99 min Q(s', a') plus 5 x the gap; all critic parameters, relative to float32's norm, and the share of
its entries that are 0 where float32's are not) and the actor's dQ/da. Separates what rounding
adds when it is measured from what a run at that precision learns (precision_learning.py).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax import config as C
from upq_jax import pipeline as P
from upq_jax.agents import cql
from upq_jax.bench import record_header
from upq_jax.checkpoint import write_json
from upq_jax.networks import PRECISIONS, AgentSpec
from upq_jax.pipeline.ensembles import resolve_ensemble
from upq_jax.training.pretrain import load_ensemble

NUM_RANDOM = cql.CQLConfig.num_random


def critic_numbers(spec: AgentSpec, precision: str, actor, critic, obs, next_obs, action, reward, key):
    """(gap, mean Q on the data, every Q [2, 1 + 3K, B], the critic loss's gradient, dQ/da) of one
    agent at `precision`; the sampled actions depend on `key` alone (the policy runs in float32),
    the TD target is float32's backup r + 0.99 min Q(s', a'), a' ~ pi(.|s') (no target network)."""
    b, a_dim = obs.shape[0], spec.action_dim
    f32 = dataclasses.replace(spec, precision="float32")
    mu2, log_std2 = f32.actor_apply(actor, jnp.concatenate([obs, next_obs]))
    mu, std, mu_n, std_n = mu2[:b], jnp.exp(log_std2[:b]), mu2[b:], jnp.exp(log_std2[b:])
    rand_a, (curr_a, curr_logp), (next_a, next_logp) = cql.conservative_actions(
        tuple(jax.random.split(key, 3)), mu, std, mu_n, std_n, NUM_RANDOM)
    at = dataclasses.replace(spec, precision=precision)
    hp = cql.CQLHParams.create(a_dim)  # the CQL defaults: gamma 0.99, min_q_weight 5, temperature 1
    target = reward + hp.gamma * jnp.min(f32.critic_apply(critic, next_obs, next_a[0]), 0)

    def loss(c):
        q, q_rand, q_next, q_curr = cql.critic_values(at, c, obs, obs, action, rand_a, next_a, curr_a)
        gap = cql.conservative_gap(q, q_rand, q_next, q_curr, next_logp, curr_logp, a_dim, hp.temperature)
        td = jnp.sum(jnp.mean((q - target) ** 2, axis=-1))
        return td + hp.min_q_weight * jnp.sum(gap), (gap, q, jnp.concatenate([q[:, None], q_rand, q_next, q_curr], 1))

    (_, (gap, q, every_q)), grads = jax.value_and_grad(loss, has_aux=True)(critic)
    dq_da = jax.grad(lambda a: jnp.sum(jnp.min(at.critic_apply(critic, obs, a), 0)))(action)
    flat = np.concatenate([np.asarray(g).ravel() for g in jax.tree.leaves(grads)])
    return float(jnp.mean(gap)), float(jnp.mean(q)), np.asarray(every_q), flat, np.asarray(dq_da)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="the record to write (JSON)")
    p.add_argument("--ensemble", default="hopper-medium", help="a task name with a shipped ensemble, or a file")
    p.add_argument("--task", default=None, help="whose dataset gives the states (default: --ensemble's task)")
    p.add_argument("--size", type=int, default=20_000, help="transitions of a dataset generated for this")
    p.add_argument("--states", type=int, default=4096)
    p.add_argument("--precisions", nargs="+", default=["default", "bfloat16", "bfloat16-activations"],
                   choices=PRECISIONS, help="compared with float32")
    a = p.parse_args(argv)
    path = resolve_ensemble(a.ensemble)
    spec, params, meta = load_ensemble(path)
    task = a.task or meta.get("task")
    if task is None:
        p.error(f"{path} names no task; pass --task")
    st = P.Stages(task, "data", C.DataConfig(size=a.size), C.PretrainConfig(), C.FinetuneConfig(), Path("."))
    dataset, info = P.resolve(st)
    t = dataset.transitions
    if a.states > dataset.size:
        p.error(f"--states {a.states}: the dataset has {dataset.size} transitions")
    idx = np.sort(np.random.default_rng(0).choice(dataset.size, a.states, replace=False))
    obs, next_obs, action, reward = t.obs[idx], t.next_obs[idx], t.action[idx], t.reward[idx]
    rows = []
    for i in range(int(meta["n_members"])):
        actor, critic = (jax.tree.map(lambda x, i=i: x[i], params[k]) for k in ("actor", "critic"))
        key = jax.random.key(i)
        gap0, q0, every0, grad0, da0 = critic_numbers(spec, "float32", actor, critic, obs, next_obs, action, reward,
                                                      key)
        for prec in a.precisions:
            gap, q, every, grad, da = critic_numbers(spec, prec, actor, critic, obs, next_obs, action, reward, key)
            err = every - every0
            rows.append({"agent": i, "precision": prec, "gap": gap, "gap_float32": gap0, "gap_diff": gap - gap0,
                         "q_data": q, "q_data_float32": q0, "q_error_mean": float(err.mean()),
                         "q_error_std": float(err.std()),
                         "grad_rel_error": float(np.linalg.norm(grad - grad0) / np.linalg.norm(grad0)),
                         "grad_zero_share": float(np.mean((grad == 0) & (grad0 != 0))),
                         "dq_da_rel_error": float(np.linalg.norm(da - da0) / np.linalg.norm(da0))})
            print({k: round(v, 4) if isinstance(v, float) else v for k, v in rows[-1].items()})
    keys = ("gap_diff", "q_error_std", "grad_rel_error", "grad_zero_share", "dq_da_rel_error")
    summary = {prec: {f"{k}_mean": float(np.mean([r[k] for r in rows if r["precision"] == prec])) for k in keys}
               for prec in a.precisions}
    write_json(a.out, {**record_header("precision_gap"), "ensemble": str(a.ensemble), "task": task,
                       "dataset": {"source": info.source, "n_transitions": info.n_transitions},
                       "states": a.states, "actions_per_state": 1 + 3 * NUM_RANDOM, "rows": rows,
                       "summary": summary})
    print(summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
