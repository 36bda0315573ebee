"""Exact backend: C MuJoCo (`mujoco.batch.Batch`, threaded) stepped from JAX by `jax.pure_callback`.

The physics pytree carries each environment's full ``mjSTATE_INTEGRATION`` row (time, qpos,
qvel, qacc_warmstart, ctrl, ...) in float64, stored as its raw bits (uint32 pairs) so that JAX
without x64 transports it untouched: trajectories are bit-for-bit gymnasium's. Rewards and
terminations are evaluated on the host in float64 with gymnasium's formulas (`EnvSpec`).
`step` is one callback; `step_begin` / `step_end` split it in two around device work (the
physics runs on a worker thread in between).
"""

from __future__ import annotations

import itertools
import math
import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import batch as mj_batch

from upq_jax.envs.spec import SPECS, load_model

_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION


@struct.dataclass
class MujocoPhysics:
    """rows [B, nstate, 2] uint32 (float64 bits, LE) · qpos [B, nq] / qvel [B, nv] f32."""

    rows: jax.Array
    qpos: jax.Array
    qvel: jax.Array


def f32_to_f64_bits(x: jax.Array) -> jax.Array:
    """Exact float32 -> float64 with integer ops: [...] -> uint32 [..., 2] (lo, hi words)."""
    b = jax.lax.bitcast_convert_type(jnp.asarray(x, jnp.float32), jnp.uint32)
    sign = b & jnp.uint32(0x80000000)
    exp = (b >> 23) & jnp.uint32(0xFF)
    mant = b & jnp.uint32(0x7FFFFF)
    # subnormals: normalise the mantissa (p = index of its top bit, 0..22)
    p = jnp.uint32(31) - jax.lax.clz(jnp.maximum(mant, jnp.uint32(1)))
    sub = (exp == 0) & (mant != 0)
    frac = jnp.where(sub, (mant << (jnp.uint32(23) - p)) & jnp.uint32(0x7FFFFF), mant)
    exp64 = jnp.where(
        exp == 0xFF,
        jnp.uint32(0x7FF),
        jnp.where(sub, p + jnp.uint32(1023 - 149), exp + jnp.uint32(1023 - 127)),
    )
    exp64 = jnp.where((exp == 0) & (mant == 0), jnp.uint32(0), exp64)
    hi = sign | (exp64 << 20) | (frac >> 3)
    lo = (frac & jnp.uint32(7)) << 29
    return jnp.stack([lo, hi], axis=-1)


def _f64_bits(x, shape) -> jax.Array:
    """Host float64 numpy arrays keep their exact bits; anything else goes through float32."""
    if isinstance(x, np.ndarray) and x.dtype == np.float64:
        x = np.ascontiguousarray(np.broadcast_to(x, shape))
        return jnp.asarray(x.view(np.uint32).reshape(shape + (2,)))
    return f32_to_f64_bits(jnp.broadcast_to(jnp.asarray(x, jnp.float32), shape))


def rows_to_f64(rows) -> np.ndarray:
    """Host helper: rows uint32 [..., n, 2] -> float64 [..., n]."""
    rows = np.ascontiguousarray(np.asarray(rows, np.uint32))
    return rows.view(np.float64).reshape(rows.shape[:-1])


