"""The fine-tuning benchmark's sweep / one-run ratio in one process: seconds per epoch (1000 env
steps, 1000 updates, 10 evaluation episodes per run unless `--eval-episodes` says) for each
run count and each evaluation site of `--eval-on` ("collect": in the collection scan;
"train": in the training scan, the physics on the host beside the updates; "host": the host
CPU beside the epoch); each row's ratio is to the first run count's epoch with the same site.
Hopper unless `--env` says, C MuJoCo backend, full sizes (a fresh agent, or the shipped
ensemble `--ensemble` names, whose episodes last as a trained policy's; a random 1M-transition
dataset).

    python3 experiments/benchmarks/sweep_ratio.py OUT.jsonl [--runs 1 16] [--eval-on collect train]
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax

from upq_jax import bench
from upq_jax.training import finetune as F


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out")
    p.add_argument("--runs", type=int, nargs="+", default=[1, 16])
    p.add_argument("--eval-on", nargs="+", choices=("collect", "train", "host"), default=["collect"],
                   help="evaluation sites, each timed at every run count")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--env-steps", type=int, default=1000)
    p.add_argument("--updates", type=int, default=1000)
    p.add_argument("--size", type=int, default=1_000_000)
    p.add_argument("--eval-episodes", type=int, default=F.LoopConfig.eval_episodes)
    p.add_argument("--env", default="hopper", choices=("hopper", "walker2d", "halfcheetah"))
    p.add_argument("--ensemble", default=None,
                   help="start from this shipped ensemble (a task name or a file) instead of a fresh agent, "
                        "so that the evaluation episodes last as long as a trained policy's")
    args = p.parse_args()
    loop = F.LoopConfig(env_steps=args.env_steps, updates=args.updates, eval_episodes=args.eval_episodes)
    epoch_s = {}
    for r in args.runs:
        env, spec, offline, states, hps = bench.finetune_inputs(r, loop, env_name=args.env, size=args.size,
                                                                 ensemble=args.ensemble)
        keys = jax.random.split(jax.random.key(3), r)
        for site in args.eval_on:
            if site == "host":
                host = lambda: F.host_eval(env, spec, loop.eval_episodes, states.agent.actor, keys)  # noqa: E731
                secs = bench.time_beside_host_eval(F.make_epoch_fn(env, loop, "epoch"), host, states, hps, offline,
                                                   args.repeats)
            else:
                lc = dataclasses.replace(loop, eval_in=site)
                fn = F.make_epoch_fn(env, lc, "epoch", evaluate=True)
                secs, _ = bench.time_fn(lambda fn=fn: fn(states, hps, offline, 1, keys), args.repeats)
            epoch_s.setdefault(site, secs)
            row = {"bench": "sweep_ratio", "runs": r, "eval_site": site, "epoch_s": secs,
                   "ratio_to_first": secs / epoch_s[site], "env": args.env, "ensemble": args.ensemble,
                   "eval_episodes": loop.eval_episodes, "env_steps": loop.env_steps, "updates": loop.updates,
                   **bench.device_info()}
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
