"""A/B in one process: an evaluation rollout that holds the envs whose episode has ended (their C
MuJoCo physics skipped; the pipeline's evaluations now) against one that steps them all to the
time limit (before). Same returns either way (checked here); seconds per evaluation.

    python experiments/benchmarks/eval_hold_ab.py OUT.json [--env hopper] [--episodes 5 10 160]

The policy is a freshly initialised actor, so hopper's and walker2d's episodes end within tens
of steps: the most holding can save. A policy whose episodes last all 1000 steps gains nothing;
the record gives the mean episode length, which sets the saving.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax.bench import record_header, time_fn
from upq_jax.checkpoint import write_json
from upq_jax.envs import make_env
from upq_jax.networks import AgentSpec
from upq_jax.training.evaluate import rollout_init, rollout_tally


def rollout_fn(env, spec, episodes: int, hold: bool):
    """jit((actor, key) -> (returns [E], lengths [E])): `env.max_episode_steps` steps of tanh(mu),
    each episode counted to its first end; `hold` passes the alive flags as `Env.step`'s active envs."""

    def run(actor, key):
        def body(carry, _):
            action = jnp.tanh(spec.actor_apply(actor, carry[0].obs)[0])
            return rollout_tally(carry, *env.step(carry[0], action, carry[3] if hold else None)), None

        carry, _ = jax.lax.scan(body, rollout_init(env.reset(key, episodes)), None, length=env.max_episode_steps)
        return carry[1], carry[2]

    return jax.jit(run)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--env", default="hopper")
    p.add_argument("--episodes", type=int, nargs="+", default=[5, 10, 160])
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args(argv)
    env = make_env(a.env, "mujoco", max_episode_steps=1000)
    spec = AgentSpec(env.obs_dim, env.action_dim)
    actor = spec.init_actor(jax.random.key(0))
    rows = []
    for e in a.episodes:
        key = jax.random.key(1)
        before, after = rollout_fn(env, spec, e, hold=False), rollout_fn(env, spec, e, hold=True)
        (r0, n0), (r1, _) = jax.device_get(before(actor, key)), jax.device_get(after(actor, key))
        assert np.array_equal(r0, r1), "holding finished envs changed the returns"
        t0, _ = time_fn(lambda f=before: f(actor, key), a.repeats)
        t1, _ = time_fn(lambda f=after: f(actor, key), a.repeats)
        rows.append({"env": a.env, "episodes": e, "mean_episode_length": float(np.mean(n0)),
                     "return_mean": float(r0.mean()), "seconds_all_stepped": t0, "seconds_held": t1,
                     "speedup": t0 / t1})
        print(rows[-1], flush=True)
    write_json(a.out, {**record_header("eval_hold_ab"), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
