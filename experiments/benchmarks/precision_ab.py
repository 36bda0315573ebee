"""A/B in one process: the matmul precisions of the networks on the two costs of a Table 1 row.

    python experiments/benchmarks/precision_ab.py OUT.json [--precisions default bfloat16] [--stages cql finetune]

- CQL pretraining: one epoch of 1000 updates of 4 vmapped agents (batch 256, 256 x 256, a 1M
  transition dataset), and the minutes that make 1M updates;
- fine-tuning: one epoch (1000 env steps, 1000 updates, 5 evaluation episodes of the policy it
  starts from, played where the pipeline plays them) for 1 run and for 16 vmapped runs, and
  the minutes of 200 epochs whose first trains 10 x longer (Off2OnRL's schedule).

Every program is compiled first; then the timings alternate between the precisions in rounds,
so a drift of the machine falls on both alike. Speed only: whether a precision changes what is
learned is a separate comparison of whole runs (docs/performance.md).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax

from upq_jax.agents import cql
from upq_jax.bench import record_header
from upq_jax.bench.common import random_dataset
from upq_jax.bench.training import finetune_epoch_case
from upq_jax.checkpoint import write_json
from upq_jax.envs import make_env
from upq_jax.networks import PRECISIONS, AgentSpec
from upq_jax.pipeline.placement import finetune_auto_site
from upq_jax.training import pretrain


def seconds(fn) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def cql_case(precision: str, size: int, steps: int):
    env = make_env("walker2d", "mujoco")
    spec = AgentSpec(env.obs_dim, env.action_dim, (256, 256), precision)
    data = random_dataset(jax.random.key(0), env.obs_dim, env.action_dim, size)
    hp = cql.CQLHParams.create(env.action_dim)
    epoch = pretrain.make_epoch_fn(steps, 256, unroll=4 if jax.default_backend() != "cpu" else 1)
    states = pretrain.init_agents(jax.random.key(1), cql.CQLConfig(spec), 4)
    keys = jax.random.split(jax.random.key(2), 4)
    return lambda: epoch(states, keys, data, hp)


def finetune_case(precision: str, runs: int, size: int, steps: int, episodes: int):
    """(evaluation site, an epoch, a first epoch of 10 update chunks)."""
    site = finetune_auto_site(runs, beside_accelerator=jax.default_backend() != "cpu")  # C MuJoCo env
    return site, *finetune_epoch_case(runs, site, size=size, steps=steps, episodes=episodes, precision=precision)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--precisions", nargs="+", default=["default", "bfloat16"], choices=PRECISIONS)
    p.add_argument("--rounds", type=int, default=3, help="timing rounds (each times every case once)")
    p.add_argument("--small", action="store_true", help="CPU sizes: 100 updates / env steps, 10k dataset")
    p.add_argument("--stages", nargs="+", default=["cql", "finetune"], choices=["cql", "finetune"],
                   help="which costs to time (both by default)")
    a = p.parse_args(argv)
    steps, size = (100, 10_000) if a.small else (1000, 1_000_000)
    cases, first_epochs, compile_s = {}, {}, {}  # (stage, precision, agents or runs) -> ...
    for prec in a.precisions:
        t0 = time.perf_counter()
        if "cql" in a.stages:
            cases[("cql", prec, 4)] = ("-", cql_case(prec, size, steps))
        for runs in (1, 16) if "finetune" in a.stages else ():
            site, epoch, first = finetune_case(prec, runs, size, steps, 5)
            cases[("finetune", prec, runs)], first_epochs[("finetune", prec, runs)] = (site, epoch), first
        for key, (_, fn) in cases.items():
            if key[1] == prec:
                compile_s[key] = seconds(fn)
        print(f"{prec}: compiled in {time.perf_counter() - t0:.0f} s", flush=True)
    times = {k: [] for k in cases}
    for r in range(a.rounds):
        for key, (_, fn) in cases.items():
            times[key].append(seconds(fn))
        print(f"round {r + 1}: " + ", ".join(f"{k[0]} {k[1]} R={k[2]} {v[-1]:.3f} s" for k, v in times.items()),
              flush=True)
    first = {key: seconds(fn) for key, fn in first_epochs.items()}
    rows = []
    for key, (site, _) in cases.items():
        stage, prec, n = key
        med = statistics.median(times[key])
        row = {"stage": stage, "precision": prec, "seconds_per_epoch": med, "times": times[key],
               "compile_s": compile_s[key]}
        if stage == "cql":
            row.update(agents=n, updates_per_epoch=steps, minutes_4x1M=1e6 / steps * med / 60)
        else:
            row.update(runs=n, env_steps=steps, updates=steps, eval_episodes=5, eval_site=site,
                       first_epoch_s=first[key], minutes_200_epochs=(199 * med + first[key]) / 60)
        rows.append(row)
    row_of = dict(zip(cases, rows, strict=True))
    for prec in a.precisions if "finetune" in a.stages else ():
        one, sweep = row_of[("finetune", prec, 1)], row_of[("finetune", prec, 16)]
        sweep["over_one_run"] = sweep["seconds_per_epoch"] / one["seconds_per_epoch"]
    for row in rows:
        print({k: v for k, v in row.items() if k != "times"}, flush=True)
    write_json(a.out, {**record_header("precision_ab"), "small": a.small, "stages": a.stages, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
