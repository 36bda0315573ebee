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
    _, ret, length, _ = rollout_steps(env, act_fn, params, rollout_init(state), env.max_episode_steps)
    return ret, length


def rollout_init(state) -> tuple:
    """The carry of a rollout from fresh episodes `state` [E]: (state, returns [E], lengths [E],
    alive [E]); `rollout_tally` advances it, `rollout_steps` plays it on."""
    n = state.obs.shape[0]
    return state, jnp.zeros((n,), jnp.float32), jnp.zeros((n,), jnp.int32), jnp.ones((n,), bool)


def rollout_tally(carry: tuple, state, tr) -> tuple:
    """A rollout carry after one env step that gave `state` and Transition `tr`: each episode
    counts from its reset to its first end."""
    _, ret, length, alive = carry
    ret = ret + jnp.where(alive, tr.reward, 0.0)
    length = length + alive.astype(jnp.int32)
    return state, ret, length, alive & ~(tr.terminated | tr.truncated)


def rollout_steps(env, act_fn: Callable, params, carry: tuple, steps: int) -> tuple:
    """`steps` env steps of the policy from a rollout carry (a `lax.scan`); envs whose episode
    has ended are held (`Env.step`'s active: the mujoco backend skips their physics)."""

    def body(carry, _):
        state, tr = env.step(carry[0], act_fn(params, carry[0].obs), carry[3])
        return rollout_tally(carry, state, tr), None

    return jax.lax.scan(body, carry, None, length=steps)[0] if steps else carry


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
