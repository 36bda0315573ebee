"""Benchmarks (`python -m upq_jax bench ...`): each returns JSON-able dicts, measured in-process.

Timings are medians over repeats of a jitted `lax.scan` of many steps, after a compile run;
the device is named in every record so figures are never compared across machines.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax import pytree, upq
from upq_jax.networks import AgentSpec
from upq_jax.types import Transition


def device_info() -> dict:
    d = jax.devices()[0]
    return {
        "platform": d.platform,
        "device": getattr(d, "device_kind", str(d)),
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "host": platform.node(),
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
    }


def time_fn(fn: Callable[[], object], repeats: int = 5) -> tuple[float, list[float]]:
    """Median wall seconds of ``fn()`` (blocked until ready) over `repeats`, after one warm call."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times)), times


def random_batch(key: jax.Array, spec: AgentSpec, batch: int) -> Transition:
    k = jax.random.split(key, 4)
    return Transition(
        obs=jax.random.normal(k[0], (batch, spec.obs_dim)),
        action=jnp.tanh(jax.random.normal(k[1], (batch, spec.action_dim))),
        reward=jax.random.normal(k[2], (batch,)),
        next_obs=jax.random.normal(k[3], (batch, spec.obs_dim)),
        terminated=jnp.zeros((batch,), bool),
        truncated=jnp.zeros((batch,), bool),
    )


def bench_update(
    runs: tuple[int, ...] = (1, 12),
    n_members: int = 4,
    batch: int = 256,
    hidden: tuple[int, ...] = (256, 256),
    obs_dim: int = 17,
    action_dim: int = 6,
    steps: int = 1000,
    repeats: int = 5,
) -> list[dict]:
    """Updates/s of `upq.update` for R vmapped runs (a fresh batch per step, drawn on device)."""
    spec = AgentSpec(obs_dim, action_dim, hidden)
    cfg = upq.UPQConfig(spec, n_members)
    records = []
    for r in runs:
        states = pytree.stack([upq.init(jax.random.key(i), cfg) for i in range(r)])
        hps = pytree.stack([upq.UPQHParams.create(action_dim, beta=0.01 * i) for i in range(r)])
        update = jax.vmap(upq.update, in_axes=(0, 0, 0, 0))

        @jax.jit
        def many(states, key):
            def body(s, k):
                kb, ku = jax.random.split(k)
                batches = jax.vmap(random_batch, in_axes=(0, None, None))(jax.random.split(kb, r), spec, batch)
                s, m = update(s, batches, jax.random.split(ku, r), hps)
                return s, m["critic_loss"]

            return jax.lax.scan(body, states, jax.random.split(key, steps))

        t0 = time.perf_counter()
        jax.block_until_ready(many(states, jax.random.key(0)))
        compile_s = time.perf_counter() - t0
        med, times = time_fn(lambda: many(states, jax.random.key(1)), repeats)
        records.append({
            "bench": "update", "runs": r, "n_members": n_members, "batch": batch,
            "hidden": list(hidden), "steps": steps, "compile_s": compile_s,
            "seconds_per_scan": med, "updates_per_s_per_run": steps / med,
            "updates_per_s_total": r * steps / med, "times": times, **device_info(),
        })
    return records
