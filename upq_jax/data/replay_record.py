"""The record of a behaviour run's replay buffer, from which its medium-replay dataset is made.

D4RL's medium-replay is the whole replay buffer of the SAC run that produced the medium policy,
up to the step at which that policy was taken. The buffer itself is too large to ship, but a
C MuJoCo run is a deterministic function of its actions and of each episode's start state, so
the record keeps just those: the actions (float16, which the run applied exactly: see
`LoopConfig.quantize_actions`), the step at which each episode began and its start state
(float32 qpos / qvel, as `Env.qpos_qvel` gave it). `resimulate` plays them back on the host and
returns the buffer bit for bit (observations, rewards, terminals, time-outs and the exact float64
states), which the record's sha256 of the run's own observations and rewards confirms.

File: ``<env>-replay.npz`` (numpy's compressed archive) with arrays actions [T, A] float16,
starts [E] int32, start_qpos [E, nq] float32, start_qvel [E, nv] float32, and ``meta``, a JSON
string (env, max_episode_steps, buffer_sha256, and what the behaviour run adds).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from upq_jax.checkpoint import write_atomic
from upq_jax.envs import env_dims, parse_task
from upq_jax.envs.mujoco_backend import MujocoBackend


@dataclasses.dataclass(frozen=True)
class ReplayRecord:
    """One behaviour run's buffer, as actions and episode starts (see the module docstring)."""

    env_name: str
    actions: np.ndarray
    starts: np.ndarray
    start_qpos: np.ndarray
    start_qvel: np.ndarray
    meta: dict[str, Any]

    @property
    def steps(self) -> int:
        return int(len(self.actions))

    @property
    def max_episode_steps(self) -> int:
        return int(self.meta.get("max_episode_steps", 1000))


def buffer_sha256(observations: np.ndarray, rewards: np.ndarray) -> str:
    """sha256 of a buffer's float32 observations and rewards (what `resimulate` must reproduce)."""
    h = hashlib.sha256()
    for x in (observations, rewards):
        h.update(np.ascontiguousarray(np.asarray(x, np.float32)).tobytes())
    return h.hexdigest()


def from_stream(env_name: str, actions, obs, rewards, terminated, truncated, qpos, qvel,
                meta: dict[str, Any] | None = None, max_episode_steps: int = 1000) -> ReplayRecord:
    """The record of one env's stream of T steps (a run's replay buffer in order): actions [T, A]
    (float16-exact), obs [T, O], rewards, terminated, truncated [T] (truncated: the time limit or a
    cut before fresh episodes) and the env state before each step, qpos [T, nq] / qvel [T, nv]."""
    actions = np.asarray(actions, np.float32)
    if not np.array_equal(actions.astype(np.float16).astype(np.float32), actions):
        raise ValueError("actions are not float16-exact: record a run with LoopConfig(quantize_actions=True)")
    ends = np.flatnonzero(np.asarray(terminated) | np.asarray(truncated))
    starts = np.concatenate([[0], ends + 1]).astype(np.int32)
    starts = starts[starts < len(actions)]
    meta = {**(meta or {}), "env": parse_task(env_name)[0], "max_episode_steps": int(max_episode_steps),
            "buffer_sha256": buffer_sha256(obs, rewards)}
    return ReplayRecord(parse_task(env_name)[0], actions.astype(np.float16), starts,
                        np.asarray(qpos, np.float32)[starts], np.asarray(qvel, np.float32)[starts], meta)


def save_record(path: str | os.PathLike, record: ReplayRecord) -> Path:
    """Write the record atomically as a compressed .npz."""
    buf = io.BytesIO()
    np.savez_compressed(buf, actions=record.actions.astype(np.float16), starts=record.starts.astype(np.int32),
                        start_qpos=record.start_qpos.astype(np.float32),
                        start_qvel=record.start_qvel.astype(np.float32), meta=np.asarray(json.dumps(record.meta)))
    return write_atomic(path, buf.getvalue())


def load_record(path: str | os.PathLike) -> ReplayRecord:
    """Read a record; a missing or malformed file raises a one-line FileNotFoundError / ValueError."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("actions", "starts", "start_qpos", "start_qvel", "meta")}
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such replay record") from None
    except (KeyError, ValueError, OSError) as e:
        raise ValueError(f"{path}: not a replay record ({type(e).__name__}: {e})") from None
    meta = json.loads(str(arrays["meta"]))
    env_name = parse_task(meta.get("env", ""))[0]
    obs_dim, action_dim = env_dims(env_name)
    e = len(arrays["starts"])
    if arrays["actions"].ndim != 2 or arrays["actions"].shape[1] != action_dim or \
            arrays["start_qpos"].shape[0] != e or arrays["start_qvel"].shape[0] != e:
        raise ValueError(f"{path}: replay record arrays have inconsistent shapes")
    return ReplayRecord(env_name, arrays["actions"], arrays["starts"], arrays["start_qpos"], arrays["start_qvel"],
                        meta)


def resimulate(record: ReplayRecord, size: int | None = None) -> dict[str, np.ndarray]:
    """The first `size` steps (default: all) of the recorded buffer as D4RL raw rows, re-simulated
    on the host with C MuJoCo; the whole buffer is checked against the record's sha256."""
    size = record.steps if size is None else int(size)
    if not 0 < size <= record.steps:
        raise ValueError(f"{record.env_name} replay record holds {record.steps} steps; asked for {size}")
    keep = record.starts < size
    backend = MujocoBackend(record.env_name, nthread=1)
    rows = backend.replay(record.actions[:size].astype(np.float32), record.starts[keep], record.start_qpos[keep],
                          record.start_qvel[keep], record.max_episode_steps)
    if size == record.steps and buffer_sha256(rows["observations"], rows["rewards"]) != record.meta["buffer_sha256"]:
        raise ValueError(f"{record.env_name}: the re-simulated buffer differs from the recorded run "
                         "(another MuJoCo build?); its sha256 does not match the record's")
    return rows
