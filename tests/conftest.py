import gc
import os
import sys
import warnings

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
# jaxlib's CPU thread pool can deadlock on concurrent large batched Cholesky factorisations (MJX);
# the tests' programs are compiled once and run briefly, so LLVM's lowest optimisation level (about
# half the compile time of the default) makes a cold run faster
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false --xla_backend_optimization_level=0")
sys.path.insert(0, os.path.dirname(__file__))
warnings.filterwarnings("ignore", category=DeprecationWarning)

import jax  # noqa: E402  (after the environment above: JAX reads it at import)
import pytest  # noqa: E402
import suite_cache  # noqa: E402

import upq_jax  # noqa: E402

# JAX's persistent compilation cache (suite_cache): none in the pytest processes; a fresh folder of
# this invocation for the Python subprocesses tests start (JAX reads these variables at import)
if (_here := suite_cache.in_process_dir()) is not None:
    upq_jax.enable_compilation_cache(_here)
else:  # off here; the folder is named so that an in-process enable_compilation_cache() keeps it
    jax.config.update("jax_enable_compilation_cache", False)
    jax.config.update("jax_compilation_cache_dir", str(suite_cache.subprocess_dir()))
if os.environ.get("UPQ_JAX_NO_CACHE") != "1":
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(suite_cache.subprocess_dir())
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(upq_jax.compile_cache.MAX_BYTES)  # locked

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))


def clear_cached_programs() -> None:
    """Drop what holds compiled programs: JAX's caches and every functools cache in upq_jax's and
    the tests' modules (the factories of jitted programs, the cached Envs); the next collection
    frees the executables."""
    for name, module in list(sys.modules.items()):
        path = getattr(module, "__file__", None) or ""
        if not (name == "upq_jax" or name.startswith("upq_jax.") or path.startswith(TESTS_DIR)):
            continue
        for obj in list(vars(module).values()):
            if callable(getattr(obj, "cache_clear", None)) and hasattr(obj, "cache_info"):
                obj.cache_clear()
    jax.clear_caches()
    gc.collect()


def _read_map_limit() -> int | None:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return None


MAP_LIMIT = _read_map_limit()
"""the kernel's memory-map limit, vm.max_map_count (None off Linux)"""


def memory_maps() -> tuple[int, int] | None:
    """(this process's memory maps, MAP_LIMIT), or None off Linux."""
    if MAP_LIMIT is None:
        return None
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f), MAP_LIMIT
    except OSError:
        return None


def release_near_the_map_limit() -> bool:
    """`clear_cached_programs()` once the process holds a third of the kernel's memory-map limit;
    whether it did."""
    maps = memory_maps()
    if maps is None or maps[0] < maps[1] // 3:
        return False
    clear_cached_programs()
    return True


@pytest.fixture(autouse=True)
def _free_programs_near_the_map_limit():
    """Every XLA:CPU executable holds a few memory maps of its own, and a long-lived xdist worker
    that keeps all it compiled reaches the kernel's limit (vm.max_map_count, 65530 by default),
    where the next compile or executable load segfaults or aborts: so after a test, a worker past
    a third of the limit lets its compiled programs go (after each test rather than each module:
    one module added 11,000 maps; and only past the threshold: clearing after every module cost
    the fast tier 269 s against 228 s)."""
    yield
    release_near_the_map_limit()
