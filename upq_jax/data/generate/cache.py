"""Whether a generated dataset file still is what the generator would write now (its
settings and the sha256 of the behaviour policies behind it, read from its metadata)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import h5py
import jax
import numpy as np

from upq_jax.data.generate.rollout import effective_num_envs, machine_independent
from upq_jax.data.policies import PolicyNotFoundError, load_policy, load_replay_record
from upq_jax.envs import D4RL_SIZES, dataset_size, parse_task

KIND_LEVEL = {"random": "random", "medium": "medium", "expert": "expert", "medium-replay": "replay"}
GENERATOR = "upq_jax"
RECIPE = 2
"""the recipe's version: 2 keeps only complete episodes of each stream and makes medium-replay
from a replay record (files of an older recipe are regenerated)"""


def policy_device(backend: str) -> str:
    """Where a build's behaviour policy runs: beside C MuJoCo (physics on the host) on the CPU,
    so the rows are the same whatever accelerator the machine has (its matmuls, TF32 on a GPU,
    would change their last bits, and the rollouts diverge from there); beside MJX on the
    default device, with the physics."""
    return "cpu" if machine_independent(backend) else jax.default_backend()


def read_metadata(path: Path) -> dict[str, Any]:
    """metadata/* scalars of an HDF5 file (strings decoded), without reading the rows."""
    out: dict[str, Any] = {}
    try:
        with h5py.File(path, "r") as f:
            group = f.get("metadata")
            for k, v in (group.items() if isinstance(group, h5py.Group) else ()):
                if isinstance(v, h5py.Dataset) and v.ndim == 0:
                    x = v[()]
                    out[k] = x.decode() if isinstance(x, bytes) else np.asarray(x).item()
    except OSError:
        return {}
    return out


def expected_meta(env_name, kind, size, backend, seed, num_envs, policy_dir) -> dict[str, Any]:
    if kind == "medium-replay":  # the re-simulated buffer: C MuJoCo on the host, one stream
        record, sha = load_replay_record(env_name, policy_dir)
        return {"generator": GENERATOR, "recipe": RECIPE, "env_name": env_name, "kind": kind,
                "size": int(size or record.steps),
                "seed": int(seed), "backend": "mujoco", "num_envs": 1, "policy_sha256": sha}
    size = int(size or dataset_size(env_name, kind))
    _, _, pmeta = load_policy(env_name, KIND_LEVEL[kind], policy_dir)
    return {
        "generator": GENERATOR,
        "recipe": RECIPE,
        "env_name": env_name,
        "kind": kind,
        "size": size,
        "seed": int(seed),
        "backend": backend,
        "num_envs": effective_num_envs(size, num_envs),
        "policy_sha256": pmeta["sha256"],
        "policy_device": policy_device(backend),
    }


def medium_expert_sha(medium: dict, expert: dict) -> str:
    """A medium-expert file's policy_sha256, from its parts' metadata (or expected metadata)."""
    return f"medium:{medium['policy_sha256']};expert:{expert['policy_sha256']}"


def cache_mismatch(
    task: str,
    path: str | os.PathLike,
    size: int | None = None,
    backend: str = "mujoco",
    seed: int = 0,
    policy_dir: str | os.PathLike | None = None,
    num_envs: int | None = None,
) -> str | None:
    """Why the generated file `path` no longer is what `build_dataset(task, ...)` with these
    settings would write from the current behaviour policies, e.g. "seed 0, expected 1" (None
    when it is, when this generator did not make the file, or when the policies to compare with
    are missing: the file is then left to the caller)."""
    env_name, kind = parse_task(task)
    have = read_metadata(Path(path))
    if have.get("generator") != GENERATOR:
        return None
    try:
        if kind == "medium-expert":
            half = size or D4RL_SIZES["medium"]
            m, x = (expected_meta(env_name, k, half, backend, seed, num_envs, policy_dir)
                    for k in ("medium", "expert"))
            want = {"recipe": RECIPE, "env_name": env_name, "kind": kind, "size": 2 * int(half), "seed": int(seed),
                    "backend": backend, "policy_sha256": medium_expert_sha(m, x),
                    "policy_device": policy_device(backend)}
        else:
            want = expected_meta(env_name, kind, size, backend, seed, num_envs, policy_dir)
    except PolicyNotFoundError:
        return None
    diff = [f"{k} {have.get(k)!r}, expected {v!r}" for k, v in want.items() if have.get(k) != v]
    return "; ".join(diff) or None


