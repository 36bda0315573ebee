"""Benchmarks (`python -m upq_jax bench ...`): each returns JSON-able dicts, measured in-process.

Timings are medians over repeats of a jitted `lax.scan` of many steps, after a compile run;
the device is named in every record so figures are never compared across machines.
`training` times the learners, `env` the environments, `data` dataset generation.
"""

from __future__ import annotations

import importlib.util

import jax

from upq_jax.bench.common import (
    device_info,
    random_batch,
    random_dataset,
    record_header,
    share_accelerator,
    time_fn,
)
from upq_jax.bench.data import bench_generate
from upq_jax.bench.env import bench_envs
from upq_jax.bench.training import bench_finetune, bench_pretrain, bench_update, finetune_inputs, time_beside_host_eval

__all__ = [
    "bench_envs",
    "bench_finetune",
    "bench_generate",
    "bench_pretrain",
    "bench_update",
    "device_info",
    "finetune_inputs",
    "random_batch",
    "random_dataset",
    "record_header",
    "run",
    "share_accelerator",
    "time_beside_host_eval",
    "time_fn",
]


def run(what: str = "all", small: bool | None = None) -> list[dict]:
    """Dispatch for `python -m upq_jax bench`; `small` shrinks sizes for a CPU smoke run (the
    default without a GPU, where the full sizes take hours). Records carry the flag."""
    if small is None:
        small = jax.default_backend() == "cpu"
    records: list[dict] = []
    if what in ("update", "all"):
        records += bench_update(steps=50 if small else 1000, hidden=(64, 64) if small else (256, 256))
    if what in ("env", "all"):
        env_sizes = {"batch_sizes": (1, 16) if small else (1, 16, 256, 4096), "steps": 20 if small else 200}
        records += bench_envs(**env_sizes, mujoco_max_batch=256)
        if importlib.util.find_spec("warp") is not None:  # MJX's MuJoCo Warp implementation too
            records += bench_envs(**env_sizes, backends=("mjx",), include_gymnasium=False,
                                  env_options={"mjx": {"impl": "warp"}})
    if what in ("pretrain", "all"):
        records += bench_pretrain(n_agents=(4,) if small else (4, 12), unrolls=(1,) if small else (1, 4),
                                  steps=20 if small else 1000,
                                  size=10_000 if small else 1_000_000,
                                  hidden=(64, 64) if small else (256, 256))
    if what in ("finetune", "all"):
        records += bench_finetune(runs=(1, 2) if small else (1, 16), env_steps=50 if small else 1000,
                                  updates=20 if small else 1000, eval_episodes=2 if small else 10,
                                  size=10_000 if small else 1_000_000, hidden=(64, 64) if small else (256, 256))
    if what in ("data", "all"):
        records += bench_generate(size=2_000 if small else 100_000)
    for r in records:
        r["small"] = small
    return records
