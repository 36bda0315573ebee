"""Policy evaluation as one jitted rollout: E episodes in parallel, each to its end.

`act_fn(params, obs [E, O]) -> action [E, A]` is a deterministic policy. Everything is pure,
so evaluation of several runs or agents is ``jax.vmap`` over params (and keys).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp


def episode_returns(
    env, act_fn: Callable, params, key: jax.Array, num_episodes: int
) -> tuple[jax.Array, jax.Array]:
    """Run `num_episodes` fresh episodes to termination or the time limit.

    Returns (returns [E] float32, lengths [E] int32); each episode is counted once, from its
    reset to its first end (the auto-reset episodes that follow are ignored).
    """
    return rollout_returns(env, act_fn, params, env.reset(key, num_episodes))


def rollout_returns(env, act_fn: Callable, params, state) -> tuple[jax.Array, jax.Array]:
    """`episode_returns` from given fresh episodes: an `EnvState` [E] -> (returns [E], lengths [E])."""
    num_episodes = state.obs.shape[0]

    def body(carry, _):
        state, ret, length, alive = carry
        action = act_fn(params, state.obs)
        state, tr = env.step(state, action)
        ret = ret + jnp.where(alive, tr.reward, 0.0)
        length = length + alive.astype(jnp.int32)
        alive = alive & ~(tr.terminated | tr.truncated)
        return (state, ret, length, alive), None

    init = (
        state,
        jnp.zeros((num_episodes,), jnp.float32),
        jnp.zeros((num_episodes,), jnp.int32),
        jnp.ones((num_episodes,), bool),
    )
    (_, ret, length, _), _ = jax.lax.scan(body, init, None, length=env.max_episode_steps)
    return ret, length


def many_episode_returns(env, act_fn: Callable, params, keys: jax.Array, num_episodes: int) -> jax.Array:
    """`episode_returns` for R parameter sets at once: params leaves ``[R, ...]``, keys ``[R]``
    -> returns ``[R, E]`` (all R x E episodes step together in one batched env)."""
    ret, _ = jax.vmap(episode_returns, in_axes=(None, None, 0, 0, None))(env, act_fn, params, keys, num_episodes)
    return ret


def on_host(fn: Callable, *args):
    """``fn(*args)`` with the arguments copied to the host CPU, so that a jitted `fn` runs there
    (asynchronously dispatched). With the C MuJoCo backend no step of an evaluation then touches
    the accelerator, and a worker thread can run it while the accelerator trains."""
    return fn(*jax.device_put(args, jax.devices("cpu")[0]))
