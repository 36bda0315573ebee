"""D4RL-style dataset generation from the committed behaviour policies (no training here).

Recipe (D4RL's, with the policies of `upq_jax.policies`), every policy sampled stochastically:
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
import shutil
import tempfile
import time
import types
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import h5py
import jax
import jax.numpy as jnp
import numpy as np

GENERATOR = "upq_jax"
D4RL_SIZES = {"random": 1_000_000, "medium": 1_000_000, "expert": 1_000_000}
REPLAY_SIZES = {"halfcheetah": 202_000, "hopper": 402_000, "walker2d": 302_000}
KIND_LEVEL = {"random": "random", "medium": "medium", "expert": "expert", "medium-replay": "replay"}
MAX_ENVS = 1000
DEFAULT_CHUNK = 50


def default_size(env_name: str, kind: str) -> int:
    """D4RL's transition count: 1M (random/medium/expert), medium-replay per env (202k / 402k /
    302k), medium-expert 2M."""
    if kind == "medium-expert":
        return D4RL_SIZES["medium"] + D4RL_SIZES["expert"]
    if kind == "medium-replay":
        return REPLAY_SIZES[env_name]
    return D4RL_SIZES[kind]


def default_num_envs(size: int) -> int:
    """min(1000, size // 1000), at least 1: 1000 streams of 1000 steps for a 1M dataset."""
    return max(1, min(MAX_ENVS, size // 1000))


def effective_num_envs(size: int, num_envs: int | None = None) -> int:
    """The streams actually run: E = num_envs (None: default) gives T = ceil(size / E) steps per
    stream, then ceil(size / T) streams suffice (no stream is wholly cut away)."""
    e = max(1, min(int(num_envs or default_num_envs(size)), size))
    return math.ceil(size / math.ceil(size / e))


def replay_boundaries(snapshot_steps: Sequence[int], final_steps: int, size: int) -> np.ndarray:
    """Flat positions [K + 1] where snapshot k's rows start (the last entry is `size`):
    round(s_k / final_steps * size), so snapshot k gets its (s_{k+1} - s_k) share."""
    s = np.asarray(list(snapshot_steps) + [final_steps], np.float64)
    b = np.rint(s / float(final_steps) * size).astype(np.int64)
    b[0], b[-1] = 0, size
    return b


# ----------------------------------------------------------------------------- collection
_FNS: dict[tuple, Callable] = {}


def _exact_state(env) -> bool:
    """The mujoco backend exposes its exact float64 state (`qpos_qvel_f64` on the host)."""
    return env.backend == "mujoco" and hasattr(env.impl, "qpos_qvel_f64")


def _chunk_fn(env, spec, num_envs: int, chunk: int, per_env: bool) -> Callable:
    """jit((state, params [K, ...], act_key, t0, idx [chunk, E]) -> (state, rows [chunk, E, ...])).

    per_env: actions from snapshot idx[t, e] per env (params gathered per step); otherwise
    params[0] for every env.
    """
    cache_key = (env, spec, num_envs, chunk, per_env)
    if cache_key in _FNS:
        return _FNS[cache_key]
    from upq_jax.distributions import tanh_gaussian_sample

    exact = _exact_state(env)

    def body(carry, xs):
        state, params, act_key = carry
        t, idx = xs
        if exact:  # the C MuJoCo state bits; float64 qpos/qvel are read from them on the host
            before = {"_state_rows": state.physics.rows}
        else:
            qpos, qvel = env.qpos_qvel(state)
            before = {"infos/qpos": qpos, "infos/qvel": qvel}
        if per_env:
            p = jax.tree.map(lambda x: x[idx], params)
            mu, log_std = jax.vmap(spec.actor_apply)(p, state.obs)
        else:
            mu, log_std = spec.actor_apply(jax.tree.map(lambda x: x[0], params), state.obs)
        key = jax.random.fold_in(act_key, t)
        action, log_prob = tanh_gaussian_sample(key, mu, jnp.exp(log_std))
        new_state, tr = env.step(state, action)
        rows = {
            "observations": tr.obs,
            "actions": tr.action,
            "next_observations": tr.next_obs,
            "rewards": tr.reward,
            "terminals": tr.terminated,
            "truncated": tr.truncated,
            "infos/action_log_probs": log_prob,
            **before,
        }
        return (new_state, params, act_key), rows

    def run(state, params, act_key, t0, idx):
        ts = t0 + jnp.arange(chunk, dtype=jnp.int32)
        (state, _, _), rows = jax.lax.scan(body, (state, params, act_key), (ts, idx))
        return state, rows

    fn = jax.jit(run)
    _FNS[cache_key] = fn
    return fn


def _reset_fn(env, num_envs: int) -> Callable:
    cache_key = ("reset", env, num_envs)
    if cache_key not in _FNS:
        _FNS[cache_key] = jax.jit(lambda key: env.reset(key, num_envs))
    return _FNS[cache_key]


def _rollout(
    env,
    spec,
    params,
    boundaries: np.ndarray | None,
    size: int,
    num_envs: int,
    key: jax.Array,
    chunk_steps: int | None,
    progress: bool,
    desc: str,
) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Collect `size` rows (D4RL raw layout, env-major, cut) with params [K, ...].

    boundaries: None (K = 1) or replay_boundaries(...) over the flat stream.
    """
    from tqdm.auto import tqdm

    e = num_envs
    t_len = math.ceil(size / e)
    chunk = int(chunk_steps or DEFAULT_CHUNK)
    n_chunks = math.ceil(t_len / chunk)
    chunk = math.ceil(t_len / n_chunks)  # balanced: fewer than n_chunks wasted steps per env
    per_env = boundaries is not None and len(boundaries) > 2
    fn = _chunk_fn(env, spec, e, chunk, per_env)
    reset_key, act_key = jax.random.split(key)
    state = _reset_fn(env, e)(reset_key)
    params = jax.tree.map(jnp.asarray, params)
    if boundaries is None:
        params = jax.tree.map(lambda x: x[None], params)

    o, a, nq, nv = env.obs_dim, env.action_dim, env.nq, env.nv
    layout = {
        "observations": ((o,), np.float32),
        "actions": ((a,), np.float32),
        "next_observations": ((o,), np.float32),
        "rewards": ((), np.float32),
        "terminals": ((), np.bool_),
        "truncated": ((), np.bool_),
        "infos/action_log_probs": ((), np.float32),
        "infos/qpos": ((nq,), np.float64),
        "infos/qvel": ((nv,), np.float64),
    }
    buf = {k: np.empty((e, t_len) + shape, dt) for k, (shape, dt) in layout.items()}
    stream_start = (np.arange(e, dtype=np.int64) * t_len)[None, :]

    def snapshot_index(t0: int) -> np.ndarray:
        if not per_env:
            return np.zeros((chunk, e), np.int32)
        g = stream_start + np.arange(t0, t0 + chunk, dtype=np.int64)[:, None]
        k = np.searchsorted(boundaries, g, side="right") - 1
        return np.clip(k, 0, len(boundaries) - 2).astype(np.int32)

    timing = {"first_chunk_s": 0.0, "first_chunk_rows": 0}
    t_start = time.perf_counter()
    bar = tqdm(total=e * t_len, desc=desc, unit="step", unit_scale=True, disable=not progress,
               smoothing=0.1)

    def store(t0: int, rows) -> None:
        rows = jax.device_get(rows)
        if "_state_rows" in rows:
            qpos, qvel = env.impl.qpos_qvel_f64(types.SimpleNamespace(rows=rows.pop("_state_rows")))
            rows["infos/qpos"], rows["infos/qvel"] = qpos, qvel
        n = min(chunk, t_len - t0)
        for k, v in rows.items():
            buf[k][:, t0 : t0 + n] = np.swapaxes(np.asarray(v)[:n], 0, 1)
        if not timing["first_chunk_rows"]:
            timing["first_chunk_s"] = time.perf_counter() - t_start
            timing["first_chunk_rows"] = e * n
        bar.update(e * n)

    try:
        pending = None
        for c in range(n_chunks):
            t0 = c * chunk
            state, rows = fn(state, params, act_key, jnp.int32(t0), jnp.asarray(snapshot_index(t0)))
            if pending is not None:
                store(*pending)
            pending = (t0, rows)
            if c == 0:  # the first call (compilation included) is timed on its own
                store(*pending)
                pending = None
        if pending is not None:
            store(*pending)
    finally:
        bar.close()
    timing["collect_s"] = time.perf_counter() - t_start
    timing["collected_rows"] = e * t_len

    flat = {k: v.reshape((e * t_len,) + v.shape[2:])[:size] for k, v in buf.items()}
    terminals = flat["terminals"]
    timeouts = flat.pop("truncated").copy()
    ends = np.minimum(np.arange(1, e + 1, dtype=np.int64) * t_len, size) - 1
    ends = np.unique(ends[ends >= 0])  # last row of every (cut) stream
    timeouts[ends] |= ~terminals[ends]
    flat["timeouts"] = timeouts
    if per_env:
        g = np.arange(size, dtype=np.int64)
        snapshot = np.searchsorted(boundaries, g, side="right") - 1
        flat["infos/policy_index"] = snapshot.astype(np.int32)
    return flat, timing


def _kind_key(seed: int, kind: str) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), zlib.crc32(kind.encode()) & 0x7FFFFFFF)


def generate_arrays(
    env_name: str,
    kind: str,
    size: int | None = None,
    backend: str = "mjx",
    seed: int = 0,
    num_envs: int | None = None,
    policy_dir: str | os.PathLike | None = None,
    chunk_steps: int | None = None,
    progress: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Rows (flat "infos/..." keys) and metadata of one random / medium / expert /
    medium-replay dataset, in memory."""
    from upq_jax import __version__
    from upq_jax.envs import make_env
    from upq_jax.policies import load_policy

    if kind not in KIND_LEVEL:
        raise ValueError(f"generate_arrays makes {', '.join(KIND_LEVEL)}; got {kind!r}")
    size = int(size or default_size(env_name, kind))
    if size <= 0:
        raise ValueError(f"size must be positive, got {size}")
    num_envs = effective_num_envs(size, num_envs)
    level = KIND_LEVEL[kind]
    spec, params, pmeta = load_policy(env_name, level, policy_dir)
    env = make_env(env_name, backend)
    boundaries = None
    if level == "replay":
        boundaries = replay_boundaries(pmeta["snapshot_steps"], pmeta["final_steps"], size)
    rows, timing = _rollout(env, spec, params, boundaries, size, num_envs, _kind_key(seed, kind),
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


# ----------------------------------------------------------------------------- files
def _read_metadata(path: Path) -> dict[str, Any]:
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


def _expected_meta(env_name, kind, size, backend, seed, num_envs, policy_dir) -> dict[str, Any]:
    from upq_jax.policies import load_policy

    size = int(size or default_size(env_name, kind))
    _, _, pmeta = load_policy(env_name, KIND_LEVEL[kind], policy_dir)
    return {
        "generator": GENERATOR,
        "env_name": env_name,
        "kind": kind,
        "size": size,
        "seed": int(seed),
        "backend": backend,
        "num_envs": effective_num_envs(size, num_envs),
        "policy_sha256": pmeta["sha256"],
    }


def _medium_expert_sha(medium: dict, expert: dict) -> str:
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
    from upq_jax.envs import parse_task
    from upq_jax.policies import PolicyNotFoundError

    env_name, kind = parse_task(task)
    have = _read_metadata(Path(path))
    if have.get("generator") != GENERATOR:
        return None
    try:
        if kind == "medium-expert":
            half = size or D4RL_SIZES["medium"]
            m, x = (_expected_meta(env_name, k, half, backend, seed, num_envs, policy_dir)
                    for k in ("medium", "expert"))
            want = {"env_name": env_name, "kind": kind, "size": 2 * int(half), "seed": int(seed),
                    "backend": backend, "policy_sha256": _medium_expert_sha(m, x)}
        else:
            want = _expected_meta(env_name, kind, size, backend, seed, num_envs, policy_dir)
    except PolicyNotFoundError:
        return None
    diff = [f"{k} {have.get(k)!r}, expected {v!r}" for k, v in want.items() if have.get(k) != v]
    return "; ".join(diff) or None


def _write(path: Path, rows: dict, meta: dict) -> Path:
    from upq_jax.data import write_d4rl

    return write_d4rl(path, rows, {k: v for k, v in meta.items() if not k.startswith("_")})


def _medium_expert(env_name, path: Path, size, backend, seed, num_envs, policy_dir, chunk_steps,
                   progress, log) -> tuple[dict, dict]:
    """medium rows followed by expert rows; each part is reused from (or written to) its D4RL
    file next to `path` when that file was made with the same settings."""
    from upq_jax import __version__
    from upq_jax.data import d4rl_filename, read_d4rl

    parts, metas, timing = [], [], {}
    for kind in ("medium", "expert"):
        want = _expected_meta(env_name, kind, size, backend, seed, num_envs, policy_dir)
        sub = path.parent / d4rl_filename(env_name, kind)
        have = _read_metadata(sub) if sub.is_file() else None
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
        "policy_sha256": _medium_expert_sha(m, x),
        "policy_sampling": "stochastic",
        "algorithm": "SAC",
        "_timing": timing,
    }
    return rows, meta


def build_dataset(
    task: str,
    path: str | os.PathLike,
    size: int | None = None,
    backend: str = "mjx",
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
    policy_dir: the behaviour-policy folder (None: `upq_jax.policies.policy_dir()`).
    Returns {"path", "task", "transitions", "seconds"} plus the collection timing
    ("first_chunk_s", "first_chunk_rows", "collect_s", "collected_rows"; empty when every part
    was reused).
    """
    from upq_jax.envs import parse_task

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


def describe(path: str | os.PathLike) -> dict[str, Any]:
    """Statistics of a D4RL-layout file: transitions, episodes, returns and normalised scores."""
    from upq_jax.data import episode_returns, read_d4rl, return_stats
    from upq_jax.envs import parse_task

    rows, meta = read_d4rl(path, infos=False)
    env_name, kind = meta.get("env_name"), meta.get("kind")
    if not env_name:
        try:
            env_name, kind = parse_task(Path(path).name.removesuffix(".hdf5"))
        except ValueError:
            env_name = None
    stats = return_stats(env_name, rows)
    returns = episode_returns(rows["rewards"], rows["terminals"], rows["timeouts"])
    out: dict[str, Any] = {
        "path": os.fspath(path),
        "env_name": env_name,
        "kind": kind,
        "transitions": int(len(rows["rewards"])),
        "episodes": stats.pop("n_episodes"),
        "terminals": int(rows["terminals"].sum()),
        "timeouts": int(rows["timeouts"].sum()),
        **stats,
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
    }
    out["metadata"] = {k: v for k, v in meta.items() if isinstance(v, str | int | float | bool)}
    return out


# ----------------------------------------------------------------------------- benchmark
def _stand_in(env_name: str, level: str, folder: Path) -> None:
    """A policy file of the real architecture with random weights (timings don't depend on them)."""
    from upq_jax import pytree
    from upq_jax.networks import AgentSpec
    from upq_jax.policies import RANDOM_HIDDEN, save_policy

    env_spec = _dims(env_name)
    spec = AgentSpec(*env_spec, RANDOM_HIDDEN)
    if level == "replay":
        k = 10
        params = pytree.stack([spec.init_actor(jax.random.key(100 + i)) for i in range(k)])
        meta = {"snapshot_steps": [i * 10_000 for i in range(k)], "final_steps": k * 10_000,
                "stand_in": True}
    else:
        params = spec.init_actor(jax.random.key(1 if level == "medium" else 2))
        meta = {"env_steps": 0, "eval_return": 0.0, "stand_in": True}
    save_policy(folder, env_name, level, spec, params, meta)


def _dims(env_name: str) -> tuple[int, int]:
    from upq_jax.envs import make_env

    env = make_env(env_name, "mujoco")
    return env.obs_dim, env.action_dim


def bench_generate(
    kinds: Sequence[str] = ("random", "medium", "medium-replay", "expert"),
    env_names: Sequence[str] = ("hopper",),
    size: int = 100_000,
    backend: str = "mjx",
    seed: int = 0,
    num_envs: int | None = None,
    policy_dir: str | os.PathLike | None = None,
    chunk_steps: int | None = None,
) -> list[dict]:
    """Wall time of `build_dataset` per (env, kind), including compilation (first_chunk_s holds
    most of it) and the HDF5 write, in a temporary folder. Missing policy files are replaced by
    random-weight stand-ins of the same architecture (row key "stand_in")."""
    from upq_jax.bench import device_info
    from upq_jax.data import d4rl_filename
    from upq_jax.policies import FILE_LEVELS, policy_path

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
        for env_name in env_names:
            for kind in kinds:
                out = Path(tmp) / kind / d4rl_filename(env_name, kind)
                st = build_dataset(f"{env_name}-{kind}", out, size=size, backend=backend, seed=seed,
                                   progress=False, log=lambda *_: None, num_envs=num_envs,
                                   policy_dir=pol, chunk_steps=chunk_steps)
                n, wall = st["transitions"], st["seconds"]
                levels = {"medium-expert": ("medium", "expert")}.get(kind, (KIND_LEVEL.get(kind),))
                rest_s = st.get("collect_s", 0.0) - st.get("first_chunk_s", 0.0)
                rest_rows = st.get("collected_rows", 0) - st.get("first_chunk_rows", 0)
                e = effective_num_envs(size, num_envs)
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


__all__ = [
    "D4RL_SIZES",
    "REPLAY_SIZES",
    "bench_generate",
    "build_dataset",
    "default_num_envs",
    "default_size",
    "describe",
    "effective_num_envs",
    "generate_arrays",
    "replay_boundaries",
]
