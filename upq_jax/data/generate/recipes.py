"""D4RL's dataset recipes from the committed behaviour policies (no training here).

random = a randomly initialised actor; medium / expert = the medium / fully trained SAC actor
(docs/datasets.md says how each was chosen), sampled stochastically by `rollout` (E parallel
envs, each stream stored contiguously, cut to exactly `size` rows); medium-replay = the whole
replay buffer of the SAC run behind the medium policy, re-simulated from its replay record
(`upq_jax.data.replay_record`), in training order, with that run's cut episodes (rlkit's path
collector started fresh episodes at every epoch); medium-expert = the medium dataset followed by
the expert dataset (each of `size`, i.e. 2 x 1M by default). Time-limit ends are time-outs as in
D4RL.

infos/qpos and infos/qvel (float64) are the state behind each observation: with the mujoco
backend its exact C MuJoCo state, so `Env.reset_to(qpos, qvel)` + `step` re-simulates a row
bit-for-bit; with mjx its float32 state. infos/action_log_probs is log pi(a|s) of the behaviour
policy (not recorded for medium-replay).

Randomness: a seed fixes env resets (key folded with the kind) and every action (key folded
with the step index), so a build is deterministic for (task, size, seed, backend, num_envs),
whatever chunk_steps (checked on CPU; on a GPU, MJX's scatter-adds may differ in the last bits
between runs unless XLA_FLAGS=--xla_gpu_deterministic_ops=true). With the mujoco backend the
behaviour policy runs on the CPU (`cache.policy_device`), so a machine's accelerator does not
change the rows. medium-replay is the same on every machine.
"""

from __future__ import annotations

import math
import os
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from upq_jax.data.d4rl import d4rl_filename, read_d4rl, write_d4rl
from upq_jax.data.generate.cache import (
    GENERATOR,
    KIND_LEVEL,
    RECIPE,
    expected_meta,
    medium_expert_sha,
    policy_device,
    read_metadata,
)
from upq_jax.data.generate.rollout import effective_num_envs, rollout
from upq_jax.data.policies import load_policy, load_replay_record, replay_record_path
from upq_jax.data.replay_record import resimulate
from upq_jax.envs import D4RL_SIZES, DEFAULT_BACKEND, dataset_size, make_env, parse_task
from upq_jax.version import __version__


def _kind_key(seed: int, kind: str) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), zlib.crc32(kind.encode()) & 0x7FFFFFFF)


def _device(platform: str) -> jax.Device:
    try:
        return jax.devices(platform)[0]
    except RuntimeError:  # e.g. JAX_PLATFORMS=cuda
        raise ValueError(f"dataset generation runs the behaviour policy on {platform!r}, which JAX does not have "
                         f"here (JAX_PLATFORMS={os.environ.get('JAX_PLATFORMS')!r}); allow it, e.g. "
                         f"JAX_PLATFORMS=cuda,cpu") from None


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
    if kind == "medium-replay":
        return _medium_replay(env_name, size, seed, policy_dir)
    size = int(size or dataset_size(env_name, kind))
    if size <= 0:
        raise ValueError(f"size must be positive, got {size}")
    num_envs = effective_num_envs(size, num_envs)
    level = KIND_LEVEL[kind]
    where = policy_device(backend)
    with jax.default_device(_device(where)):  # the policy, its sampling and the env state
        spec, params, pmeta = load_policy(env_name, level, policy_dir)
        env = make_env(env_name, backend)
        rows, timing = rollout(env, spec, params, size, num_envs, _kind_key(seed, kind), chunk_steps, progress,
                               f"{env_name}-{kind}")
    meta: dict[str, Any] = {
        "generator": GENERATOR,
        "generator_version": __version__,
        "recipe": RECIPE,
        "task": f"{env_name}-{kind}",
        "env_name": env_name,
        "kind": kind,
        "backend": backend,
        "seed": int(seed),
        "size": size,
        "num_envs": num_envs,
        "steps_per_env": math.ceil(size / num_envs) + env.max_episode_steps,
        "policy_level": level,
        "policy_file": os.path.basename(pmeta["path"])
        or f"(random init, seed {pmeta['init_seed']})",
        "policy_sha256": pmeta["sha256"],
        "policy_device": where,
        "policy_hidden": list(pmeta["hidden"]),
        "policy_env_steps": int(pmeta.get("env_steps", 0)),
        "policy_sampling": "stochastic",
        "algorithm": "random-init" if level == "random" else "SAC",
    }
    if "eval_return" in pmeta:
        meta["policy_eval_return"] = float(pmeta["eval_return"])
    if pmeta.get("stand_in"):
        meta["policy_stand_in"] = True  # random weights standing in for a trained policy
    meta["_timing"] = timing
    return rows, meta


def _medium_replay(env_name: str, size: int | None, seed: int, policy_dir) -> tuple[dict, dict[str, Any]]:
    """The behaviour run's replay buffer (its first `size` steps; default all), re-simulated from
    its record on the host with C MuJoCo: the same rows on every machine, whatever the backend."""
    record, sha = load_replay_record(env_name, policy_dir)
    t0 = time.perf_counter()
    rows = resimulate(record, size)
    seconds = time.perf_counter() - t0
    n = len(rows["rewards"])
    meta: dict[str, Any] = {
        "generator": GENERATOR, "generator_version": __version__, "recipe": RECIPE,
        "task": f"{env_name}-medium-replay",
        "env_name": env_name, "kind": "medium-replay", "backend": "mujoco", "seed": int(seed), "size": n,
        "num_envs": 1, "steps_per_env": n, "policy_level": "replay",
        "policy_file": replay_record_path(env_name, policy_dir).name, "policy_sha256": sha,
        "policy_env_steps": int(record.meta.get("env_steps", record.steps)), "policy_sampling": "stochastic",
        "algorithm": "SAC", "record_seed": int(record.meta.get("seed", 0)),
        "_timing": {"first_chunk_s": 0.0, "first_chunk_rows": 0, "collect_s": seconds, "collected_rows": n},
    }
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
        "recipe": RECIPE,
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
        "policy_device": m["policy_device"],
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


