"""upq_jax: UPQ (uncertainty-driven pessimistic Q-ensemble) for offline-to-online RL in JAX.

The package's layers, each importing only from those before it:

- `envs` (gym-exact MuJoCo envs, task table) and `data` (D4RL / Minari readers, generation);
- `networks`, `distributions`, `optim` (shared primitives), `agents.ensemble` (Eq. 1-3) and
  `replay` (balanced buffer, density-ratio net);
- `agents` (`upq`: Eq. 4-6, beta = 0 is Off2OnRL; `sac`; `cql`), each
  ``init(...) -> state`` and ``update(state, batch, key, hparams) -> (state, metrics)``;
- `training` (`pretrain`, `finetune`, `evaluate`: an epoch is one jitted `lax.scan`);
- `pipeline`, `cli`, `bench` (the product).

Importing the package changes no JAX setting; `enable_compilation_cache()` turns JAX's
persistent compilation cache on (the CLI does so).
"""

from upq_jax import config, pytree
from upq_jax.agents import cql, ensemble, sac, upq
from upq_jax.compile_cache import enable_compilation_cache
from upq_jax.data import Dataset, resolve_dataset
from upq_jax.envs import TASKS, Env, make_env, normalized_score
from upq_jax.networks import AgentSpec
from upq_jax.replay import density
from upq_jax.training import evaluate, finetune, pretrain
from upq_jax.types import Transition
from upq_jax.version import __version__

__all__ = [
    "TASKS",
    "AgentSpec",
    "Dataset",
    "Env",
    "Transition",
    "__version__",
    "config",
    "cql",
    "density",
    "enable_compilation_cache",
    "ensemble",
    "evaluate",
    "finetune",
    "make_env",
    "normalized_score",
    "pretrain",
    "pytree",
    "resolve_dataset",
    "sac",
    "upq",
]
