"""A brax `envs.Env` over the gym-exact MJX envs (optional: the `brax` extra, brax 0.14.2).

``BraxEnv("hopper")`` is one unbatched env in brax's API: ``reset(rng) -> State`` and
``step(state, action) -> State``, pure and jittable, with ``pipeline_state`` the env's
``mjx.Data``, gymnasium v4's observation, reward and termination (``done`` = unhealthy), the
physics of upq_jax's mjx backend (`upq_jax.envs.mjx_backend`, its solver settings). It neither
truncates nor resets by itself, as brax's own envs: brax's wrappers do, e.g.
``brax.envs.wrappers.training.wrap(env, episode_length=1000)`` (VmapWrapper, EpisodeWrapper
for the time limit, AutoResetWrapper, which restarts an env from its first state rather than
from fresh noise as `upq_jax.envs.Env` does). On CPU, vmapping over thousands of envs needs
``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false`` (see `mjx_backend.CPU_CHUNK`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from upq_jax.envs.core import make_env

try:
    from brax.envs.base import Env as _BraxEnv
    from brax.envs.base import State
except ImportError:
    raise ImportError('upq_jax.envs.brax_env needs brax: pip install "upq_jax[brax]" '
                      '(from a checkout: pip install -e ".[brax]")') from None


def _one(tree):
    """A single env's pytree -> a batch of one (the backend steps batches)."""
    return jax.tree.map(lambda x: x[None], tree)


def _first(tree):
    return jax.tree.map(lambda x: x[0], tree)


class BraxEnv(_BraxEnv):
    """Hopper / Walker2d / HalfCheetah (or a task name) as a brax Env; `options` go to the mjx
    backend (iterations, ls_iterations, dtype; impl "jax" only: "warp" pools its data over a batch)."""

    def __init__(self, name: str, **options):
        if options.get("impl", "jax") != "jax":
            raise ValueError(f"BraxEnv needs MJX impl 'jax' (brax vmaps single envs), got {options['impl']!r}")
        self._env = make_env(name, "mjx", **options)

    def reset(self, rng: jax.Array) -> State:
        """rng (a PRNG key, typed or raw uint32 [2]) -> the first state of an episode (gymnasium's reset noise)."""
        env, impl = self._env, self._env.impl
        if not jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
            rng = jax.random.wrap_key_data(rng)
        qpos, qvel = env.spec.sample_init(rng, impl.qpos0, env.nv)
        data = _first(impl.init(qpos[None], qvel[None]))
        zero = jnp.zeros((), data.qpos.dtype)
        return State(pipeline_state=data, obs=env.spec.obs(data.qpos, data.qvel), reward=zero, done=zero)

    def step(self, state: State, action: jax.Array) -> State:
        """action [action_dim] in [-1, 1] -> the next state; done = 1 where the env became unhealthy."""
        new, reward, terminated = self._env.impl.physics_step(_one(state.pipeline_state),
                                                              jnp.asarray(action, jnp.float32)[None])
        new = _first(new)
        return state.replace(pipeline_state=new, obs=self._env.spec.obs(new.qpos, new.qvel),
                             reward=reward[0].astype(state.reward.dtype), done=terminated[0].astype(state.done.dtype))

    @property
    def observation_size(self) -> int:
        return self._env.obs_dim

    @property
    def action_size(self) -> int:
        return self._env.action_dim

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self._env.dt
