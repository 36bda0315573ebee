"""Gymnasium v4 (= gym v3) task definitions, written once for numpy (float64) and jax.numpy.

`obs`, `reward` and `terminated` take the array module `xp` so that the exact C MuJoCo
backend evaluates them in float64 on the host exactly as gymnasium does, and the MJX
backend evaluates the same formulas in JAX.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Constants of one environment, as in gymnasium's `*_v4.py` defaults."""

    name: str
    xml: str
    frame_skip: int
    ctrl_cost_weight: float
    healthy_reward: float  # always paid while the episode runs (terminate_when_unhealthy)
    qvel_clip: float | None  # obs clips qvel to [-c, c]
    z_range: tuple[float, float] | None
    angle_range: tuple[float, float] | None
    state_range: tuple[float, float] | None  # bounds on state_vector()[2:] (hopper)
    noise_scale: float
    gaussian_qvel_noise: bool  # halfcheetah: qvel noise is noise_scale * N(0, 1)
    forward_reward_weight: float = 1.0

    @property
    def can_terminate(self) -> bool:
        """Whether an episode can end before the time limit (an unhealthy state terminates it)."""
        return any(r is not None for r in (self.z_range, self.angle_range, self.state_range))

    def obs(self, qpos, qvel, xp=jnp):
        """qpos [..., nq], qvel [..., nv] -> obs [..., nq - 1 + nv] (x position dropped)."""
        if self.qvel_clip is not None:
            qvel = xp.clip(qvel, -self.qvel_clip, self.qvel_clip)
        return xp.concatenate([qpos[..., 1:], qvel], axis=-1)

    def reward(self, x_before, x_after, action, dt: float, xp=jnp):
        """x_before, x_after [...], action [..., A] -> reward [...] (gymnasium's op order)."""
        x_velocity = (x_after - x_before) / dt
        ctrl_cost = self.ctrl_cost_weight * xp.sum(xp.square(action), axis=-1)
        return (self.forward_reward_weight * x_velocity + self.healthy_reward) - ctrl_cost

    def terminated(self, qpos, qvel, xp=jnp):
        """qpos [..., nq], qvel [..., nv] -> bool [...]: not healthy (strict inequalities)."""
        healthy = xp.ones(qpos.shape[:-1], dtype=bool)
        if self.z_range is not None:
            z = qpos[..., 1]
            healthy = healthy & (self.z_range[0] < z) & (z < self.z_range[1])
        if self.angle_range is not None:
            a = qpos[..., 2]
            healthy = healthy & (self.angle_range[0] < a) & (a < self.angle_range[1])
        if self.state_range is not None:
            s = xp.concatenate([qpos[..., 2:], qvel], axis=-1)
            lo, hi = self.state_range
            healthy = healthy & xp.all((lo < s) & (s < hi), axis=-1)
        return ~healthy

    def sample_init(self, key, qpos0, nv: int):
        """key -> (qpos [nq], qvel [nv]) float32: gymnasium's `reset_model` noise around qpos0."""
        kq, kv = jax.random.split(key)
        s = self.noise_scale
        qpos = qpos0 + jax.random.uniform(kq, qpos0.shape, jnp.float32, -s, s)
        if self.gaussian_qvel_noise:
            qvel = s * jax.random.normal(kv, (nv,), jnp.float32)
        else:
            qvel = jax.random.uniform(kv, (nv,), jnp.float32, -s, s)
        return qpos, qvel


SPECS = {
    "hopper": EnvSpec(
        name="hopper",
        xml="hopper.xml",
        frame_skip=4,
        ctrl_cost_weight=1e-3,
        healthy_reward=1.0,
        qvel_clip=10.0,
        z_range=(0.7, float("inf")),
        angle_range=(-0.2, 0.2),
        state_range=(-100.0, 100.0),
        noise_scale=5e-3,
        gaussian_qvel_noise=False,
    ),
    "walker2d": EnvSpec(
        name="walker2d",
        xml="walker2d.xml",
        frame_skip=4,
        ctrl_cost_weight=1e-3,
        healthy_reward=1.0,
        qvel_clip=10.0,
        z_range=(0.8, 2.0),
        angle_range=(-1.0, 1.0),
        state_range=None,
        noise_scale=5e-3,
        gaussian_qvel_noise=False,
    ),
    "halfcheetah": EnvSpec(
        name="halfcheetah",
        xml="half_cheetah.xml",
        frame_skip=5,
        ctrl_cost_weight=0.1,
        healthy_reward=0.0,
        qvel_clip=None,
        z_range=None,
        angle_range=None,
        state_range=None,
        noise_scale=0.1,
        gaussian_qvel_noise=True,
    ),
}


def xml_path(spec: EnvSpec) -> Path:
    """The XML shipped with the installed gymnasium (never copied into this repo)."""
    import gymnasium.envs.mujoco as gm

    return Path(gm.__file__).parent / "assets" / spec.xml


@functools.cache
def load_model(name: str) -> mujoco.MjModel:
    """The C MjModel of gymnasium's XML, cached per name (shared: copy it before editing)."""
    return mujoco.MjModel.from_xml_path(str(xml_path(SPECS[name])))
