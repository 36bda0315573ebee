"""JAX's persistent compilation cache, so that repeated runs skip XLA compilation.

The CLI and the benchmarks turn it on; importing the package does not. From your own code:
``upq_jax.enable_compilation_cache()`` (optionally with a folder).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax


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
    return target
