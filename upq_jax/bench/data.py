"""Dataset-generation benchmark: wall time of `build_dataset` per environment and kind."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import jax

from upq_jax.bench.common import device_info
from upq_jax.data import d4rl_filename
from upq_jax.data.generate import build_dataset, effective_num_envs
from upq_jax.data.generate.cache import KIND_LEVEL
from upq_jax.data.policies import (
    FILE_LEVELS,
    RANDOM_HIDDEN,
    load_replay_record,
    policy_path,
    replay_record_path,
    save_policy,
)
from upq_jax.envs import DEFAULT_BACKEND, env_dims
from upq_jax.networks import AgentSpec


def _stand_in(env_name: str, level: str, folder: Path) -> None:
    """A policy file of the real architecture with random weights (timings don't depend on them)."""
    spec = AgentSpec(*env_dims(env_name), RANDOM_HIDDEN)
    params = spec.init_actor(jax.random.key(1 if level == "medium" else 2))
    save_policy(folder, env_name, level, spec, params, {"env_steps": 0, "eval_return": 0.0, "stand_in": True})


def bench_generate(
    kinds: Sequence[str] = ("random", "medium", "medium-replay", "expert"),
    env_names: Sequence[str] = ("hopper",),
    size: int = 100_000,
    backend: str = DEFAULT_BACKEND,
    seed: int = 0,
    num_envs: int | None = None,
    policy_dir: str | os.PathLike | None = None,
    chunk_steps: int | None = None,
) -> list[dict]:
    """Wall time of `build_dataset` per (env, kind), including compilation (first_chunk_s holds
    most of it) and the HDF5 write, in a temporary folder. Missing policy files are replaced by
    random-weight stand-ins of the same architecture (row key "stand_in"); medium-replay (the
    re-simulated replay record, at most the record's length) is left out where no record exists."""
    records = []
    with tempfile.TemporaryDirectory(prefix="upq_bench_gen_") as tmp:
        pol = Path(tmp) / "policies"
        pol.mkdir()
        stand_in: dict[str, bool] = {}
        for env_name in env_names:
            for level in FILE_LEVELS:
                src = policy_path(env_name, level, policy_dir)
                if src.is_file():
                    shutil.copy(src, pol / src.name)
                else:
                    _stand_in(env_name, level, pol)
                stand_in[f"{env_name}-{level}"] = not src.is_file()
            record = replay_record_path(env_name, policy_dir)
            if record.is_file():
                shutil.copy(record, pol / record.name)
        for env_name in env_names:
            for kind in kinds:
                n_rows = size
                if kind == "medium-replay":
                    if not replay_record_path(env_name, pol).is_file():
                        continue
                    n_rows = min(size, load_replay_record(env_name, pol)[0].steps)
                out = Path(tmp) / kind / d4rl_filename(env_name, kind)
                st = build_dataset(f"{env_name}-{kind}", out, size=n_rows, backend=backend, seed=seed,
                                   progress=False, log=lambda *_: None, num_envs=num_envs,
                                   policy_dir=pol, chunk_steps=chunk_steps)
                n, wall = st["transitions"], st["seconds"]
                levels = {"medium-expert": ("medium", "expert")}.get(kind, (KIND_LEVEL.get(kind),))
                rest_s = st.get("collect_s", 0.0) - st.get("first_chunk_s", 0.0)
                rest_rows = st.get("collected_rows", 0) - st.get("first_chunk_rows", 0)
                e = 1 if kind == "medium-replay" else effective_num_envs(n_rows, num_envs)
                records.append({
                    "what": "generate",
                    "env": env_name,
                    "kind": kind,
                    "backend": backend,
                    "transitions": n,
                    "num_envs": e,
                    "seconds": wall,
                    "first_chunk_s": st.get("first_chunk_s"),
                    "collect_s": st.get("collect_s"),
                    "transitions_per_s": n / wall,
                    "steady_transitions_per_s": rest_rows / rest_s if rest_rows > 0 else None,
                    "stand_in": any(stand_in.get(f"{env_name}-{lv}", False) for lv in levels),
                    **device_info(),
                })
                out.unlink(missing_ok=True)
    return records
