"""Read a locally stored Minari dataset into D4RL raw rows.

A task's Minari datasets (ids like mujoco/walker2d/medium-v0) are read through minari (optional:
the `minari` extra); any Minari dataset given by its folder, its ``main_data.hdf5`` or its id
(`read_minari_path`) is read directly from its HDF5 file, which needs no minari (its other
storage formats do).

Minari's mujoco datasets were recorded with gymnasium's v5 environments, not the gym v3 ones of
D4RL; only medium and expert exist, and medium-expert is built from the two as D4RL built it.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from upq_jax.data.d4rl import check_arrays
from upq_jax.data.dataset import DatasetError

INSTALL_HINT = 'Minari is not installed: pip install "upq_jax[minari]" (from a checkout: pip install -e ".[minari]")'
V5_NOTE = "Minari mujoco datasets were recorded with gymnasium v5 envs (D4RL used gym v3)"
# Our dataset kind -> the Minari dataset names concatenated to make it.
MINARI_NAMES = {
    "medium": ("medium-v0",),
    "expert": ("expert-v0",),
    "medium-expert": ("medium-v0", "expert-v0"),
}


def default_minari_dir() -> Path:
    """``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets`` (Minari's own default)."""
    return Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")


def minari_ids(env_name: str, kind: str) -> tuple[str, ...]:
    """The Minari ids making up a task, e.g. ("mujoco/hopper/medium-v0",); () if none exist."""
    return tuple(f"mujoco/{env_name}/{name}" for name in MINARI_NAMES.get(kind, ()))


def is_local(env_name: str, kind: str, root: str | os.PathLike | None = None) -> bool:
    """Whether every Minari dataset of the task is in the local folder (no import needed)."""
    ids = minari_ids(env_name, kind)
    root = Path(root) if root is not None else default_minari_dir()
    return bool(ids) and all((root / i).is_dir() for i in ids)


@contextlib.contextmanager
def _datasets_path(root: Path) -> Iterator[None]:
    """Point Minari at `root` for the duration (Minari reads the variable on each call)."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.fspath(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def episodes_to_rows(episodes: Any, source: str) -> dict[str, np.ndarray]:
    """Minari episodes (observations [T+1, O]; actions, rewards, terminations, truncations [T])
    -> raw D4RL rows [sum T] with next_observations."""
    parts: dict[str, list[np.ndarray]] = {
        k: []
        for k in (
            "observations",
            "next_observations",
            "actions",
            "rewards",
            "terminals",
            "timeouts",
        )
    }
    for i, ep in enumerate(episodes):
        if isinstance(ep.observations, dict):
            raise DatasetError(f"{source}: dict observations are not supported")
        obs, actions = np.asarray(ep.observations), np.asarray(ep.actions)
        if len(obs) != len(actions) + 1:
            raise DatasetError(
                f"{source}: episode {getattr(ep, 'id', i)} has {len(obs)} observations for "
                f"{len(actions)} actions (expected T+1)"
            )
        parts["observations"].append(obs[:-1])
        parts["next_observations"].append(obs[1:])
        parts["actions"].append(actions)
        parts["rewards"].append(np.asarray(ep.rewards))
        parts["terminals"].append(np.asarray(ep.terminations))
        parts["timeouts"].append(np.asarray(ep.truncations))
    if not parts["observations"]:
        raise DatasetError(f"{source}: no episodes")
    return {k: np.concatenate(v) for k, v in parts.items()}


def read_minari(
    env_name: str,
    kind: str,
    root: str | os.PathLike | None = None,
    dims: tuple[int, int] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Load the task's Minari dataset(s) from `root` -> (checked raw rows, metadata).

    Raises ImportError with `INSTALL_HINT` when minari is missing, DatasetError otherwise.
    """
    ids = minari_ids(env_name, kind)
    if not ids:
        kinds = ", ".join(MINARI_NAMES)
        raise DatasetError(f"{env_name}-{kind}: Minari has no such dataset (only {kinds})")
    try:
        minari = importlib.import_module("minari")
    except ImportError:
        raise ImportError(INSTALL_HINT) from None
    root = Path(root) if root is not None else default_minari_dir()
    with _datasets_path(root):
        parts = [episodes_to_rows(minari.load_dataset(i).iterate_episodes(), i) for i in ids]
    rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    source = " + ".join(os.fspath(root / i) for i in ids)
    metadata = {"minari_ids": ",".join(ids), "note": V5_NOTE}
    return check_arrays(rows, source, dims), metadata


def data_dir(path: str | os.PathLike) -> Path | None:
    """The data folder of a Minari dataset given by its folder, its data folder or a file in it
    (``<id>/data/main_data.hdf5`` and ``metadata.json``); None if `path` is none of these."""
    p = Path(path)
    for d in (p, p / "data") if p.is_dir() else (p.parent,) if p.is_file() else ():
        if (d / "metadata.json").is_file() or _is_episode_file(d / "main_data.hdf5"):
            return d
    return None


def _is_episode_file(path: Path) -> bool:
    """An HDF5 file whose top-level groups are Minari's episode_<i>."""
    if not path.is_file() or not h5py.is_hdf5(path):
        return False
    with h5py.File(path, "r") as f:
        return bool(len(f)) and all(k.startswith("episode_") for k in f)


def _hdf5_episodes(path: Path) -> list[types.SimpleNamespace]:
    """The episodes of a Minari main_data.hdf5, in id order."""
    episodes = []
    with h5py.File(path, "r") as f:
        for name in sorted(f, key=lambda k: int(k.split("_", 1)[1])):
            g = f[name]
            missing = [k for k in ("observations", "actions", "rewards", "terminations", "truncations") if k not in g]
            if missing:
                raise DatasetError(f"{path}: {name} has no {missing[0]}")
            obs = g["observations"]
            episodes.append(types.SimpleNamespace(
                id=name, observations={} if isinstance(obs, h5py.Group) else obs[()], actions=g["actions"][()],
                rewards=g["rewards"][()], terminations=g["terminations"][()], truncations=g["truncations"][()]))
    return episodes


def read_minari_path(
    path: str | os.PathLike, dims: tuple[int, int] | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Load the Minari dataset at `path` (its folder, data folder or main_data.hdf5) -> (checked
    raw rows, metadata). HDF5 storage is read with h5py; other formats through minari."""
    d = data_dir(path)
    if d is None:
        raise DatasetError(f"{os.fspath(path)}: not a Minari dataset (no data/main_data.hdf5 or metadata.json)")
    meta_file = d / "metadata.json"
    meta = json.loads(meta_file.read_text()) if meta_file.is_file() else {}
    if meta.get("data_format", "hdf5") == "hdf5":
        episodes = _hdf5_episodes(d / "main_data.hdf5")
    else:
        try:
            minari = importlib.import_module("minari")
        except ImportError:
            raise ImportError(f"{d}: Minari's {meta['data_format']} format needs minari. {INSTALL_HINT}") from None
        episodes = minari.MinariDataset(d).iterate_episodes()
    rows = episodes_to_rows(episodes, os.fspath(d))
    env_id = json.loads(meta["env_spec"]).get("id") if meta.get("env_spec") else None
    metadata = {"minari_id": meta.get("dataset_id", d.parent.name), "minari_env": env_id or "unknown"}
    if env_id and "-v5" in env_id:
        metadata["note"] = V5_NOTE
    return check_arrays(rows, os.fspath(d), dims), metadata
