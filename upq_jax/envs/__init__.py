"""Gym-exact Hopper-v3 / Walker2d-v3 / HalfCheetah-v3 in JAX (backends 'mjx' and 'mujoco') and
the D4RL task registry."""

from upq_jax.envs.core import BACKENDS, DEFAULT_BACKEND, MAX_EPISODE_STEPS, Env, EnvState, PendingStep, make_env
from upq_jax.envs.registry import (
    D4RL_RETURN_MEANS,
    D4RL_SIZES,
    DATASET_KINDS,
    ENV_DIMS,
    ENV_NAMES,
    REF_SCORES,
    REPLAY_SIZES,
    TASKS,
    dataset_size,
    env_dims,
    normalized_score,
    parse_task,
)

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "D4RL_RETURN_MEANS",
    "D4RL_SIZES",
    "DATASET_KINDS",
    "ENV_DIMS",
    "ENV_NAMES",
    "MAX_EPISODE_STEPS",
    "REF_SCORES",
    "REPLAY_SIZES",
    "TASKS",
    "Env",
    "EnvState",
    "PendingStep",
    "dataset_size",
    "env_dims",
    "make_env",
    "normalized_score",
    "parse_task",
]
