"""Committed behaviour policies of the generated datasets, and their load/save helpers.

Files (one msgpack each, written by `upq_jax.checkpoint.save_params`: parameters + JSON meta)
live in ``upq_jax/assets/policies/``, or in ``$UPQ_JAX_POLICY_DIR`` when set, or in a folder passed
explicitly:

``<env>-medium.msgpack`` / ``<env>-expert.msgpack``
    A flax `Actor` param dict for ``AgentSpec(obs_dim, action_dim, hidden)``, stored as float16
    (loading returns float32). meta: env, level, hidden, obs_dim, action_dim, env_steps (SAC env
    steps trained), eval_return, dtype="float16", plus whatever the trainer adds.
``<env>-replay.npz``
    The medium-replay recipe: the replay record of the behaviour run that produced the medium
    policy (its float16 actions and episode starts; `upq_jax.data.replay_record`).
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

import jax
import numpy as np

from upq_jax.checkpoint import load_params, save_params, to_float16, to_float32
from upq_jax.data.replay_record import ReplayRecord, load_record
from upq_jax.envs import ENV_NAMES, env_dims, parse_task
from upq_jax.networks import AgentSpec

POLICY_DIR_ENV = "UPQ_JAX_POLICY_DIR"
LEVELS = ("random", "medium", "expert")
FILE_LEVELS = ("medium", "expert")
RANDOM_SEED = 0
RANDOM_HIDDEN = (256, 256)
STORED_DTYPE = "float16"


class PolicyNotFoundError(FileNotFoundError):
    """A behaviour-policy file is missing; the message names it and the command that makes it."""


def policy_dir(directory: str | os.PathLike | None = None) -> Path:
    """The policy folder: `directory`, else ``$UPQ_JAX_POLICY_DIR``, else this package folder."""
    if directory is not None:
        return Path(directory)
    env = os.environ.get(POLICY_DIR_ENV)
    return Path(env) if env else Path(__file__).parents[1] / "assets" / "policies"


def _level(level: str) -> str:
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
    h = hashlib.sha256()
    for x in jax.tree.leaves(params):
        h.update(np.ascontiguousarray(np.asarray(x, np.float32)).tobytes())
    return h.hexdigest()



def _check_shapes(spec, params, leading: tuple[int, ...], where: str) -> None:
    """params must have exactly the structure and shapes of spec.init_actor (after `leading`)."""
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


def save_policy(
    directory: str | os.PathLike | None,
    env: str,
    level: str,
    spec,
    params,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write ``<directory>/<env>-<level>.msgpack`` atomically (params cast to float16).

    spec: the `AgentSpec` of the actor; params: its param dict. meta must hold env_steps and
    eval_return; env, level, hidden, obs_dim, action_dim and dtype are filled in (other keys are
    kept). Returns the path.
    """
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
    params = to_float32(params)
    _check_shapes(spec, params, (), where)
    for key in ("env_steps", "eval_return"):
        if key not in meta:
            raise ValueError(f"{where}: {level} meta needs {key!r}")
    half = to_float16(params, where)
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
    params = to_float32(params)
    _check_shapes(spec, params, (), where)
    return spec, params, {**meta, "path": where, "sha256": file_sha256(path)}


def replay_record_path(env: str, directory: str | os.PathLike | None = None) -> Path:
    """``<policy folder>/<env>-replay.npz``, the medium-replay recipe's record."""
    return policy_dir(directory) / f"{_env_name(env)}-replay.npz"


def load_replay_record(env: str, directory: str | os.PathLike | None = None) -> tuple[ReplayRecord, str]:
    """(the environment's replay record, its file's sha256); a missing file raises
    `PolicyNotFoundError` with a one-line fix."""
    path = replay_record_path(env, directory)
    if not path.is_file():
        raise PolicyNotFoundError(
            f"{path}: no replay record for {_env_name(env)}; make it with"
            f" `python experiments/train_behaviour.py --env {_env_name(env)}`"
            f" (or point ${POLICY_DIR_ENV} at a folder holding {path.name})"
        )
    return load_record(path), file_sha256(path)


def available_policies(directory: str | os.PathLike | None = None) -> dict[str, list[str]]:
    """{env: [levels with a file]} in the policy folder (random is always available; "replay"
    where the replay record exists)."""
    folder = policy_dir(directory)
    return {
        e: ["random"] + [lv for lv in FILE_LEVELS if (folder / f"{e}-{lv}.msgpack").is_file()]
        + ["replay"] * replay_record_path(e, folder).is_file()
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
    "load_replay_record",
    "policy_dir",
    "policy_filename",
    "policy_path",
    "random_policy",
    "replay_record_path",
    "save_policy",
]
