"""A/B in one process: the fine-tuning sweep's schedules, sequential against staggered.

    python experiments/benchmarks/stagger_ab.py OUT.json [--rounds 3] [--small] [--env hopper]

Seconds per fine-tuning epoch (1000 env steps, 1000 updates, 5 evaluation episodes of the policy
it starts from; a fresh agent and a random 1M-transition dataset, C MuJoCo backend) for:

- 1 run, sequential (the evaluation where the pipeline plays it for one run);
- 16 runs, sequential (collect, then train; the evaluation where the pipeline plays it);
- 16 runs, staggered (`upq_jax.training.stagger`: two halves of 8 half an epoch apart, one
  half's collection beside the other half's updates; an epoch in the middle of a run);

and the minutes of 200 epochs whose first trains 10 x longer (Off2OnRL's schedule; the staggered
first epoch includes the first half's collection alone). Every program is compiled first; the
timings then alternate between the cases in rounds, so a drift of the machine falls on all alike.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax

from upq_jax.bench import record_header
from upq_jax.bench.training import finetune_epoch_case, finetune_inputs
from upq_jax.checkpoint import write_json
from upq_jax.pipeline.placement import finetune_auto_site
from upq_jax.training import finetune as F
from upq_jax.training import stagger

EPOCHS = 200


def seconds(fn) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def sequential_case(runs: int, env_name: str, size: int, steps: int, episodes: int):
    """(evaluation site, an epoch, a first epoch of 10 update chunks)."""
    site = finetune_auto_site(runs, beside_accelerator=jax.default_backend() != "cpu")
    return site, *finetune_epoch_case(runs, site, env_name, size, steps, episodes)


def staggered_case(runs: int, env_name: str, size: int, steps: int, episodes: int):
    """("train", an epoch in the middle of a run, the first epoch)."""
    loop = F.LoopConfig(env_steps=steps, updates=steps, eval_episodes=episodes, eval_in="train")
    env, _, offline, states, hps = finetune_inputs(runs, loop, env_name=env_name, size=size)
    epoch = stagger.make_epoch(env, loop, EPOCHS)
    keys = jax.random.split(jax.random.key(3), runs)
    start = stagger.split(states)
    middle, _, _, _ = jax.block_until_ready(epoch(start, hps, offline, 0, 1, keys))  # A has collected ahead
    return "train", (lambda: epoch(middle, hps, offline, 1, 1, keys)), (lambda: epoch(start, hps, offline, 0, 10, keys))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--rounds", type=int, default=3, help="timing rounds (each times every case once)")
    p.add_argument("--small", action="store_true", help="CPU sizes: 100 updates / env steps, 10k dataset")
    p.add_argument("--env", default="hopper", choices=("hopper", "walker2d", "halfcheetah"))
    p.add_argument("--runs", type=int, default=16, help="the sweep's runs (even)")
    p.add_argument("--no-first", dest="first", action="store_false",
                   help="leave out the first epochs (and the 200-epoch minutes)")
    a = p.parse_args(argv)
    if a.runs < 2 or a.runs % 2:
        p.error(f"--runs must be even and at least 2, got {a.runs}")
    steps, size, episodes = (100, 10_000, 5) if a.small else (1000, 1_000_000, 5)
    t0 = time.perf_counter()
    cases = {("sequential", 1): sequential_case(1, a.env, size, steps, episodes),
             ("sequential", a.runs): sequential_case(a.runs, a.env, size, steps, episodes),
             ("staggered", a.runs): staggered_case(a.runs, a.env, size, steps, episodes)}
    compile_s = {key: seconds(fn) for key, (_, fn, _) in cases.items()}
    print(f"compiled in {time.perf_counter() - t0:.0f} s", flush=True)
    times = {k: [] for k in cases}
    for r in range(a.rounds):
        for key, (_, fn, _) in cases.items():
            times[key].append(seconds(fn))
        print(f"round {r + 1}: " + ", ".join(f"{k[0]} R={k[1]} {v[-1]:.3f} s" for k, v in times.items()), flush=True)
    first = {key: seconds(first) if a.first else None for key, (_, _, first) in cases.items()}
    rows = []
    for (schedule, n), (site, _, _) in cases.items():
        med = statistics.median(times[(schedule, n)])
        rows.append({"schedule": schedule, "runs": n, "seconds_per_epoch": med, "times": times[(schedule, n)],
                     "compile_s": compile_s[(schedule, n)], "first_epoch_s": first[(schedule, n)],
                     "minutes_200_epochs": None if first[(schedule, n)] is None
                     else ((EPOCHS - 1) * med + first[(schedule, n)]) / 60, "eval_site": site,
                     "env": a.env, "env_steps": steps, "updates": steps, "eval_episodes": episodes})
    one = rows[0]["seconds_per_epoch"]
    for row in rows[1:]:
        row["over_one_run"] = row["seconds_per_epoch"] / one
    rows[2]["sequential_over_staggered"] = rows[1]["seconds_per_epoch"] / rows[2]["seconds_per_epoch"]
    for row in rows:
        print({k: v for k, v in row.items() if k != "times"}, flush=True)
    write_json(a.out, {**record_header("stagger_ab"), "small": a.small, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