class MujocoBackend:
    """Batched C MuJoCo behind a pure callback.

    `nthread` None picks, per batch size B, the fastest thread count on this host (see
    `_fastest_batch`); results are bit-identical at any thread count.
    """

    name = "mujoco"

    def __init__(self, env_name: str, nthread: int | None = None):
        self.spec = SPECS[env_name]
        self.model = load_model(env_name)
        m = self.model
        self.nq, self.nv, self.nu = m.nq, m.nv, m.nu
        self.dt = m.opt.timestep * self.spec.frame_skip
        self.nthread = nthread
        self.nstate = mujoco.mj_stateSize(m, _INTEGRATION)
        row = np.empty(self.nstate)
        mujoco.mj_getState(m, mujoco.MjData(m), row, _INTEGRATION)
        self._row0_f64 = row  # the reset state row (host auto-resets copy it)
        self._row0 = row.view(np.uint32).reshape(self.nstate, 2)
        # state layout is in mjtState bit order: a component starts after all lower bits
        off = lambda bit: mujoco.mj_stateSize(m, int(bit) - 1)  # noqa: E731
        self._qpos_off = off(mujoco.mjtState.mjSTATE_QPOS)
        self._qvel_off = off(mujoco.mjtState.mjSTATE_QVEL)
        self.qpos0 = jnp.asarray(m.qpos0, jnp.float32)
        self._batches: dict[int, tuple[mj_batch.Batch, threading.Lock]] = {}
        self._lock = threading.Lock()
        self._worker: ThreadPoolExecutor | None = None  # runs `step_begin`'s host work
        self._pending: dict[int, Future] = {}
        self._tickets = itertools.count()

    # ---- JAX side -------------------------------------------------------------------------
    def init(self, qpos, qvel) -> MujocoPhysics:
        """qpos [B, nq], qvel [B, nv] (host float64 kept exact) -> physics at gymnasium's reset."""
        b = np.shape(qpos)[0]
        rows = jnp.broadcast_to(jnp.asarray(self._row0), (b, self.nstate, 2))
        rows = rows.at[:, self._qpos_off : self._qpos_off + self.nq].set(_f64_bits(qpos, (b, self.nq)))
        rows = rows.at[:, self._qvel_off : self._qvel_off + self.nv].set(_f64_bits(qvel, (b, self.nv)))
        return MujocoPhysics(
            rows=rows,
            qpos=jnp.asarray(qpos, jnp.float32),
            qvel=jnp.asarray(qvel, jnp.float32),
        )

    def step(self, physics: MujocoPhysics, action, truncate, qpos0, qvel0, active=None):
        """One env step with auto-reset, all on the host in one callback (see `Env.step`).

        action [B, A]; truncate [B] (the time limit ends the episode at this step); qpos0
        [B, nq] / qvel0 [B, nv] the start state for envs whose episode ends; active [B] (None:
        all) the envs to step, the others' physics is skipped. Returns (physics, qpos [B, nq],
        qvel [B, nv] after the step, reward [B], terminated [B], qpos, qvel of the physics
        returned, i.e. restarted where the episode ended).
        """
        operand = self._operand(physics, action, truncate, qpos0, qvel0, active)
        return self._unpack(jax.pure_callback(self._host_step, self._out_shapes(action.shape[0]), operand,
                                              vmap_method="broadcast_all"))

    def step_begin(self, physics: MujocoPhysics, action, truncate, qpos0, qvel0, active=None) -> jax.Array:
        """`step`'s host work started on a worker thread: its callback returns at once with a
        ticket [B] (int32) for `step_end`, so device work ordered between the two runs while the
        host steps the physics."""
        operand = self._operand(physics, action, truncate, qpos0, qvel0, active)
        ticket = jax.ShapeDtypeStruct(operand.shape[:1], jnp.int32)
        return jax.pure_callback(self._host_begin, ticket, operand, vmap_method="broadcast_all")

    def step_end(self, ticket: jax.Array):
        """`step`'s result for a `step_begin` ticket [B] (waits for the host's work)."""
        return self._unpack(jax.pure_callback(self._host_end, self._out_shapes(ticket.shape[0]), ticket,
                                              vmap_method="broadcast_all"))

    def _operand(self, physics: MujocoPhysics, action, truncate, qpos0, qvel0, active=None) -> jax.Array:
        """One operand (the rows, then the float32 bits of action, a flag, qpos0, qvel0; the flag
        is 1 for truncate, 2 for a held env, else 0): the callback converts each operand into a
        jax Array before it runs, which costs more per operand than the copy."""
        b = action.shape[0]
        flag = truncate.astype(jnp.float32) if active is None else jnp.where(active, truncate.astype(jnp.float32), 2.0)
        packed_in = jnp.concatenate([action, flag[:, None], qpos0, qvel0], axis=1)
        return jnp.concatenate([physics.rows.reshape(b, -1), jax.lax.bitcast_convert_type(packed_in, jnp.uint32)],
                               axis=1)

    def _out_shapes(self, b: int):
        return (jax.ShapeDtypeStruct((b, self.nstate, 2), jnp.uint32),
                jax.ShapeDtypeStruct((b, 2 * (self.nq + self.nv) + 2), jnp.float32))

    def _unpack(self, result):
        rows, out = result
        nq, nv = self.nq, self.nv
        qpos, qvel = out[:, :nq], out[:, nq : nq + nv]
        reward, terminated = out[:, nq + nv], out[:, nq + nv + 1] > 0.5
        cur_q, cur_v = out[:, nq + nv + 2 : 2 * nq + nv + 2], out[:, 2 * nq + nv + 2 :]
        return MujocoPhysics(rows, cur_q, cur_v), qpos, qvel, reward, terminated, cur_q, cur_v

    def qpos_qvel(self, physics: MujocoPhysics):
        return physics.qpos, physics.qvel

    def qpos_qvel_f64(self, physics: MujocoPhysics) -> tuple[np.ndarray, np.ndarray]:
        """Host helper: the exact float64 qpos [..., nq], qvel [..., nv]."""
        rows = rows_to_f64(physics.rows)
        return (
            rows[..., self._qpos_off : self._qpos_off + self.nq],
            rows[..., self._qvel_off : self._qvel_off + self.nv],
        )

    def threads(self, n: int) -> int | None:
        """Threads stepping a batch of n simulations (None before the first step of that size)."""
        with self._lock:
            return self._batches[n][0].nthread if n in self._batches else None

    # ---- host side ------------------------------------------------------------------------
    def replay(self, actions: np.ndarray, starts: np.ndarray, start_qpos: np.ndarray, start_qvel: np.ndarray,
               max_episode_steps: int = 1000) -> dict[str, np.ndarray]:
        """Re-simulate one env's stream of T steps on the host, bit for bit as `Env.step` made it.

        actions [T, A] (the exact actions taken) · starts [E] int (the steps at which episodes
        began, increasing, starts[0] = 0) · start_qpos [E, nq] / start_qvel [E, nv] float32 (each
        episode's start state, as `Env.qpos_qvel` gave it). Each episode plays until the next start;
        one that ends (termination or time limit) anywhere else means the stream was not made by
        these physics, and raises ValueError. Returns D4RL raw rows [T]: observations, actions,
        next_observations, rewards, terminals, timeouts (the time limit, or the cut before a start
        that is not an episode's end) and infos/qpos, infos/qvel (float64, before each step).
        """
        actions = np.asarray(actions, np.float32)
        t_len, nq, nv = len(actions), self.nq, self.nv
        starts = np.asarray(starts, np.int64)
        if not len(starts) or starts[0] != 0 or np.any(np.diff(starts) <= 0) or starts[-1] >= t_len:
            raise ValueError(f"starts must increase from 0 and stay below {t_len} steps, got {starts[:5]}...")
        ends = np.append(starts[1:], t_len)
        qs, vs = slice(self._qpos_off, self._qpos_off + nq), slice(self._qvel_off, self._qvel_off + nv)
        o = nq - 1 + nv
        rows = {"observations": np.empty((t_len, o), np.float32), "actions": actions,
                "next_observations": np.empty((t_len, o), np.float32), "rewards": np.empty(t_len, np.float32),
                "terminals": np.zeros(t_len, bool), "timeouts": np.zeros(t_len, bool),
                "infos/qpos": np.empty((t_len, nq)), "infos/qvel": np.empty((t_len, nv))}
        no_reset = np.zeros(nq + nv, np.float32)  # a done step's restart is the next episode's start
        for e, (a, b) in enumerate(zip(starts, ends, strict=True)):
            state = self._row0_f64.copy()
            state[qs], state[vs] = start_qpos[e], start_qvel[e]
            for t in range(a, b):
                limit = t - a + 1 >= max_episode_steps
                packed = np.concatenate([actions[t], [np.float32(limit)], no_reset]).astype(np.float32)
                operand = np.concatenate([state.view(np.uint32), packed.view(np.uint32)])
                before = state
                new_rows, out = self._host_step(operand)
                state = rows_to_f64(new_rows)
                qpos, qvel, rew, term = out[:nq], out[nq : nq + nv], out[nq + nv], out[nq + nv + 1] > 0.5
                rows["infos/qpos"][t], rows["infos/qvel"][t] = before[qs], before[vs]
                rows["observations"][t] = self.spec.obs(before[qs].astype(np.float32),
                                                        before[vs].astype(np.float32), np)
                rows["next_observations"][t] = self.spec.obs(qpos, qvel, np)
                rows["rewards"][t], rows["terminals"][t] = rew, term
                if (term or limit) and t != b - 1:
                    raise ValueError(f"the re-simulated episode {e} ended at step {t}, the recorded one at "
                                     f"{b - 1}: the stream was not made by these physics")
            rows["timeouts"][b - 1] = not rows["terminals"][b - 1]
        return rows

    def _batch(self, n: int) -> tuple[mj_batch.Batch, threading.Lock]:
        with self._lock:
            if n not in self._batches:
                batch = (mj_batch.Batch(self.model, nsim=n, nthread=min(self.nthread, n)) if self.nthread
                         else self._fastest_batch(n))
                self._batches[n] = (batch, threading.Lock())
            return self._batches[n]

    def _fastest_batch(self, n: int, steps: int = 4) -> mj_batch.Batch:
        """The Batch of n simulations on 1, 2, 4, ... threads (up to min(cpus, n)) that steps
        fastest: `steps` env steps from the reset state, best of three tries each. Thread
        wake-ups cost more than they save on small batches, by an amount that depends on the
        host. Every call overwrites the state, so the timing steps leave nothing behind."""
        best = (math.inf, None)
        for c in sorted({min(2**i, n, os.cpu_count() or 1) for i in range(16)}):
            b = mj_batch.Batch(self.model, nsim=n, nthread=c)
            b.state[:] = self._row0_f64
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                for _ in range(steps):
                    b.step(nstep=self.spec.frame_skip)
                times.append(time.perf_counter() - t0)
            if min(times) < best[0]:
                best = (min(times), b)
        return best[1]

    def _host_begin(self, operand):
        """Start `_host_step` on the worker thread; -> ticket [...] (int32, `_host_end`'s key).
        The operand is copied first: its buffer belongs to the runtime once the callback returns."""
        operand = np.array(operand)
        with self._lock:
            ticket = next(self._tickets)
            if self._worker is None:
                self._worker = ThreadPoolExecutor(1, thread_name_prefix="mujoco-step")
            self._pending[ticket] = self._worker.submit(self._host_step, operand)
        return np.full(operand.shape[:-1], ticket, np.int32)

    def _host_end(self, ticket):
        """The result of the `_host_begin` whose ticket [...] this is (waits for it)."""
        with self._lock:
            pending = self._pending.pop(int(np.asarray(ticket).flat[0]))
        return pending.result()

    def _host_step(self, operand):
        """operand uint32 [..., 2 nstate + A + 1 + nq + nv]: the state rows [nstate, 2], then the
        float32 bits of (action, flag, reset qpos, reset qvel; `_operand`) -> (rows [..., nstate, 2],
        f32 [..., 2 (nq + nv) + 2]: qpos, qvel, reward, terminated, then qpos, qvel after the
        auto-reset). The callback passes a jax Array: it becomes a numpy view first, so that no
        numpy call below dispatches a JAX op."""
        operand = np.asarray(operand)
        rows, packed = operand[..., : 2 * self.nstate], operand[..., 2 * self.nstate :].view(np.float32)
        lead = packed.shape[:-1]
        n, nq, nv, nu = math.prod(lead), self.nq, self.nv, self.nu
        rows = rows_to_f64(rows.reshape(n, self.nstate, 2))
        packed = packed.reshape(n, -1)
        action, flag = packed[:, :nu], packed[:, nu]
        truncate, held = (flag > 0.5) & (flag < 1.5), flag > 1.5
        qs, vs = (
            slice(self._qpos_off, self._qpos_off + nq),
            slice(self._qvel_off, self._qvel_off + nv),
        )
        batch, lock = self._batch(n)
        with lock:
            batch.state[:] = rows
            batch.ctrl[:] = action
            batch.step(ids=np.flatnonzero(~held) if held.any() else None, nstep=self.spec.frame_skip)
            new = batch.state.copy()
        qpos, qvel = new[:, qs], new[:, vs]
        reward = self.spec.reward(rows[:, qs][:, 0], qpos[:, 0], action, self.dt, np)
        terminated = self.spec.terminated(qpos, qvel, np)
        out = np.empty((n, 2 * (nq + nv) + 2), np.float32)
        out[:, :nq], out[:, nq : nq + nv] = qpos, qvel
        out[:, nq + nv], out[:, nq + nv + 1] = reward, terminated
        done = (terminated | truncate) & ~held
        if done.any():  # restart from the given float32 state, made float64 exactly
            fresh = np.broadcast_to(self._row0_f64, (int(done.sum()), self.nstate)).copy()
            fresh[:, qs] = packed[done, nu + 1 : nu + 1 + nq]
            fresh[:, vs] = packed[done, nu + 1 + nq :]
            new[done] = fresh
        out[:, nq + nv + 2 : 2 * nq + nv + 2], out[:, 2 * nq + nv + 2 :] = new[:, qs], new[:, vs]
        return new.view(np.uint32).reshape(lead + (self.nstate, 2)), out.reshape(lead + out.shape[-1:])
