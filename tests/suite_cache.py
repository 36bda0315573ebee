"""How the test suite uses JAX's persistent compilation cache.

A test invocation (one ``pytest``, or ``tests/mutants.py`` with all its pytest runs) makes an
empty folder, passes it to the processes it starts through ``UPQ_JAX_TEST_CACHE_DIR`` and removes
it when it ends; a suite never reads entries an earlier invocation left (nor the user's
``~/.cache/upq_jax/jax``), so every run starts from the same state. The pytest processes
themselves compile without the persistent cache (it saved them little). (Long-lived workers that
died in XLA:CPU's native code, loading or compiling executables, had reached the kernel's
memory-map limit: ``conftest.py`` now releases their compiled programs before that, and a test
whose worker still dies is rerun once, ``--reruns 1`` in pyproject.toml.) The Python
subprocesses tests start (CLI runs, scripts) share the folder's ``subprocesses`` cache, which is
where most of the repeated compilation is. ``tests/mutants.py`` sets ``UPQ_JAX_TEST_CACHE_IN_PROCESS=1``
for its short pytest runs, which then share the folder's ``pytest`` cache.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

ENV = "UPQ_JAX_TEST_CACHE_DIR"
IN_PROCESS_ENV = "UPQ_JAX_TEST_CACHE_IN_PROCESS"


def invocation_dir() -> Path:
    """This invocation's cache folder: ``$UPQ_JAX_TEST_CACHE_DIR``, else a new one (exported for
    the processes this one starts, removed when it exits)."""
    given = os.environ.get(ENV)
    if given:
        return Path(given)
    made = Path(tempfile.mkdtemp(prefix="upq_jax-test-cache-"))
    os.environ[ENV] = str(made)
    atexit.register(shutil.rmtree, made, ignore_errors=True)
    return made


def in_process_dir() -> Path | None:
    """The cache of the pytest process itself: None (compile without one) unless
    ``UPQ_JAX_TEST_CACHE_IN_PROCESS=1``."""
    return invocation_dir() / "pytest" if os.environ.get(IN_PROCESS_ENV) == "1" else None


def subprocess_dir() -> Path:
    """The cache the Python subprocesses of tests share."""
    return invocation_dir() / "subprocesses"
