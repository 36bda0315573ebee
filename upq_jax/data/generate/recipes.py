"""D4RL-style dataset recipes from the committed behaviour policies (no training here).

Recipe (D4RL's, with the policies of `upq_jax.data.policies`), every policy sampled stochastically:
random = a randomly initialised actor; medium / expert = the early-stopped / fully trained SAC
actor; medium-replay = the SAC run's actor snapshots, snapshot k generating its scaled share
(s_{k+1} - s_k) / final_steps of the transitions, in training order; medium-expert = the
medium dataset followed by the expert dataset (each of `size`, i.e. 2 x 1M by default).

Collection: E parallel envs (auto-reset) step in lock-step inside a jitted `lax.scan` over a
chunk of steps (one call per chunk); each env's stream of T = ceil(size / E) steps is stored
contiguously (env-major, so episodes are contiguous as in D4RL) and the flat stream is cut to
exactly `size` rows. A stream's last row is marked a time-out unless it terminates (the
stream is cut there); time-limit ends (1000 steps) are time-outs as in D4RL. For medium-replay
the flat env-major stream plays the role of the SAC replay buffer: position g = e * T + t uses
the snapshot whose scaled interval holds g, so the file is in training order.

infos/qpos and infos/qvel (float64) are the state behind each observation: with the mujoco
backend its exact C MuJoCo state, so `Env.reset_to(qpos, qvel)` + `step` re-simulates a row
bit-for-bit; with mjx its float32 state (re-simulating then also depends on the solver's warm
start). infos/action_log_probs is log pi(a|s) of the behaviour policy; medium-replay adds
infos/policy_index (the snapshot of each row).

Randomness: a seed fixes env resets (key folded with the kind) and every action (key folded
with the step index), so a build is deterministic for (task, size, seed, backend, num_envs),
whatever chunk_steps (checked on CPU; on a GPU, MJX's scatter-adds may differ in the last bits
between runs unless XLA_FLAGS=--xla_gpu_deterministic_ops=true).
"""

from __future__ import annotations

import math
import os
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from upq_jax.data.d4rl import d4rl_filename, read_d4rl, write_d4rl
from upq_jax.data.generate.cache import GENERATOR, KIND_LEVEL, expected_meta, medium_expert_sha, read_metadata
from upq_jax.data.generate.rollout import effective_num_envs, rollout
from upq_jax.data.policies import load_policy
from upq_jax.envs import D4RL_SIZES, DEFAULT_BACKEND, dataset_size, make_env, parse_task
from upq_jax.version import __version__


def replay_boundaries(snapshot_steps: Sequence[int], final_steps: int, size: int) -> np.ndarray:
    """Flat positions [K + 1] where snapshot k's rows start (the last entry is `size`):
    round(s_k / final_steps * size), so snapshot k gets its (s_{k+1} - s_k) share."""
    s = np.asarray(list(snapshot_steps) + [final_steps], np.float64)
    b = np.rint(s / float(final_steps) * size).astype(np.int64)
    b[0], b[-1] = 0, size
    return b


def _kind_key(seed: int, kind: str) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), zlib.crc32(kind.encode()) & 0x7FFFFFFF)


