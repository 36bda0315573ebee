"""The fine-tuning benchmark's sweep / one-run ratio in one process: seconds per epoch (1000 env
steps, 1000 updates, 10 evaluation episodes per run) for each run count, with the evaluation
where `--eval-on` puts it for that count ("collect": in the collection scan, the pipeline's
default; "host": the host CPU beside the epoch). Hopper, C MuJoCo backend, full sizes (a fresh
agent, a random 1M-transition dataset).

    source experiments/gpu/setup.sh
    python3 experiments/gpu/sweep_ratio.py OUT.jsonl [--runs 1 16] [--eval-on collect collect]
"""

from __future__ import annotations

import argparse
import json

import jax

from upq_jax import bench
from upq_jax import finetune as F


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out")
    p.add_argument("--runs", type=int, nargs="+", default=[1, 16])
    p.add_argument("--eval-on", nargs="+", choices=("collect", "host"), default=None,
                   help="one site per run count (default: collect for all)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--env-steps", type=int, default=1000)
    p.add_argument("--updates", type=int, default=1000)
    p.add_argument("--size", type=int, default=1_000_000)
    args = p.parse_args()
    sites = args.eval_on or ["collect"] * len(args.runs)
    if len(sites) != len(args.runs):
        p.error(f"--eval-on needs one site per run count ({len(args.runs)}), got {len(sites)}")
    loop = F.LoopConfig(env_steps=args.env_steps, updates=args.updates)
    epoch_s = {}
    for r, site in zip(args.runs, sites, strict=True):
        env, spec, offline, states, hps = bench.finetune_inputs(r, loop, size=args.size)
        keys = jax.random.split(jax.random.key(3), r)
        if site == "host":
            host = lambda: F.host_eval(env, spec, loop.eval_episodes, states.agent.actor, keys)  # noqa: E731
            secs = bench.time_beside_host_eval(F.make_epoch_fn(env, loop, "epoch"), host, states, hps, offline,
                                               args.repeats)
        else:
            fn = F.make_epoch_fn(env, loop, "epoch", evaluate=True)
            secs, _ = bench.time_fn(lambda fn=fn: fn(states, hps, offline, 1, keys), args.repeats)
        epoch_s[r] = secs
        row = {"bench": "sweep_ratio", "runs": r, "eval_site": site, "epoch_s": secs,
               "ratio_to_first": secs / epoch_s[args.runs[0]], "env_steps": loop.env_steps,
               "updates": loop.updates, **bench.device_info()}
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
