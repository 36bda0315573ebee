"""The collection engine of dataset generation: E parallel envs (auto-reset) stepping a
behaviour policy in lock-step inside a jitted `lax.scan` over a chunk of steps, one call per
chunk. As D4RL's data are one env's episodes in sequence, only complete episodes are kept: each
stream runs one episode length past its share of the rows, its complete episodes are taken in
order (env-major, so episodes are contiguous) and the whole is cut to exactly `size` rows, so
that only the very last episode is cut (a time-out unless it terminates), as in D4RL's files.

With the mujoco backend the behaviour policy's matmuls are summed in a fixed order
(`fixed_order_actor`), so the rows do not depend on how XLA blocks a matmul for the batch size
and the machine.

infos/qpos and infos/qvel (float64) are the state behind each observation: with the mujoco
backend its exact C MuJoCo state, so `Env.reset_to(qpos, qvel)` + `step` re-simulates a row
bit-for-bit; with mjx its float32 state. infos/action_log_probs is log pi(a|s) of the behaviour
policy.
"""

from __future__ import annotations

import math
import time
import types
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from upq_jax.distributions import tanh_gaussian_sample
from upq_jax.networks import LOG_STD_MAX, LOG_STD_MIN

MAX_ENVS = 1000
DEFAULT_CHUNK = 50


