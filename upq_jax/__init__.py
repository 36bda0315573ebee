"""upq_jax: UPQ (uncertainty-driven pessimistic Q-ensemble) for offline-to-online RL in JAX.

Importing the package turns on JAX's persistent compilation cache (see `upq_jax._cache`)
unless the caller configured one already or set ``UPQ_JAX_NO_CACHE=1``.
"""

from upq_jax._cache import enable_compilation_cache

__version__ = "0.1.0"

enable_compilation_cache()

__all__ = ["__version__", "enable_compilation_cache"]
