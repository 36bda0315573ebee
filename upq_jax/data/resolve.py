"""Find a task's offline dataset: explicit path -> D4RL folder -> Minari -> generated cache."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from upq_jax.data import minari
from upq_jax.data.d4rl import d4rl_filename, read_d4rl, to_transitions
from upq_jax.data.dataset import Dataset, DatasetError, DatasetInfo, return_stats
from upq_jax.envs import env_dims, parse_task


def default_paths() -> dict[str, Path]:
    """The folders searched, read from the environment at call time.

    d4rl: ``$D4RL_DATASET_DIR`` or ``~/.d4rl/datasets`` (where D4RL downloads to);
    minari: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets`` (Minari's local store);
    cache: ``$UPQ_JAX_DATA_DIR`` or ``~/.cache/upq_jax/datasets`` (datasets upq_jax generated).
    Files in d4rl and cache carry D4RL's names, e.g. ``walker2d_medium_replay-v2.hdf5``.
    """
    home = Path.home()
    return {
        "d4rl": Path(os.environ.get("D4RL_DATASET_DIR") or home / ".d4rl" / "datasets"),
        "minari": minari.default_minari_dir(),
        "cache": Path(os.environ.get("UPQ_JAX_DATA_DIR") or home / ".cache/upq_jax/datasets"),
    }



def _summarise(
    task: str,
    source: str,
    path: str | os.PathLike,
    rows: dict[str, np.ndarray],
    metadata: dict[str, Any],
    log: Callable[[str], Any],
) -> tuple[Dataset, DatasetInfo]:
    """Checked raw rows -> (Dataset, DatasetInfo), logging the source and a summary."""
    env_name, kind = parse_task(task)
    transitions = to_transitions(rows, path)
    info = DatasetInfo(
        task=task,
        env_name=env_name,
        kind=kind,
        source=source,
        path=os.fspath(path),
        n_transitions=len(transitions["reward"]),
        **return_stats(env_name, rows),
        metadata={k: v for k, v in metadata.items() if isinstance(v, str | int | float | bool)},
    )
    dropped = len(rows["rewards"]) - info.n_transitions
    score = "" if info.score_mean is None else f", score {info.score_mean:.1f} ± {info.score_std:.1f}"
    note = f" [{minari.V5_NOTE}]" if source == "minari" else ""
    log(
        f"dataset {task}: {source} {info.path} ({info.n_transitions:,} transitions, {dropped:,}"
        f" time-out/end rows dropped, {info.n_episodes:,} episodes, return {info.return_mean:.1f}"
        f" ± {info.return_std:.1f}{score}){note}"
    )
    return Dataset.from_numpy(transitions), info


def resolve_dataset(
    task: str,
    dataset_path: str | os.PathLike | None = None,
    d4rl_dir: str | os.PathLike | None = None,
    minari_dir: str | os.PathLike | None = None,
    cache_dir: str | os.PathLike | None = None,
    generate_fn: Callable[[str, Path], Any] | None = None,
    log: Callable[[str], Any] = print,
    dims: tuple[int, int] | None = None,
    cache_check: Callable[[Path], str | None] | None = None,
) -> tuple[Dataset, DatasetInfo]:
    """Load the offline data of `task` (e.g. "hopper-medium-replay") as (Dataset [M], info).

    Order: `dataset_path` (an HDF5 file; no fallback) -> the D4RL file in `d4rl_dir` ->
    Minari's local copy in `minari_dir` (when minari is installed) -> the generated file in
    `cache_dir` -> `generate_fn(task, path)` writing that file, then loading it. Folders
    default to `default_paths()`. `dims` = expected (obs_dim, action_dim), by default the
    env's. `cache_check(path)` says why an existing generated file no longer stands for the
    task (other settings, a changed behaviour policy) or None: such a file is generated again
    (its replacement is written whole, then renamed over it), or without `generate_fn` refused.
    Unknown tasks raise parse_task's ValueError; bad or missing data a DatasetError.
    """
    env_name, kind = parse_task(task)
    if kind is None:
        raise ValueError(f"task {task!r} names no dataset kind, e.g. '{env_name}-medium'")
    dims = dims or env_dims(env_name)
    defaults = default_paths()
    name = d4rl_filename(env_name, kind)
    if dataset_path is not None:
        rows, metadata = read_d4rl(dataset_path, dims, infos=False)
        return _summarise(task, "path", dataset_path, rows, metadata, log)
    d4rl_file = Path(d4rl_dir or defaults["d4rl"]) / name
    if d4rl_file.is_file():
        rows, metadata = read_d4rl(d4rl_file, dims, infos=False)
        return _summarise(task, "d4rl", d4rl_file, rows, metadata, log)
    minari_root = Path(minari_dir or defaults["minari"])
    if minari.is_local(env_name, kind, minari_root):
        try:
            rows, metadata = minari.read_minari(env_name, kind, minari_root, dims)
        except ImportError as e:
            log(f"dataset {task}: found in {minari_root} but skipped: {e}")
        else:
            ids = minari.minari_ids(env_name, kind)
            where = " + ".join(os.fspath(minari_root / i) for i in ids)
            return _summarise(task, "minari", where, rows, metadata, log)
    cache_file = Path(cache_dir or defaults["cache"]) / name
    stale = cache_check(cache_file) if cache_check is not None and cache_file.is_file() else None
    if stale and generate_fn is None:
        raise DatasetError(f"{cache_file} is out of date ({stale}); delete it or let it be generated again")
    if generate_fn is not None and (stale or not cache_file.is_file()):
        log(f"dataset {task}: {cache_file} is out of date ({stale}); generating it again" if stale
            else f"dataset {task}: none found; generating {cache_file}")
        generate_fn(task, cache_file)
        if not cache_file.is_file():
            raise DatasetError(f"{cache_file}: generate_fn({task!r}) wrote no file")
    if cache_file.is_file():
        rows, metadata = read_d4rl(cache_file, dims, infos=False)
        return _summarise(task, "generated", cache_file, rows, metadata, log)
    raise DatasetError(
        f"{task}: no dataset found (looked for {d4rl_file}, Minari in {minari_root},"
        f" {cache_file}); pass dataset_path or generate_fn"
    )