def default_num_envs(size: int) -> int:
    """min(1000, size // 10000), at least 1: 100 streams of 10k steps for a 1M dataset (each
    stream runs another episode length, 10% more steps than the rows kept)."""
    return max(1, min(MAX_ENVS, size // 10_000))


def effective_num_envs(size: int, num_envs: int | None = None) -> int:
    """The streams actually run: E = num_envs (None: default) gives T = ceil(size / E) steps per
    stream, then ceil(size / T) streams suffice (no stream is wholly cut away)."""
    e = max(1, min(int(num_envs or default_num_envs(size)), size))
    return math.ceil(size / math.ceil(size / e))


_FNS: dict[tuple, Callable] = {}


def _fixed_order_dense(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """``bias + sum_k x[:, k] kernel[k]``, one multiply-add per k in order (a `lax.scan`)."""
    def add(acc, xk_wk):
        xk, wk = xk_wk
        return acc + xk[:, None] * wk, None

    out, _ = jax.lax.scan(add, jnp.broadcast_to(bias, (x.shape[0],) + bias.shape), (x.T, kernel))
    return out


def fixed_order_actor(params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`networks.Actor`'s (mu, log_std) for obs [B, O], each matmul a chain of multiply-adds over
    its inputs in order. XLA's matmuls choose their blocking by shape and machine, so a row's
    result can differ in its last bits with the batch size or the CPU, and a rollout diverges from
    there; these chains give each row the same bits whatever the batch, on any machine whose XLA
    fuses them alike (float32 multiply-adds: a fused multiply-add where the CPU has one)."""
    layers = params["MLP_0"]
    x = obs
    for i in range(len(layers)):
        x = _fixed_order_dense(x, layers[f"Dense_{i}"]["kernel"], layers[f"Dense_{i}"]["bias"])
        if i < len(layers) - 1:
            x = jax.nn.relu(x)
    mu, log_std = jnp.split(x, 2, axis=-1)
    return mu, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def machine_independent(backend: str) -> bool:
    """Whether a build with this env backend is meant to give the same rows on every machine: C
    MuJoCo (physics on the host; the policy then runs on the CPU, `cache.policy_device`, in
    `fixed_order_actor`'s fixed order). MJX's rows depend on the accelerator anyway."""
    return backend == "mujoco"


def _exact_state(env) -> bool:
    """The mujoco backend exposes its exact float64 state (`qpos_qvel_f64` on the host)."""
    return env.backend == "mujoco" and hasattr(env.impl, "qpos_qvel_f64")


def _chunk_fn(env, spec, num_envs: int, chunk: int) -> Callable:
    """jit((state, params, act_key, t0) -> (state, rows [chunk, E, ...])): `chunk` steps of the
    policy `params`, actions sampled with keys folded from the global step index."""
    cache_key = (env, spec, num_envs, chunk)
    if cache_key in _FNS:
        return _FNS[cache_key]
    exact = _exact_state(env)
    actor = fixed_order_actor if machine_independent(env.backend) else spec.actor_apply

    def body(carry, xs):
        state, params, act_key = carry
        t = xs
        if exact:  # the C MuJoCo state bits; float64 qpos/qvel are read from them on the host
            before = {"_state_rows": state.physics.rows}
        else:
            qpos, qvel = env.qpos_qvel(state)
            before = {"infos/qpos": qpos, "infos/qvel": qvel}
        mu, log_std = actor(params, state.obs)
        key = jax.random.fold_in(act_key, t)
        action, log_prob = tanh_gaussian_sample(key, mu, jnp.exp(log_std))
        new_state, tr = env.step(state, action)
        rows = {
            "observations": tr.obs,
            "actions": tr.action,
            "next_observations": tr.next_obs,
            "rewards": tr.reward,
            "terminals": tr.terminated,
            "truncated": tr.truncated,
            "infos/action_log_probs": log_prob,
            **before,
        }
        return (new_state, params, act_key), rows

    def run(state, params, act_key, t0):
        ts = t0 + jnp.arange(chunk, dtype=jnp.int32)
        (state, _, _), rows = jax.lax.scan(body, (state, params, act_key), ts)
        return state, rows

    fn = jax.jit(run)
    _FNS[cache_key] = fn
    return fn


def _reset_fn(env, num_envs: int) -> Callable:
    cache_key = ("reset", env, num_envs)
    if cache_key not in _FNS:
        _FNS[cache_key] = jax.jit(lambda key: env.reset(key, num_envs))
    return _FNS[cache_key]


def rollout(
    env,
    spec,
    params,
    size: int,
    num_envs: int,
    key: jax.Array,
    chunk_steps: int | None,
    progress: bool,
    desc: str,
) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Collect `size` rows (D4RL raw layout) of the policy `params`: E = num_envs streams of
    ceil(size / E) + max_episode_steps steps, their complete episodes in order, cut to `size`
    rows (the module docstring)."""
    e = num_envs
    t_len = math.ceil(size / e) + env.max_episode_steps  # every stream completes its share
    chunk = int(chunk_steps or DEFAULT_CHUNK)
    n_chunks = math.ceil(t_len / chunk)
    chunk = math.ceil(t_len / n_chunks)  # balanced: fewer than n_chunks wasted steps per env
    fn = _chunk_fn(env, spec, e, chunk)
    reset_key, act_key = jax.random.split(key)
    state = _reset_fn(env, e)(reset_key)
    params = jax.tree.map(jnp.asarray, params)

    o, a, nq, nv = env.obs_dim, env.action_dim, env.nq, env.nv
    layout = {
        "observations": ((o,), np.float32),
        "actions": ((a,), np.float32),
        "next_observations": ((o,), np.float32),
        "rewards": ((), np.float32),
        "terminals": ((), np.bool_),
        "truncated": ((), np.bool_),
        "infos/action_log_probs": ((), np.float32),
        "infos/qpos": ((nq,), np.float64),
        "infos/qvel": ((nv,), np.float64),
    }
    buf = {k: np.empty((e, t_len) + shape, dt) for k, (shape, dt) in layout.items()}

    timing = {"first_chunk_s": 0.0, "first_chunk_rows": 0}
    t_start = time.perf_counter()
    bar = tqdm(total=e * t_len, desc=desc, unit="step", unit_scale=True, disable=not progress,
               smoothing=0.1)

    def store(t0: int, rows) -> None:
        rows = jax.device_get(rows)
        if "_state_rows" in rows:
            qpos, qvel = env.impl.qpos_qvel_f64(types.SimpleNamespace(rows=rows.pop("_state_rows")))
            rows["infos/qpos"], rows["infos/qvel"] = qpos, qvel
        n = min(chunk, t_len - t0)
        for k, v in rows.items():
            buf[k][:, t0 : t0 + n] = np.swapaxes(np.asarray(v)[:n], 0, 1)
        if not timing["first_chunk_rows"]:
            timing["first_chunk_s"] = time.perf_counter() - t_start
            timing["first_chunk_rows"] = e * n
        bar.update(e * n)

    try:
        pending = None
        for c in range(n_chunks):
            t0 = c * chunk
            state, rows = fn(state, params, act_key, jnp.int32(t0))
            if pending is not None:
                store(*pending)
            pending = (t0, rows)
            if c == 0:  # the first call (compilation included) is timed on its own
                store(*pending)
                pending = None
        if pending is not None:
            store(*pending)
    finally:
        bar.close()
    timing["collect_s"] = time.perf_counter() - t_start
    timing["collected_rows"] = e * t_len

    done = buf["terminals"] | buf["truncated"]  # [E, T]
    complete = t_len - np.argmax(done[:, ::-1], axis=1)  # rows of each stream's complete episodes
    keep = np.concatenate([i * t_len + np.arange(c) for i, c in enumerate(complete)])[:size]
    flat = {k: v.reshape((e * t_len,) + v.shape[2:])[keep] for k, v in buf.items()}
    timeouts = flat.pop("truncated")
    timeouts[-1] |= ~flat["terminals"][-1]  # the last episode is cut at `size` rows
    flat["timeouts"] = timeouts
    return flat, timing


