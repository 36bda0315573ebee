"""Environment throughput: each backend inside a jitted `lax.scan`, beside gymnasium's own env."""

from __future__ import annotations

import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax.envs.core import make_env
from upq_jax.envs.registry import parse_task

_GYM_IDS = {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4", "halfcheetah": "HalfCheetah-v4"}


def _rollout_fn(env, steps: int):
    """jit((state, key) -> (state, return sum)) of `steps` random-action steps."""

    def body(carry, _):
        state, key = carry
        key, sub = jax.random.split(key)
        action = jax.random.uniform(sub, (state.obs.shape[0], env.action_dim), jnp.float32, -1, 1)
        state, tr = env.step(state, action)
        return (state, key), tr.reward.sum()

    def run(state, key):
        (state, _), rewards = jax.lax.scan(body, (state, key), None, length=steps)
        return state, rewards.sum()

    return jax.jit(run)


def _bench_jax(env, batch: int, steps: int, seed: int) -> dict:
    key = jax.random.key(seed)
    state = env.reset(key, batch)
    t0 = time.perf_counter()
    fn = _rollout_fn(env, steps).lower(state, key).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(fn(state, key))  # warm-up
    t0 = time.perf_counter()
    jax.block_until_ready(fn(state, key))
    wall = time.perf_counter() - t0
    row = _row(env.name, env.backend, batch, steps, wall, compile_s, jax.default_backend())
    if env.backend == "mjx":
        row["solver"], row["impl"] = (env.impl.iterations, env.impl.ls_iterations), env.impl.impl
    else:
        row["nthread"] = env.impl.threads(batch)
    return row


def _bench_gymnasium(env_name: str, batch: int, steps: int, seed: int) -> dict:
    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        envs = [gym.make(_GYM_IDS[env_name]) for _ in range(batch)]
        for i, e in enumerate(envs):
            e.reset(seed=seed + i)
        rng = np.random.default_rng(seed)
        actions = rng.uniform(-1, 1, (steps, batch) + envs[0].action_space.shape)
        actions = actions.astype(np.float32)
        t0 = time.perf_counter()
        for t in range(steps):
            for i, e in enumerate(envs):
                _, _, terminated, truncated, _ = e.step(actions[t, i])
                if terminated or truncated:
                    e.reset()
        wall = time.perf_counter() - t0
        for e in envs:
            e.close()
    return _row(env_name, "gymnasium", batch, steps, wall, None, "cpu")


def _row(env, backend, batch, steps, wall, compile_s, platform) -> dict:
    return {
        "env": env,
        "backend": backend,
        "batch": batch,
        "steps": steps,
        "compile_s": compile_s,
        "ms_per_step": 1e3 * wall / steps,  # one batched step (latency)
        "ms_per_env_step": 1e3 * wall / (steps * batch),
        "env_steps_per_s": steps * batch / wall,
        "platform": platform,  # where the stepping loop runs
    }


def bench_envs(
    env_names=("halfcheetah", "hopper", "walker2d"),
    backends=("mjx", "mujoco"),
    batch_sizes=(1, 16, 256, 4096),
    steps: int = 100,
    include_gymnasium: bool = True,
    mujoco_max_batch: int | None = None,
    gymnasium_batch_sizes=(1, 16),
    env_options: dict | None = None,
    seed: int = 0,
) -> list[dict]:
    """One dict per env x backend x batch: compile_s, ms_per_step, ms_per_env_step,
    env_steps_per_s. mujoco_max_batch skips larger mujoco batches; env_options maps a backend
    to its make_env options; gymnasium rows step 1 or 16 sequential envs in a Python loop."""
    rows = []
    for name in env_names:
        env_name, _ = parse_task(name)
        for backend in backends:
            env = make_env(env_name, backend, **(env_options or {}).get(backend, {}))
            for batch in batch_sizes:
                if backend == "mujoco" and mujoco_max_batch is not None and batch > mujoco_max_batch:
                    continue
                rows.append(_bench_jax(env, batch, steps, seed))
        if include_gymnasium:
            rows += [_bench_gymnasium(env_name, b, steps, seed) for b in gymnasium_batch_sizes]
    return rows
