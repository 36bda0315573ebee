"""Two fine-tuning sweeps on one accelerator at once, against one alone: does a second sweep fill
the first one's gaps (the GPU waits on the host's physics for part of every epoch)?

    python3 experiments/benchmarks/sweeps_side_by_side.py OUT.json [--processes 2] [--runs 16] [--epochs 8]

The script starts worker processes (itself with --worker), each with its share of the
accelerator's memory (`bench.share_accelerator(processes)`, the same share alone and side by
side): first one alone, then --processes at once. A worker builds a benchmark sweep
(`bench.training.finetune_epoch_case`: --runs runs of a fresh 4-member agent or of the shipped
ensemble --ensemble names, a random dataset, 1000 env steps and updates per epoch, 5 evaluation
episodes per run in the training scan (--site), as the pipeline's sweeps), compiles it and runs
one epoch untimed, waits until every worker of its round is that far, then times --epochs
epochs back to back. The record: each round's seconds per epoch (the median of each worker's
epochs), and the throughput of the pair against one sweep after the other,
``processes * alone / side_by_side`` (above 1: running them together gains).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from upq_jax import bench
from upq_jax.bench.training import finetune_epoch_case
from upq_jax.checkpoint import write_json


def worker(args) -> None:
    import jax

    epoch, _ = finetune_epoch_case(args.runs, args.site, args.env, args.size, args.steps, args.episodes,
                                   ensemble=args.ensemble)
    t = time.perf_counter()
    jax.block_until_ready(epoch())
    first = time.perf_counter() - t
    sync = Path(args.sync)
    (sync / f"ready-{args.worker}").touch()
    while not (sync / "go").exists():
        time.sleep(0.01)
    secs = []
    for _ in range(args.epochs):
        t = time.perf_counter()
        jax.block_until_ready(epoch())
        secs.append(time.perf_counter() - t)
    write_json(sync / f"result-{args.worker}.json", {"compile_and_first_s": first, "epoch_s": secs})


def one_round(args, n: int, env: dict[str, str]) -> list[dict]:
    """`n` workers at once, each in environment `env`; each one's timed epochs."""
    with tempfile.TemporaryDirectory() as sync:
        cmd = [sys.executable, __file__, "-", "--sync", sync, "--runs", str(args.runs), "--epochs", str(args.epochs),
               "--env", args.env, "--size", str(args.size), "--steps", str(args.steps),
               "--episodes", str(args.episodes), "--site", args.site] + (
                   ["--ensemble", args.ensemble] if args.ensemble else [])
        procs = [subprocess.Popen(cmd + ["--worker", str(i)], env=env) for i in range(n)]
        while sum((Path(sync) / f"ready-{i}").exists() for i in range(n)) < n:
            if any(p.poll() not in (None, 0) for p in procs):
                raise SystemExit(f"sweeps_side_by_side: a worker failed (status {[p.poll() for p in procs]})")
            time.sleep(0.05)
        (Path(sync) / "go").touch()
        if any(p.wait() != 0 for p in procs):
            raise SystemExit(f"sweeps_side_by_side: a worker failed (status {[p.returncode for p in procs]})")
        return [json.loads((Path(sync) / f"result-{i}.json").read_text()) for i in range(n)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="the JSON record to write")
    p.add_argument("--processes", type=int, default=2, help="sweeps side by side (default 2)")
    p.add_argument("--runs", type=int, default=16, help="runs per sweep (default 16: 4 betas x 4 seeds)")
    p.add_argument("--epochs", type=int, default=8, help="timed epochs per worker")
    p.add_argument("--env", default="hopper", choices=("hopper", "walker2d", "halfcheetah"))
    p.add_argument("--size", type=int, default=1_000_000, help="offline dataset size")
    p.add_argument("--steps", type=int, default=1000, help="env steps and updates per epoch")
    p.add_argument("--episodes", type=int, default=5, help="evaluation episodes per run per epoch")
    p.add_argument("--site", default="train", choices=("collect", "train"),
                   help="where the evaluation runs: the collection or the training scan (default train)")
    p.add_argument("--ensemble", default=None,
                   help="start from this shipped ensemble (a task name or a file) instead of a fresh agent")
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--sync", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker is not None:
        worker(args)
        return 0
    for name in ("processes", "runs", "epochs", "size", "steps"):
        if getattr(args, name) < (2 if name == "processes" else 1):
            p.error(f"--{name} must be at least {2 if name == 'processes' else 1}, got {getattr(args, name)}")
    env = bench.share_accelerator(args.processes)  # the same memory share alone and side by side
    alone = one_round(args, 1, env)
    together = one_round(args, args.processes, env)
    alone_s = statistics.median(alone[0]["epoch_s"])
    side_s = [statistics.median(w["epoch_s"]) for w in together]
    record = {**bench.record_header("sweeps_side_by_side"),
              "what": __doc__.split("\n\n")[0].replace("\n", " "),
              "reproduce": "python experiments/benchmarks/sweeps_side_by_side.py OUT.json " + " ".join(
                  f"--{k} {getattr(args, k)}" for k in ("processes", "runs", "epochs", "env", "size", "steps",
                                                         "episodes", "site", "ensemble") if getattr(args, k)),
              "memory_fraction": env["XLA_PYTHON_CLIENT_MEM_FRACTION"],
              "alone": {"epoch_s": alone_s, "epochs": alone[0]["epoch_s"],
                        "compile_and_first_s": alone[0]["compile_and_first_s"]},
              "side_by_side": {"epoch_s": side_s, "epochs": [w["epoch_s"] for w in together],
                               "compile_and_first_s": [w["compile_and_first_s"] for w in together]},
              "throughput_vs_one_after_the_other": args.processes * alone_s / max(side_s)}
    write_json(args.out, record)
    print(json.dumps({k: record[k] for k in ("alone", "side_by_side", "throughput_vs_one_after_the_other")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
