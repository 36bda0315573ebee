"""Pure-JAX backend: MJX (`mujoco.mjx`) on gymnasium's XMLs, vmapped over the batch, float32
(float64 on request, with JAX's x64 mode on: for checking the physics against C MuJoCo)."""

from __future__ import annotations

import contextlib
import copy
import io

import jax
import jax.numpy as jnp

from upq_jax.envs.spec import SPECS, load_model
from upq_jax.envs.versions import MjxVersionError, installed_versions, version_mismatch

if (_mismatch := version_mismatch(*installed_versions())) is not None:
    raise MjxVersionError(_mismatch)

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints a note when warp is absent
    from mujoco import mjx

# Solver defaults (XML: Newton, 100 iterations, 50 line-search): the fewest Newton iterations
# that match the XML solver's accuracy against gymnasium on CPU in float32 (the parity tests'
# settings). One fewer: hopper's 50-step obs error grows from 8e-6 to 5e-4, walker2d's from
# 2e-4 to 2e-2, halfcheetah's one-step error from 5e-4 to 1.0 (in float64 halfcheetah
# converges in 3: 7e-6 over 50 steps, as with 4). Line-search 2 measured the same as 4.
SOLVER_DEFAULTS = {
    "hopper": (4, 4),
    "walker2d": (5, 4),
    "halfcheetah": (4, 4),
}

# On CPU, jaxlib 0.10's batched LAPACK kernels (MJX's Cholesky factorisations and solves) split
# a batch over the intra-op thread pool once it holds >= 2e5 flops (a 9x9 Cholesky: 824
# matrices) and block until it is done, which deadlocks a small pool when independent
# factorisations run at once (seen on 2 cores at batch 990). Chunks of this many envs stay
# below the split; vmapping `step` over extra run axes multiplies the batch again, so there set
# XLA_FLAGS=--xla_cpu_multi_thread_eigen=false before JAX starts.
CPU_CHUNK = 128


