"""A/B in one process: a fine-tuning sweep's checkpoint written in the background (the stages'
`Checkpointer(background=True)`, now) against one written before the next epoch starts (before).

    python experiments/benchmarks/ckpt_background_ab.py OUT.json [--runs 16] [--steps 1000] [--rounds 3] [--small]

The state is a benchmark sweep's (`upq_jax.bench.training.finetune_inputs`: 4-member agents,
density nets, an online ring of 200,000 transitions per run). Each round times, alternating: an
epoch alone; a checkpoint written whole, then an epoch; a background checkpoint, the epoch beside
its write, then the wait for what is left of it. Seconds, medians over rounds. On a CPU-only
machine pass fewer `--steps` (the ring keeps its size); `--small` (tiny networks, dataset and
ring) only checks that the script runs.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from upq_jax.bench import record_header
from upq_jax.bench.training import finetune_inputs
from upq_jax.checkpoint import Checkpointer, keys_as_data, write_json
from upq_jax.training import finetune as F

CAPACITY = 200_000
"""online transitions per run: the paper's 200 epochs of 1000 env steps"""


def _arrays(tree) -> list[np.ndarray]:
    """The leaves on the host, typed PRNG keys as their raw data."""
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(keys_as_data(tree)))]


def _seconds(fn) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--runs", type=int, default=16)
    p.add_argument("--steps", type=int, default=1000, help="env steps and updates per epoch")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--small", action="store_true", help="tiny networks, dataset and ring (a check that it runs)")
    a = p.parse_args(argv)
    capacity = 10 * a.steps if a.small else CAPACITY
    if a.runs < 1 or a.steps < 1 or a.rounds < 1 or capacity % a.steps:
        p.error(f"--runs, --steps and --rounds must be positive and --steps divide {CAPACITY}")
    loop = F.LoopConfig(env_steps=a.steps, updates=a.steps, eval_episodes=5, eval_in="collect",
                        **({"batch_size": 16, "density_batch_size": 16} if a.small else {}))
    env, _, offline, states, hps = finetune_inputs(a.runs, loop, epochs=capacity // a.steps,
                                                   **({"hidden": (16, 16), "size": 1000} if a.small else {}))
    fn = F.make_epoch_fn(env, loop)
    epoch = lambda s: fn(s, hps, offline, 1)[0]  # noqa: E731
    states = jax.block_until_ready(epoch(states))  # compiled
    state_mb = sum(x.nbytes for x in jax.tree.leaves(states) if hasattr(x, "nbytes")) / 2**20
    out = {"alone": [], "sync_save": [], "sync_epoch": [], "background_save": [], "background_epoch": [],
           "background_wait": []}
    scratch = Path(tempfile.mkdtemp(prefix="ckpt-ab-"))
    try:
        sync, background = Checkpointer(scratch / "sync"), Checkpointer(scratch / "background", background=True)
        for r in range(a.rounds):
            out["alone"].append(_seconds(lambda: epoch(states)))
            out["sync_save"].append(_seconds(lambda: sync.save(r + 1, states)))
            out["sync_epoch"].append(_seconds(lambda: epoch(states)))
            out["background_save"].append(_seconds(lambda: background.save(r + 1, states)))
            out["background_epoch"].append(_seconds(lambda: epoch(states)))
            out["background_wait"].append(_seconds(background.wait))
            restored, _ = background.restore(r + 1, states)
            pairs = zip(_arrays(restored), _arrays(states), strict=True)
            same = [np.array_equal(x, y, equal_nan=True) for x, y in pairs]
            assert all(same), "the background checkpoint does not restore the state"
        sync.close()
        background.close()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    med = {k: float(np.median(v)) for k, v in out.items()}
    record = {**record_header("ckpt_background_ab"), "runs": a.runs, "steps": a.steps, "rounds": a.rounds,
              "small": a.small, "online_capacity": capacity,
              "state_mib": round(state_mb, 1), "median_s": med, "all_s": out,
              "before_s": med["sync_save"] + med["sync_epoch"],
              "after_s": med["background_save"] + med["background_epoch"]}
    write_json(a.out, record)
    print(f"state {state_mb:.0f} MiB; checkpoint + next epoch: before {record['before_s']:.3f} s, "
          f"after {record['after_s']:.3f} s (epoch alone {med['alone']:.3f} s; the background write's "
          f"remainder after that epoch {med['background_wait']:.3f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
