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
