"""Read, validate and atomically write the D4RL HDF5 layout; raw rows -> Q-learning transitions.

Raw rows [N]: observations [N, O], actions [N, A], rewards [N], terminals [N], timeouts [N],
optional next_observations [N, O] and infos/{action_log_probs, qpos, qvel} [N, ...];
metadata/* holds scalars or small arrays (datasets or attributes).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from upq_jax.checkpoint import atomic_path
from upq_jax.data.dataset import DatasetError, episode_returns_from_rows, return_stats
from upq_jax.envs import parse_task
from upq_jax.version import __version__

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
FLOAT_KEYS = ("observations", "actions", "rewards", "next_observations")
FLAG_KEYS = ("terminals", "timeouts")
# Only files written by `write_d4rl` carry this key; for them the reader demands completeness.
GENERATOR_KEY = "upq_jax_version"


def d4rl_filename(env_name: str, kind: str) -> str:
    """D4RL's file name, e.g. ("walker2d", "medium-replay") -> walker2d_medium_replay-v2.hdf5."""
    return f"{env_name}_{kind.replace('-', '_')}-v2.hdf5"


def _error(source: Any, problem: str) -> DatasetError:
    return DatasetError(" ".join(f"{os.fspath(source)}: {problem}".split()))


def check_arrays(
    arrays: dict[str, Any], source: Any, dims: tuple[int, int] | None = None
) -> dict[str, np.ndarray]:
    """Validate raw rows and return them cast (floats float32, flags bool, rewards/flags [N]).

    `dims` = expected (obs_dim, action_dim). Other keys (infos/...) keep their dtype but must
    have N rows. Raises `DatasetError` naming `source` and the first problem found.
    """
    for key in REQUIRED_KEYS:
        if key not in arrays:
            raise _error(source, f"missing key '{key}'")
    out = {}
    for key, value in arrays.items():
        a = np.asarray(value)
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
            raise _error(source, f"{key} has non-numeric dtype {a.dtype}")
        if a.ndim == 0:
            raise _error(source, f"{key} is a scalar, expected one row per transition")
        out[key] = a
    n = len(out["observations"])
    for key, a in out.items():
        if len(a) != n:
            problem = f"length mismatch: observations has {n} rows but {key} has {len(a)}"
            raise _error(source, problem)
    if n == 0:
        raise _error(source, "no transitions")
    for key in ("observations", "actions", "next_observations"):
        if key in out and out[key].ndim != 2:
            raise _error(source, f"{key} must be 2-D [N, dim], got shape {out[key].shape}")
    if "next_observations" in out and out["next_observations"].shape != out["observations"].shape:
        shapes = f"{out['next_observations'].shape} vs {out['observations'].shape}"
        raise _error(source, f"next_observations and observations differ in shape: {shapes}")
    for key in ("rewards", *FLAG_KEYS):
        a = out[key]
        if a.ndim == 2 and a.shape[1] == 1:
            a = a[:, 0]
        if a.ndim != 1:
            raise _error(source, f"{key} must be 1-D [N], got shape {out[key].shape}")
        out[key] = a
    for key in FLOAT_KEYS:
        if key not in out:
            continue
        a = out[key].astype(np.float32)
        bad = ~np.isfinite(a.reshape(n, -1)).all(axis=1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            what = "NaN" if np.isnan(a[row]).any() else "inf (or beyond float32 range)"
            raise _error(source, f"{what} in {key} at row {row}")
        out[key] = a
    for key in FLAG_KEYS:
        if not np.isin(out[key], (0, 1)).all():
            raise _error(source, f"{key} has values other than 0 and 1")
        out[key] = out[key].astype(bool)
    if dims is not None:
        got = (out["observations"].shape[1], out["actions"].shape[1])
        for what, have, want in zip(("obs", "action"), got, dims, strict=True):
            if have != want:
                raise _error(source, f"{what} dim {have} but env expects {want}")
    return out


def to_transitions(arrays: dict[str, np.ndarray], source: Any) -> dict[str, np.ndarray]:
    """Checked raw rows [N] -> `Transition` fields [M] as Off2OnRL uses them.

    Rows that end by time-out (and do not also terminate) are dropped, so `truncated` is all
    False. Without next_observations, next_obs[i] = obs[i + 1] and a last row that does not
    terminate is dropped too (its next obs is unknown); a terminal row's next_obs is then only a
    placeholder, never bootstrapped.
    """
    obs, terminals, timeouts = arrays["observations"], arrays["terminals"], arrays["timeouts"]
    keep = ~timeouts | terminals
    if "next_observations" in arrays:
        next_obs = arrays["next_observations"]
    else:
        next_obs = np.concatenate([obs[1:], obs[-1:]])
        keep[-1] &= terminals[-1]
    if not keep.any():
        raise _error(source, "no transitions left after dropping time-outs")
    return {
        "obs": obs[keep],
        "action": arrays["actions"][keep],
        "reward": arrays["rewards"][keep],
        "next_obs": next_obs[keep],
        "terminated": terminals[keep],
        "truncated": np.zeros(int(keep.sum()), bool),
    }


def _plain(value: Any) -> Any:
    """An HDF5 value as plain Python: bytes -> str, 0-d -> scalar, arrays of bytes -> [str]."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return _plain(value[()])
    if isinstance(value, np.ndarray) and value.dtype.kind in "SO":
        return [_plain(v) for v in value.tolist()]
    return value


def _read_file(f: h5py.File, infos: bool) -> tuple[dict, dict]:
    arrays: dict[str, np.ndarray] = {}
    metadata: dict[str, Any] = {k: _plain(v) for k, v in f.attrs.items()}
    if isinstance(f.get("metadata"), h5py.Group):
        metadata.update({k: _plain(v) for k, v in f["metadata"].attrs.items()})

    def visit(name: str, obj: Any) -> None:
        if not isinstance(obj, h5py.Dataset) or (name.startswith("infos/") and not infos):
            return
        if name.startswith("metadata/") or obj.ndim == 0:
            metadata[name.removeprefix("metadata/")] = _plain(obj[()])
        else:
            arrays[name] = obj[()]

    f.visititems(visit)
    return arrays, metadata


def read_d4rl(
    path: str | os.PathLike, dims: tuple[int, int] | None = None, infos: bool = True
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read and check a D4RL-layout HDF5 file -> (raw rows as `check_arrays` returns, metadata).

    `infos=False` skips infos/* (neither read nor checked). Files written by `write_d4rl` must
    carry metadata/complete=True and a matching metadata/n_transitions.
    """
    if not os.path.isfile(path):
        raise _error(path, "no such file")
    if not h5py.is_hdf5(path):
        raise _error(path, "not an HDF5 file")
    try:
        with h5py.File(path, "r") as f:
            arrays, metadata = _read_file(f, infos)
    except OSError as e:
        raise _error(path, f"truncated or corrupt HDF5 file ({str(e).splitlines()[0]})") from None
    if GENERATOR_KEY in metadata:
        if metadata.get("complete") is not True:
            raise _error(path, "incomplete file written by upq_jax (no metadata/complete flag)")
        n = len(arrays.get("observations", ()))
        if metadata.get("n_transitions") != n:
            written = metadata.get("n_transitions")
            raise _error(path, f"incomplete file: metadata/n_transitions={written} but {n} rows")
    return check_arrays(arrays, path, dims), metadata


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = value
    return out


def write_d4rl(
    path: str | os.PathLike, arrays: dict[str, Any], metadata: dict[str, Any] | None = None
) -> Path:
    """Atomically write raw rows (keys as in the module docstring; nested dicts or "a/b" keys).

    The rows are checked first; the file is written beside `path` under a temporary name,
    fsynced and renamed into place, with metadata/complete=True written last. Returns `path`.
    """
    path = Path(path)
    checked = check_arrays(_flatten(arrays), path)
    reserved = {GENERATOR_KEY, "n_transitions", "complete"}
    extra = {k: v for k, v in _flatten(metadata or {}).items() if k not in reserved}
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for key, a in checked.items():
            f.create_dataset(key, data=a)
        meta = f.create_group("metadata")
        for key, value in extra.items():
            meta.create_dataset(key, data=value)
        meta[GENERATOR_KEY] = __version__
        meta["n_transitions"] = len(checked["observations"])
        f.flush()
        meta["complete"] = True
    return path


def describe(path: str | os.PathLike) -> dict[str, Any]:
    """Statistics of a D4RL-layout file: transitions, episodes, returns and normalised scores."""
    rows, meta = read_d4rl(path, infos=False)
    env_name, kind = meta.get("env_name"), meta.get("kind")
    if not env_name:
        try:
            env_name, kind = parse_task(Path(path).name.removesuffix(".hdf5"))
        except ValueError:
            env_name = None
    stats = return_stats(env_name, rows)
    returns = episode_returns_from_rows(rows["rewards"], rows["terminals"], rows["timeouts"])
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
