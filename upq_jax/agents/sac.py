"""Twin-Q SAC with automatic temperature: the N = 1, beta = 0 case of `upq.update`.

It trains the behaviour policies of the generated datasets (`experiments/train_behaviour.py`)
and is the from-scratch online baseline; its loop is `upq_jax.training.finetune` with an empty offline
part and sampling "online".
"""

from __future__ import annotations

import jax

from upq_jax.agents import upq
from upq_jax.networks import AgentSpec

update = upq.update


def init(key: jax.Array, spec: AgentSpec, init_alpha: float = 1.0) -> upq.UPQState:
    """One freshly initialised agent (an ensemble of one)."""
    return upq.init(key, upq.UPQConfig(spec, 1), init_alpha=init_alpha)


def hparams(action_dim: int, **kwargs) -> upq.UPQHParams:
    """rlkit SAC defaults (lr 3e-4, gamma 0.99, tau 5e-3, target entropy -|A|), beta = 0."""
    return upq.UPQHParams.create(action_dim, beta=0.0, **kwargs)
