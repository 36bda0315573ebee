"""JAX's persistent compilation cache, so that repeated runs skip XLA compilation.

The CLI and the benchmarks turn it on; importing the package does not. From your own code:
``upq_jax.enable_compilation_cache()`` (optionally with a folder).

Several processes may share the folder (a test suite's workers, runs side by side). JAX writes
an entry in place and, without a size limit, reads and writes it unlocked, so a process could
read another's half-written entry and abort; a size limit (`MAX_BYTES`, least recently used
entries evicted beyond it) makes JAX hold a file lock on the folder around each read and write.
A folder configured before (``JAX_COMPILATION_CACHE_DIR``) is left as it is: give it a limit with
``JAX_COMPILATION_CACHE_MAX_SIZE`` too (the test suite does so for its subprocesses). Entries a
limitless run left in the folder are removed when the limit is set (`drop_unlocked_entries`).
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import jax

MAX_BYTES = 8 << 30
"""the cache's size limit (8 GiB): with one, JAX locks the folder around each entry's read and write"""


def default_cache_dir() -> Path:
    """``$UPQ_JAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/upq_jax/jax`` (``~/.cache/upq_jax/jax``)."""
    if os.environ.get("UPQ_JAX_CACHE_DIR"):
        return Path(os.environ["UPQ_JAX_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "upq_jax" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Point JAX's persistent cache at `path` (default: `default_cache_dir()`).

    Leaves an already configured cache alone and does nothing when ``UPQ_JAX_NO_CACHE=1``.
    Returns the directory in use, or None when the cache is off.
    """
    if os.environ.get("UPQ_JAX_NO_CACHE") == "1":
        return None
    current = jax.config.jax_compilation_cache_dir
    if current and path is None:
        return Path(current)
    target = Path(path) if path is not None else default_cache_dir()
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable cache must never stop a run
    jax.config.update("jax_compilation_cache_dir", str(target))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _limit()
    if jax.config.jax_compilation_cache_max_size != -1:
        drop_unlocked_entries(target)
    return target


def drop_unlocked_entries(folder: Path) -> int:
    """Remove the entries of `folder` that were written without a size limit (they have no
    "-atime" file beside them: written unlocked, possibly half-written). With a limit, JAX scans
    every entry's atime before each write and fails on such an entry, so no new entry could be
    written. Under JAX's own lock; returns how many were removed."""
    import filelock

    removed = 0
    try:
        with filelock.FileLock(folder / ".lockfile", timeout=10):
            for entry in folder.glob("*-cache"):
                if not entry.with_name(entry.name.removesuffix("-cache") + "-atime").exists():
                    entry.unlink(missing_ok=True)
                    removed += 1
    except (OSError, filelock.Timeout):
        pass  # a cache that cannot be tidied must never stop a run
    return removed


def _limit() -> None:
    """`MAX_BYTES` as the cache's limit, unless one is set (JAX needs filelock for it, a dependency);
    before the first compilation, which reads the settings once."""
    if jax.config.jax_compilation_cache_max_size == -1 and importlib.util.find_spec("filelock") is not None:
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
