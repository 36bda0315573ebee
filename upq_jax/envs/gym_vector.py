"""A gymnasium `VectorEnv` over upq_jax's batched gym-exact envs: numpy in and out.

``GymVectorEnv("hopper", num_envs=8)`` steps all envs in one call of the jitted `Env.step`
(by default the C MuJoCo backend: trajectories bit for bit gymnasium's Hopper-v4, observations
and rewards rounded once to float32). Spaces: observations ``Box(-inf, inf, (obs_dim,),
float32)``, actions ``Box(-1, 1, (action_dim,), float32)``, batched as gymnasium batches them.

Autoreset (``metadata["autoreset_mode"]``): ``NEXT_STEP`` (gymnasium's default) returns an
episode's last observation with its termination or truncation; the next `step` then returns the
new episode's first observation with reward 0, both flags False and that env's action ignored.
``SAME_STEP`` returns the new episode's first observation at once and the last one in
``info["final_obs"]`` (masked by ``info["_final_obs"]``). Episodes are truncated after
`max_episode_steps` (1000, as gymnasium's v4 envs).

``reset(seed=s)`` draws every env's start state from one JAX key (gymnasium's reset noise);
``reset(options={"qpos": ..., "qvel": ...})`` starts the envs exactly there ([num_envs, nq] /
[num_envs, nv], float64 kept exact with the mujoco backend).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from upq_jax.envs.core import DEFAULT_BACKEND, Env, EnvState, make_env


@functools.cache
def _programs(env: Env):
    """(reset, reset_to, step) jitted once per Env."""

    def step(state: EnvState, action, waiting):
        """`waiting` [B]: envs whose episode ended at the previous step (NEXT_STEP mode): they
        are held at their new episode's start (`Env.step`'s `active`), reported with reward 0."""
        new, tr = env.step(state, action, active=~waiting)
        obs = jnp.where(waiting[:, None], state.obs, tr.next_obs)
        return new, obs, new.obs, tr.reward, tr.terminated, tr.truncated

    return (jax.jit(env.reset, static_argnums=1), env.reset_to, jax.jit(step))


class GymVectorEnv(VectorEnv):
    """`num_envs` copies of a gym-exact env (name: hopper, walker2d, halfcheetah or a task) as a
    gymnasium `VectorEnv`; `options` go to `make_env` (e.g. nthread, or the mjx backend's)."""

    def __init__(self, name: str, num_envs: int, backend: str = DEFAULT_BACKEND,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, max_episode_steps: int = 1000,
                 **options):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NextStep or SameStep, got {mode.value}")
        self.env = make_env(name, backend, max_episode_steps=max_episode_steps, **options)
        self.num_envs = int(num_envs)
        self.metadata = {"autoreset_mode": mode, "render_modes": []}
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (self.env.obs_dim,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (self.env.action_dim,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._reset, self._reset_to, self._step = _programs(self.env)
        self._state: EnvState | None = None
        self._waiting = np.zeros(self.num_envs, bool)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """-> (obs [num_envs, obs_dim] float32, {}); see the module docstring for seed and options."""
        if seed is not None and not isinstance(seed, int | np.integer):
            raise ValueError(f"seed must be one int (every env's start state derives from it), got {seed!r}")
        super().reset(seed=seed)
        key = jax.random.key(int(self.np_random.integers(2**31)))
        options = dict(options or {})
        unknown = set(options) - {"qpos", "qvel"}
        if unknown or len(options) == 1:
            raise ValueError(f"reset options are qpos and qvel together, got {sorted(options)}")
        if options:
            qpos, qvel = np.asarray(options["qpos"]), np.asarray(options["qvel"])
            want = ((self.num_envs, self.env.nq), (self.num_envs, self.env.nv))
            if (qpos.shape, qvel.shape) != want:
                raise ValueError(f"qpos, qvel must have shapes {want}, got {(qpos.shape, qvel.shape)}")
            self._state = self._reset_to(qpos, qvel, key)
        else:
            self._state = self._reset(key, self.num_envs)
        self._waiting[:] = False
        return np.array(self._state.obs), {}

    def step(self, actions):
        """actions [num_envs, action_dim] in [-1, 1] -> (obs, rewards, terminations, truncations, infos)."""
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, np.float32)
        if actions.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {actions.shape}")
        self._state, obs, first, reward, term, trunc = self._step(self._state, actions, self._waiting)
        obs, reward, term, trunc = (np.array(x) for x in (obs, reward, term, trunc))
        reward = reward.astype(np.float64)
        done = term | trunc
        infos: dict[str, Any] = {}
        if self.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP:
            self._waiting = done
        elif done.any():  # SAME_STEP: the new episodes' first observations now, the last ones in info
            final = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = obs[i]
            obs = np.array(first)
            infos = {"final_obs": final, "_final_obs": done.copy(), "final_info": {}, "_final_info": done.copy()}
        return obs, reward, term, trunc, infos