def _chunked_vmap(f, chunk: int, *xs):
    """vmap(f)(*xs) over the leading axis [B], in sequential chunks (B padded with its last row)."""
    b = jax.tree.leaves(xs)[0].shape[0]
    n = -(-b // chunk)

    def split(x):
        x = jnp.concatenate([x, jnp.repeat(x[-1:], n * chunk - b, axis=0)])
        return x.reshape((n, chunk) + x.shape[1:])

    ys = jax.lax.map(lambda c: jax.vmap(f)(*c), jax.tree.map(split, xs))
    return jax.tree.map(lambda y: y.reshape((n * chunk,) + y.shape[2:])[:b], ys)


# MJX's "warp" implementation (MuJoCo Warp kernels behind JAX FFI calls; needs warp-lang) pools
# contacts over all worlds of a batch: room for this many per env (hopper, walker2d and
# halfcheetah have 4-8 capsules on a plane, at most 2 contacts each) and constraint rows per env.
WARP_CONTACTS_PER_ENV = 32
WARP_CONSTRAINTS_PER_ENV = 160


class MjxBackend:
    """MJX stepping; `iterations` / `ls_iterations` override the solver (None: SOLVER_DEFAULTS
    for impl "jax"; the XML's solver for impl "warp", whose Newton solver stops each env at the
    XML's tolerance); `dtype` float64 needs JAX's x64 mode (JAX_ENABLE_X64=1) and impl "jax"."""

    name = "mjx"

    def __init__(self, env_name: str, iterations: int | None = None, ls_iterations: int | None = None,
                 dtype=jnp.float32, impl: str = "jax"):
        self.dtype = jnp.dtype(dtype)
        if impl not in ("jax", "warp"):
            raise ValueError(f"unknown MJX impl {impl!r}; valid: jax, warp")
        if impl == "warp":
            from mujoco.mjx import warp as mjx_warp

            if not mjx_warp.WARP_INSTALLED:
                raise ImportError("MJX impl 'warp' needs the warp-lang package (mujoco-mjx 3.17 pins "
                                  "warp-lang==1.18.0); impl 'jax' does not")
        if self.dtype not in (jnp.float32, jnp.float64) or (impl == "warp" and self.dtype != jnp.float32):
            raise ValueError(f"MJX dtype must be float32 or float64 (impl 'warp': float32), got {self.dtype}")
        if self.dtype == jnp.float64 and not jax.config.jax_enable_x64:
            raise ValueError("float64 MJX needs JAX's x64 mode: set JAX_ENABLE_X64=1 before JAX starts")
        self.spec, self.impl = SPECS[env_name], impl
        m = copy.copy(load_model(env_name))
        it, ls = SOLVER_DEFAULTS[env_name] if impl == "jax" else (m.opt.iterations, m.opt.ls_iterations)
        m.opt.iterations = it if iterations is None else iterations
        m.opt.ls_iterations = ls if ls_iterations is None else ls_iterations
        self.iterations, self.ls_iterations = int(m.opt.iterations), int(m.opt.ls_iterations)
        self.nq, self.nv, self.nu = m.nq, m.nv, m.nu
        self.dt = m.opt.timestep * self.spec.frame_skip
        self._mj_model, self._warp_data = m, {}
        self.model = mjx.put_model(m, impl=impl)
        self._data0 = self._make_data(1)
        self.qpos0 = jnp.asarray(m.qpos0, self.dtype)

    def _make_data(self, b: int) -> mjx.Data:
        """One env's mjx.Data at the model's reset; impl "warp" sizes its pools for b envs."""
        if self.impl == "jax":
            return mjx.make_data(self.model)
        if b not in self._warp_data:
            self._warp_data[b] = mjx.make_data(self._mj_model, impl="warp", naconmax=WARP_CONTACTS_PER_ENV * b,
                                               njmax=WARP_CONSTRAINTS_PER_ENV)
        return self._warp_data[b]

    def init(self, qpos, qvel) -> mjx.Data:
        """qpos [B, nq], qvel [B, nv] -> batched mjx.Data at gymnasium's reset (zero warm start)."""
        b = jnp.shape(qpos)[0]
        qpos, qvel = jnp.asarray(qpos, self.dtype), jnp.asarray(qvel, self.dtype)
        if self.impl == "warp":  # vmap keeps the pooled (all-env) fields unbatched
            d0 = self._make_data(b)
            return jax.vmap(lambda q, v: d0.replace(qpos=q, qvel=v))(qpos, qvel)
        data = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), self._data0)
        return data.replace(qpos=qpos, qvel=qvel)

    def reset_where(self, done, data: mjx.Data, qpos, qvel) -> mjx.Data:
        """Envs with done [B] restart from qpos [B, nq], qvel [B, nv]; derived fields are
        recomputed by the next step, so only the integration state is replaced."""
        d0 = self._data0
        sel = lambda new, old: jnp.where(done.reshape(done.shape + (1,) * (old.ndim - 1)), new, old)  # noqa: E731
        return data.replace(
            time=sel(d0.time, data.time),
            qpos=sel(qpos, data.qpos),
            qvel=sel(qvel, data.qvel),
            act=sel(d0.act, data.act),
            qacc_warmstart=sel(d0.qacc_warmstart, data.qacc_warmstart),
        )

    def step(self, data: mjx.Data, action, truncate, qpos0, qvel0, active=None):
        """One env step with auto-reset (see `Env.step`): action [B, A], truncate [B], reset
        state qpos0 [B, nq] / qvel0 [B, nv] -> (data, qpos [B, nq], qvel [B, nv] after the step,
        reward [B], terminated [B], qpos, qvel of the returned data after the auto-reset).
        `active` is accepted for `Env.step`'s held envs, which `Env` restores: a vmapped step
        costs the same for every env, so none is skipped here."""
        new, reward, terminated = self.physics_step(data, action)
        restarted = self.reset_where(terminated | truncate, new, qpos0, qvel0)
        return restarted, new.qpos, new.qvel, reward, terminated, restarted.qpos, restarted.qvel

    def physics_step(self, data: mjx.Data, action):
        """action [B, A] -> (data after frame_skip steps, reward [B], terminated [B]), without the
        auto-reset of `step` (`upq_jax.envs.brax_env` steps through it)."""
        model, n = self.model, self.spec.frame_skip

        def one(d, a):
            d = d.replace(ctrl=a.astype(d.ctrl.dtype))
            return jax.lax.fori_loop(0, n, lambda _, d: mjx.step(model, d), d)

        if self.impl == "jax" and jax.default_backend() == "cpu" and action.shape[0] > CPU_CHUNK:
            new = _chunked_vmap(one, CPU_CHUNK, data, action)
        else:
            new = jax.vmap(one)(data, action)
        reward = self.spec.reward(data.qpos[:, 0], new.qpos[:, 0], action, self.dt)
        terminated = self.spec.terminated(new.qpos, new.qvel)
        return new, reward, terminated

    def qpos_qvel(self, data: mjx.Data):
        return data.qpos, data.qvel
