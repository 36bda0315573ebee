"""JAX's persistent compilation cache, so that repeated runs skip XLA compilation.

The CLI and the benchmarks turn it on; importing the package does not. From your own code:
``upq_jax.enable_compilation_cache()`` (optionally with a folder).

Several processes may share the folder (a test suite's workers, runs side by side). JAX writes
an entry in place and, without a size limit, reads and writes it unlocked, so a process could
read another's half-written entry and abort; a size limit (`MAX_BYTES`, least recently used
entries evicted beyond it) makes JAX hold a file lock on the folder around each read and write.
A folder configured before (``JAX_COMPILATION_CACHE_DIR``) is left as it is: give it a limit with
``JAX_COMPILATION_CACHE_MAX_SIZE`` too (the test suite does so for its subprocesses).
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
    return target


def _limit() -> None:
    """`MAX_BYTES` as the cache's limit, unless one is set (JAX needs filelock for it, a dependency);
    before the first compilation, which reads the settings once."""
    if jax.config.jax_compilation_cache_max_size == -1 and importlib.util.find_spec("filelock") is not None:
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