def generate_arrays(
    env_name: str,
    kind: str,
    size: int | None = None,
    backend: str = DEFAULT_BACKEND,
    seed: int = 0,
    num_envs: int | None = None,
    policy_dir: str | os.PathLike | None = None,
    chunk_steps: int | None = None,
    progress: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Rows (flat "infos/..." keys) and metadata of one random / medium / expert /
    medium-replay dataset, in memory."""
    if kind not in KIND_LEVEL:
        raise ValueError(f"generate_arrays makes {', '.join(KIND_LEVEL)}; got {kind!r}")
    size = int(size or dataset_size(env_name, kind))
    if size <= 0:
        raise ValueError(f"size must be positive, got {size}")
    num_envs = effective_num_envs(size, num_envs)
    level = KIND_LEVEL[kind]
    spec, params, pmeta = load_policy(env_name, level, policy_dir)
    env = make_env(env_name, backend)
    boundaries = None
    if level == "replay":
        boundaries = replay_boundaries(pmeta["snapshot_steps"], pmeta["final_steps"], size)
    rows, timing = rollout(env, spec, params, boundaries, size, num_envs, _kind_key(seed, kind),
                            chunk_steps, progress, f"{env_name}-{kind}")
    meta: dict[str, Any] = {
        "generator": GENERATOR,
        "generator_version": __version__,
        "task": f"{env_name}-{kind}",
        "env_name": env_name,
        "kind": kind,
        "backend": backend,
        "seed": int(seed),
        "size": size,
        "num_envs": num_envs,
        "steps_per_env": math.ceil(size / num_envs),
        "policy_level": level,
        "policy_file": os.path.basename(pmeta["path"])
        or f"(random init, seed {pmeta['init_seed']})",
        "policy_sha256": pmeta["sha256"],
        "policy_hidden": list(pmeta["hidden"]),
        "policy_env_steps": int(pmeta.get("env_steps", 0)),
        "policy_sampling": "stochastic",
        "algorithm": "random-init" if level == "random" else "SAC",
    }
    if "eval_return" in pmeta:
        meta["policy_eval_return"] = float(pmeta["eval_return"])
    if pmeta.get("stand_in"):
        meta["policy_stand_in"] = True  # random weights standing in for a trained policy
    if boundaries is not None:
        meta["snapshot_steps"] = [int(s) for s in pmeta["snapshot_steps"]]
        meta["final_steps"] = int(pmeta["final_steps"])
        meta["snapshot_counts"] = np.diff(boundaries).astype(np.int64).tolist()
    meta["_timing"] = timing
    return rows, meta


def _write(path: Path, rows: dict, meta: dict) -> Path:
    return write_d4rl(path, rows, {k: v for k, v in meta.items() if not k.startswith("_")})


def _medium_expert(env_name, path: Path, size, backend, seed, num_envs, policy_dir, chunk_steps,
                   progress, log) -> tuple[dict, dict]:
    """medium rows followed by expert rows; each part is reused from (or written to) its D4RL
    file next to `path` when that file was made with the same settings."""
    parts, metas, timing = [], [], {}
    for kind in ("medium", "expert"):
        want = expected_meta(env_name, kind, size, backend, seed, num_envs, policy_dir)
        sub = path.parent / d4rl_filename(env_name, kind)
        have = read_metadata(sub) if sub.is_file() else None
        if have is not None and all(have.get(k) == v for k, v in want.items()):
            log(f"[generate] {env_name}-medium-expert: reusing {sub}")
            rows, meta = read_d4rl(sub)
        else:
            rows, meta = generate_arrays(env_name, kind, size, backend, seed, num_envs, policy_dir,
                                         chunk_steps, progress)
            for k, v in meta["_timing"].items():
                timing[k] = timing.get(k, 0) + v
            if have is None:
                _write(sub, rows, meta)
                log(f"[generate] wrote {sub} ({len(rows['rewards']):,} transitions)")
            else:
                log(f"[generate] {sub} was made with other settings; left as is,"
                    f" {kind} part built in memory")
        parts.append(rows)
        metas.append(meta)
    n_medium, n_expert = len(parts[0]["rewards"]), len(parts[1]["rewards"])
    keys = [k for k in parts[0] if k in parts[1]]
    rows = {k: np.concatenate([parts[0].pop(k), parts[1].pop(k)]) for k in keys}  # frees parts
    del parts
    m, x = metas
    meta = {
        "generator": GENERATOR,
        "generator_version": __version__,
        "task": f"{env_name}-medium-expert",
        "env_name": env_name,
        "kind": "medium-expert",
        "backend": backend,
        "seed": int(seed),
        "size": int(n_medium + n_expert),
        "n_medium": int(n_medium),
        "n_expert": int(n_expert),
        "num_envs": int(m["num_envs"]),
        "policy_level": "medium+expert",
        "policy_file": f"{m['policy_file']}+{x['policy_file']}",
        "policy_sha256": medium_expert_sha(m, x),
        "policy_sampling": "stochastic",
        "algorithm": "SAC",
        "_timing": timing,
    }
    return rows, meta


def build_dataset(
    task: str,
    path: str | os.PathLike,
    size: int | None = None,
    backend: str = DEFAULT_BACKEND,
    seed: int = 0,
    progress: bool = True,
    log: Callable[[str], Any] = print,
    num_envs: int | None = None,
    policy_dir: str | os.PathLike | None = None,
    chunk_steps: int | None = None,
) -> dict[str, Any]:
    """Generate `task`'s dataset (e.g. "hopper-medium-replay") into the D4RL HDF5 file `path`.

    size: transitions (None: D4RL's); for medium-expert the size of each half, so the file holds
    medium(size) + expert(size), exactly the sibling files a medium / expert build makes.
    num_envs: parallel envs E (None: `default_num_envs`; see `effective_num_envs`);
    chunk_steps: env steps per jitted call (default 50).
    policy_dir: the behaviour-policy folder (None: `upq_jax.data.policies.policy_dir()`).
    Returns {"path", "task", "transitions", "seconds"} plus the collection timing
    ("first_chunk_s", "first_chunk_rows", "collect_s", "collected_rows"; empty when every part
    was reused).
    """
    env_name, kind = parse_task(task)
    if kind is None:
        raise ValueError(f"task {task!r} names no dataset kind, e.g. '{env_name}-medium'")
    path = Path(path)
    t0 = time.perf_counter()
    if kind == "medium-expert":
        half = size or D4RL_SIZES["medium"]
        rows, meta = _medium_expert(env_name, path, half, backend, seed, num_envs, policy_dir,
                                    chunk_steps, progress, log)
    else:
        rows, meta = generate_arrays(env_name, kind, size, backend, seed, num_envs, policy_dir,
                                     chunk_steps, progress)
    _write(path, rows, meta)
    n = len(rows["rewards"])
    seconds = time.perf_counter() - t0
    log(f"[generate] wrote {path} ({n:,} transitions, {env_name}-{kind}, {backend}, seed {seed},"
        f" {seconds:.1f}s)")
    return {"path": os.fspath(path), "task": f"{env_name}-{kind}", "transitions": n,
            "seconds": seconds, **meta["_timing"]}


