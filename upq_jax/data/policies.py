"""Committed behaviour policies of the generated datasets, and their load/save helpers.

Files (one msgpack each, written by `upq_jax.checkpoint.save_params`: parameters + JSON meta)
live in ``upq_jax/assets/policies/``, or in ``$UPQ_JAX_POLICY_DIR`` when set, or in a folder passed
explicitly:

``<env>-medium.msgpack`` / ``<env>-expert.msgpack``
    A flax `Actor` param dict for ``AgentSpec(obs_dim, action_dim, hidden)``, stored as float16
    (loading returns float32). meta: env, level, hidden, obs_dim, action_dim, env_steps (SAC env
    steps trained), eval_return, dtype="float16", plus whatever the trainer adds.
``<env>-replay.msgpack``
    The medium-replay recipe: K actor snapshots of the run that produced the medium policy,
    stacked on a leading axis ``[K, ...]`` (float16). meta as above plus snapshot_steps
    ``[s_0=0, s_1, ..., s_{K-1}]`` (env steps at which each snapshot was taken, increasing) and
    final_steps (env steps at the medium point, >= s_{K-1}). Snapshot k generated the
    (s_{k+1} - s_k) transitions after it (the last one final_steps - s_{K-1}); generation scales
    these counts to the D4RL size (see `upq_jax.data.generate`).
random
    No file: ``AgentSpec(obs_dim, action_dim, RANDOM_HIDDEN).init_actor(key(RANDOM_SEED))``
    with hidden (256, 256) and seed 0; its "sha256" is `params_sha256` of those parameters.

Make the files with ``python experiments/train_behaviour.py --env <env>`` (SAC, on a GPU).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from upq_jax.checkpoint import load_params, save_params
from upq_jax.envs import ENV_NAMES, env_dims, parse_task
from upq_jax.networks import AgentSpec

POLICY_DIR_ENV = "UPQ_JAX_POLICY_DIR"
LEVELS = ("random", "medium", "expert", "replay")
FILE_LEVELS = ("medium", "expert", "replay")
RANDOM_SEED = 0
RANDOM_HIDDEN = (256, 256)
STORED_DTYPE = "float16"
_ALIASES = {"medium-replay": "replay", "medium_replay": "replay"}


class PolicyNotFoundError(FileNotFoundError):
    """A behaviour-policy file is missing; the message names it and the command that makes it."""


def policy_dir(directory: str | os.PathLike | None = None) -> Path:
    """The policy folder: `directory`, else ``$UPQ_JAX_POLICY_DIR``, else this package folder."""
    if directory is not None:
        return Path(directory)
    env = os.environ.get(POLICY_DIR_ENV)
    return Path(env) if env else Path(__file__).parents[1] / "assets" / "policies"


def _level(level: str) -> str:
    level = _ALIASES.get(level, level)
    if level not in LEVELS:
        raise ValueError(f"unknown policy level {level!r}; valid: {', '.join(LEVELS)}")
    return level


def _env_name(env: str) -> str:
    return parse_task(env)[0]


def policy_filename(env: str, level: str) -> str:
    """("hopper", "medium") -> "hopper-medium.msgpack"."""
    level = _level(level)
    if level == "random":
        raise ValueError("the random policy has no file (it is initialised from RANDOM_SEED)")
    return f"{_env_name(env)}-{level}.msgpack"


def policy_path(env: str, level: str, directory: str | os.PathLike | None = None) -> Path:
    return policy_dir(directory) / policy_filename(env, level)


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def params_sha256(params) -> str:
    """sha256 of a param tree's float32 bytes in tree order (identifies file-less policies)."""
    import jax

    h = hashlib.sha256()
    for x in jax.tree.leaves(params):
        h.update(np.ascontiguousarray(np.asarray(x, np.float32)).tobytes())
    return h.hexdigest()



def _check_shapes(spec, params, leading: tuple[int, ...], where: str) -> None:
    """params must have exactly the structure and shapes of spec.init_actor (after `leading`)."""
    import jax

    want = jax.eval_shape(spec.init_actor, jax.random.key(0))
    want_leaves, want_def = jax.tree.flatten(want)
    have_leaves, have_def = jax.tree.flatten(params)
    if want_def != have_def:
        raise ValueError(f"{where}: parameter tree does not match Actor(hidden={spec.hidden})")
    for w, h in zip(want_leaves, have_leaves, strict=True):
        if tuple(np.shape(h)) != leading + tuple(w.shape):
            dims = (spec.obs_dim, spec.action_dim, spec.hidden)
            raise ValueError(
                f"{where}: parameter shape {tuple(np.shape(h))} but AgentSpec{dims}"
                f" needs {leading + tuple(w.shape)}"
            )


def _check_schedule(snapshot_steps, final_steps, k: int, where: str) -> None:
    s = [int(x) for x in snapshot_steps]
    if len(s) != k:
        raise ValueError(f"{where}: {len(s)} snapshot_steps for {k} stacked snapshots")
    if not s or s[0] != 0 or any(b <= a for a, b in zip(s, s[1:], strict=False)):
        raise ValueError(f"{where}: snapshot_steps must start at 0 and increase, got {s}")
    if int(final_steps) < s[-1] or int(final_steps) <= 0:
        raise ValueError(f"{where}: final_steps={final_steps} must be > 0 and >= {s[-1]}")


