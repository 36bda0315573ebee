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

import upq_jax  # noqa: E402  (after the environment above: JAX reads it at import)

# the persistent compilation cache (UPQ_JAX_CACHE_DIR, else ~/.cache/upq_jax/jax), shared by the xdist workers
_cache = upq_jax.enable_compilation_cache()
if _cache is not None:  # the same cache for the Python subprocesses tests start (JAX reads these at import)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_cache))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(upq_jax.compile_cache.MAX_BYTES))  # locked
