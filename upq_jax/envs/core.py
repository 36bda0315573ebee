"""`Env` (pure, jittable reset/step with auto-reset) and `EnvState`, over either backend."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from upq_jax.envs.registry import parse_task
from upq_jax.envs.versions import MjxVersionError
from upq_jax.types import Transition

BACKENDS = ("mjx", "mujoco")
DEFAULT_BACKEND = "mujoco"
"""C MuJoCo: bit-exact with gymnasium, and the fastest at the batch sizes the pipeline steps"""


@struct.dataclass
class EnvState:
    """A batch of B running episodes.

    physics: backend pytree [B, ...] · obs [B, O] f32 · t [B] i32 (steps into the episode) ·
    key [B] per-env PRNG keys (resets) · episode_return [B] f32 / episode_length [B] i32 of the
    running episode · last_return [B] f32 / last_length [B] i32 of the latest finished episode
    (0 before any) · num_episodes [B] i32 finished so far.
    """

    physics: Any
    obs: jax.Array
    t: jax.Array
    key: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    last_return: jax.Array
    last_length: jax.Array
    num_episodes: jax.Array


@struct.dataclass
class PendingStep:
    """A step between `Env.step_begin` and `Env.step_end`: the state and action it started
    from, the envs' next keys, the backend's (truncate [B], reset qpos [B, nq], reset qvel
    [B, nv]) and its output (the mujoco backend's ticket [B], or the mjx step's result)."""

    state: EnvState
    action: jax.Array
    keys: jax.Array
    physics_args: tuple
    physics_out: Any


def _split(keys):
    """Per-env keys [B] -> (next keys [B], subkeys [B])."""
    ks = jax.vmap(jax.random.split)(keys)
    return ks[:, 0], ks[:, 1]


@dataclasses.dataclass(frozen=True)
class Env:
    """Gym-exact Hopper/Walker2d/HalfCheetah (v3 = gymnasium v4); actions in [-1, 1]^A.

    All methods are pure and work under jit, vmap (extra leading axes) and lax.scan.
    """

    name: str
    backend: str
    obs_dim: int
    action_dim: int
    nq: int
    nv: int
    dt: float
    impl: Any = dataclasses.field(repr=False)
    max_episode_steps: int = 1000

    @property
    def spec(self):
        return self.impl.spec

    def _sample_init(self, keys):
        return jax.vmap(lambda k: self.spec.sample_init(k, self.impl.qpos0, self.nv))(keys)

    def _initial(self, physics, keys) -> EnvState:
        qpos, qvel = self.impl.qpos_qvel(physics)
        b = qpos.shape[0]
        zi, zf = jnp.zeros((b,), jnp.int32), jnp.zeros((b,), qpos.dtype)  # float32 but for float64 MJX
        return EnvState(physics, self.spec.obs(qpos, qvel), zi, keys, zf, zi, zf, zi, zi)

    def reset(self, key, num_envs: int) -> EnvState:
        """key -> state of num_envs fresh episodes (gymnasium's reset noise)."""
        keys, sub = _split(jax.random.split(key, num_envs))
        qpos, qvel = self._sample_init(sub)
        return self._initial(self.impl.init(qpos, qvel), keys)

    def reset_to(self, qpos, qvel, key) -> EnvState:
        """Episodes starting exactly at qpos [B, nq], qvel [B, nv] (the mujoco backend keeps host
        float64 numpy input bit-exact outside jit); key seeds later auto-resets."""
        physics = self.impl.init(qpos, qvel)
        return self._initial(physics, jax.random.split(key, jnp.shape(qpos)[0]))

    def step(self, state: EnvState, action, active=None) -> tuple[EnvState, Transition]:
        """action [B, A] -> (state, Transition [B]) with auto-reset.

        The Transition holds the true next_obs; terminated = unhealthy, truncated = time limit
        and not terminated. Finished envs restart from fresh noise drawn from state.key.
        `active` [B] bool (default all): envs that are False are held, their state (keys too)
        unchanged and their transition a zero reward that ends nothing; the mujoco backend skips
        their physics (evaluations hold the envs whose episode has ended).
        """
        pending = self._before(state, action, active)
        return self._after(pending, self.impl.step(state.physics, pending.action, *pending.physics_args))

    def step_begin(self, state: EnvState, action, active=None) -> PendingStep:
        """`step` in two halves: `step_end(step_begin(state, action))` equals `step(state,
        action)`. The mujoco backend's begin starts the physics on a host thread and returns at
        once, so device work ordered between the halves (`jax.lax.optimization_barrier` over
        the pending step and that work's inputs, then over its outputs) runs beside it; the mjx
        backend steps in `step_begin`."""
        pending = self._before(state, action, active)
        begin = getattr(self.impl, "step_begin", self.impl.step)
        return pending.replace(physics_out=begin(state.physics, pending.action, *pending.physics_args))

    def step_end(self, pending: PendingStep) -> tuple[EnvState, Transition]:
        """The (state, Transition) of a `step_begin` (waits for the host's physics)."""
        end = getattr(self.impl, "step_end", lambda out: out)
        return self._after(pending, end(pending.physics_out))

    def _before(self, state: EnvState, action, active=None) -> PendingStep:
        action = jnp.asarray(action, jnp.float32)
        at_limit = state.t + 1 >= self.max_episode_steps
        keys, sub = _split(state.key)
        q0, v0 = self._sample_init(sub)
        if active is None:
            return PendingStep(state, action, keys, (at_limit, q0, v0), None)
        active = jnp.asarray(active, bool)
        return PendingStep(state, action, keys, (at_limit & active, q0, v0, active), None)

    def _after(self, pending: PendingStep, physics_out) -> tuple[EnvState, Transition]:
        state, action = pending.state, pending.action
        physics, qpos, qvel, reward, terminated, cur_q, cur_v = physics_out
        t = state.t + 1
        at_limit = pending.physics_args[0]
        next_obs = self.spec.obs(qpos, qvel)
        truncated = at_limit & ~terminated
        done = terminated | at_limit
        ep_return = state.episode_return + reward
        ep_length = state.episode_length + 1
        obs = self.spec.obs(cur_q, cur_v)  # the restarted episode's first obs where done

        zero = lambda x: jnp.where(done, jnp.zeros_like(x), x)  # noqa: E731
        new_state = EnvState(
            physics=physics,
            obs=obs,
            t=zero(t),
            key=pending.keys,
            episode_return=zero(ep_return),
            episode_length=zero(ep_length),
            last_return=jnp.where(done, ep_return, state.last_return),
            last_length=jnp.where(done, ep_length, state.last_length),
            num_episodes=state.num_episodes + done.astype(jnp.int32),
        )
        transition = Transition(
            obs=state.obs,
            action=action,
            reward=reward,
            next_obs=next_obs,
            terminated=terminated,
            truncated=truncated,
        )
        if len(pending.physics_args) == 4:  # held envs keep their state and end nothing
            active = pending.physics_args[3]
            hold = lambda new, old: jnp.where(active.reshape(active.shape + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
            keys = jax.random.wrap_key_data(hold(jax.random.key_data(pending.keys), jax.random.key_data(state.key)))
            new_state = jax.tree.map(hold, new_state.replace(key=None), state.replace(key=None)).replace(key=keys)
            transition = transition.replace(reward=jnp.where(active, reward, 0.0), terminated=terminated & active,
                                            truncated=truncated & active)
        return new_state, transition

    def qpos_qvel(self, state: EnvState):
        """-> (qpos [B, nq], qvel [B, nv]) float32 behind state.obs."""
        return self.impl.qpos_qvel(state.physics)


@functools.cache
def _make(env_name: str, backend: str, max_episode_steps: int, options: tuple) -> Env:
    if backend == "mjx":
        try:
            from upq_jax.envs.mjx_backend import MjxBackend as cls
        except MjxVersionError:
            raise
        except ImportError as e:
            raise ImportError(f"the 'mjx' backend needs the mujoco-mjx package ({e}); "
                              "the 'mujoco' backend (C MuJoCo) does not") from None
    else:
        from upq_jax.envs.mujoco_backend import MujocoBackend as cls
    impl = cls(env_name, **dict(options))
    return Env(
        name=env_name,
        backend=backend,
        obs_dim=impl.nq - 1 + impl.nv,
        action_dim=impl.nu,
        nq=impl.nq,
        nv=impl.nv,
        dt=impl.dt,
        impl=impl,
        max_episode_steps=max_episode_steps,
    )


MAX_EPISODE_STEPS = 1000
"""the tasks' time limit (gym's TimeLimit of Hopper / Walker2d / HalfCheetah-v3, D4RL's episodes)"""


def make_env(name: str, backend: str = DEFAULT_BACKEND, *, max_episode_steps: int = MAX_EPISODE_STEPS,
             **options) -> Env:
    """name: env or task name (see `parse_task`); backend 'mjx' (options: iterations,
    ls_iterations, dtype, impl 'jax' or 'warp') or 'mujoco' (options: nthread). Equal arguments
    give the same Env object."""
    env_name, _ = parse_task(name)
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    return _make(env_name, backend, int(max_episode_steps), tuple(sorted(options.items())))
