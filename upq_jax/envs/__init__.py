"""Gym-exact Hopper-v3 / Walker2d-v3 / HalfCheetah-v3 in JAX (backends 'mjx' and 'mujoco') and
the D4RL task registry."""

from upq_jax.envs.core import BACKENDS, Env, EnvState, PendingStep, make_env
from upq_jax.envs.registry import (
    DATASET_KINDS,
    ENV_NAMES,
    REF_SCORES,
    TASKS,
    normalized_score,
    parse_task,
)

__all__ = [
    "BACKENDS",
    "DATASET_KINDS",
    "ENV_NAMES",
    "REF_SCORES",
    "TASKS",
    "Env",
    "EnvState",
    "PendingStep",
    "make_env",
    "normalized_score",
    "parse_task",
]