def save_policy(
    directory: str | os.PathLike | None,
    env: str,
    level: str,
    spec,
    params,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write ``<directory>/<env>-<level>.msgpack`` atomically (params cast to float16).

    spec: the `AgentSpec` of the actor; params: its param dict (level "replay": K snapshots
    stacked on axis 0). meta must hold env_steps and eval_return (medium/expert) or
    snapshot_steps and final_steps (replay); env, level, hidden, obs_dim, action_dim and dtype
    are filled in (other keys are kept). Returns the path.
    """
    import jax

    level, env_name = _level(level), _env_name(env)
    path = policy_path(env_name, level, policy_dir(directory))
    where = os.fspath(path)
    obs_dim, action_dim = env_dims(env_name)
    if (spec.obs_dim, spec.action_dim) != (obs_dim, action_dim):
        raise ValueError(
            f"{where}: AgentSpec dims {(spec.obs_dim, spec.action_dim)} but {env_name} has"
            f" {(obs_dim, action_dim)}"
        )
    meta = dict(meta or {})
    params = jax.tree.map(lambda x: np.asarray(x, np.float32), params)
    if level == "replay":
        k = int(np.shape(jax.tree.leaves(params)[0])[0])
        _check_shapes(spec, params, (k,), where)
        for key in ("snapshot_steps", "final_steps"):
            if key not in meta:
                raise ValueError(f"{where}: replay meta needs {key!r}")
        _check_schedule(meta["snapshot_steps"], meta["final_steps"], k, where)
        meta["snapshot_steps"] = [int(x) for x in meta["snapshot_steps"]]
        meta["final_steps"] = int(meta["final_steps"])
        meta.setdefault("env_steps", meta["final_steps"])
        meta["num_snapshots"] = k
    else:
        _check_shapes(spec, params, (), where)
        for key in ("env_steps", "eval_return"):
            if key not in meta:
                raise ValueError(f"{where}: {level} meta needs {key!r}")
    half = jax.tree.map(lambda x: x.astype(np.float16), params)
    if not all(np.isfinite(x).all() for x in jax.tree.leaves(half)):
        raise ValueError(f"{where}: parameters overflow float16")
    meta.update(
        env=env_name,
        level=level,
        hidden=list(spec.hidden),
        obs_dim=int(spec.obs_dim),
        action_dim=int(spec.action_dim),
        dtype=STORED_DTYPE,
    )
    return save_params(path, half, meta)


def random_policy(env: str):
    """(AgentSpec, float32 params, meta) of the random-level policy (no file)."""
    import jax

    env_name = _env_name(env)
    spec = AgentSpec(*env_dims(env_name), RANDOM_HIDDEN)
    params = jax.tree.map(np.asarray, spec.init_actor(jax.random.key(RANDOM_SEED)))
    meta = {
        "env": env_name,
        "level": "random",
        "hidden": list(RANDOM_HIDDEN),
        "obs_dim": spec.obs_dim,
        "action_dim": spec.action_dim,
        "env_steps": 0,
        "init_seed": RANDOM_SEED,
        "dtype": "float32",
    }
    return spec, params, meta


def load_policy(env: str, level: str, directory: str | os.PathLike | None = None):
    """-> (AgentSpec, params (float32 numpy), meta). meta also gets "path" ("" for random) and
    "sha256" (of the file; of the parameters for random). A missing file raises
    `PolicyNotFoundError` with a one-line fix."""
    import jax

    level, env_name = _level(level), _env_name(env)
    if level == "random":
        spec, params, meta = random_policy(env_name)
        return spec, params, {**meta, "path": "", "sha256": params_sha256(params)}
    path = policy_path(env_name, level, directory)
    if not path.is_file():
        raise PolicyNotFoundError(
            f"{path}: no {level} behaviour policy for {env_name}; make it with"
            f" `python experiments/train_behaviour.py --env {env_name}`"
            f" (or point ${POLICY_DIR_ENV} at a folder holding {path.name})"
        )
    params, meta = load_params(path)
    where = os.fspath(path)
    if meta.get("env") != env_name or meta.get("level") != level:
        raise ValueError(f"{where}: meta says env={meta.get('env')!r} level={meta.get('level')!r}")
    try:
        spec = AgentSpec(int(meta["obs_dim"]), int(meta["action_dim"]), tuple(meta["hidden"]))
    except KeyError as e:
        raise ValueError(f"{where}: meta lacks {e.args[0]!r}") from None
    if (spec.obs_dim, spec.action_dim) != env_dims(env_name):
        raise ValueError(f"{where}: dims {(spec.obs_dim, spec.action_dim)} do not match {env_name}")
    params = jax.tree.map(lambda x: np.asarray(x, np.float32), params)
    if level == "replay":
        k = int(np.shape(jax.tree.leaves(params)[0])[0])
        _check_shapes(spec, params, (k,), where)
        _check_schedule(meta.get("snapshot_steps", []), meta.get("final_steps", 0), k, where)
    else:
        _check_shapes(spec, params, (), where)
    return spec, params, {**meta, "path": where, "sha256": file_sha256(path)}


def available_policies(directory: str | os.PathLike | None = None) -> dict[str, list[str]]:
    """{env: [levels with a file]} in the policy folder (random is always available)."""
    folder = policy_dir(directory)
    return {
        e: ["random"] + [lv for lv in FILE_LEVELS if (folder / f"{e}-{lv}.msgpack").is_file()]
        for e in ENV_NAMES
    }


__all__ = [
    "FILE_LEVELS",
    "LEVELS",
    "POLICY_DIR_ENV",
    "RANDOM_HIDDEN",
    "RANDOM_SEED",
    "PolicyNotFoundError",
    "available_policies",
    "file_sha256",
    "params_sha256",
    "load_policy",
    "policy_dir",
    "policy_filename",
    "policy_path",
    "random_policy",
    "save_policy",
]
