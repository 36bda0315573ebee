"""Off2OnRL's balanced replay: the offline dataset, an online ring and exact proportional sampling.

Everything is a pure function of a `ReplayState` pytree with fixed shapes, so it runs inside a
jitted `lax.scan` and vmaps over a runs axis. Indices address the concatenated space
``[offline (M); online ring (C)]``: index ``i < M`` is offline row i, ``i >= M`` is ring slot
``i - M``. The ring fills slots ``0, 1, ...`` in order, so the filled slots are always
``[0, count)`` and the filled indices ``[0, M + count)``.

Priorities (one float32 per index) live in a two-level layout: the concatenated space, padded
with zeros to ``n_blocks * K``, is reshaped into blocks of ``K`` (``priorities [n_blocks, K]``),
and ``block_sums [n_blocks]`` holds each block's sum. A block's sum is recomputed from its
current members whenever one of them is written (never updated by adding deltas), so the
stored sums are a deterministic function of the priorities and cannot drift however many
rewrites happen. Sampling draws a block by the cumulative block sums with one uniform, then a
member of that block by the cumulative sum of its members with an independent uniform. Each
level's error (cumulative-sum rounding and the 2^-23 grid of float32 uniforms) is a few 1e-7
of that level's total, so P(i) = p_i / sum(p) up to ~1e-7 of the total for the block and ~1e-7
of the block's mass for the member. Measured at M + C = 1.25M, K = 256, priorities log-uniform
in [1e-3, 1e3]: every block's probability within 7e-4 relative of exact (median 5e-5).

Cost per call, for batch B, block size K and n_blocks = ceil((M + C) / K):
`sample_prioritized` O(n_blocks + B K); `set_priorities` O(B K + B^2); `add` of k transitions
O(k + K). Zero priorities (empty ring slots, padding) form a suffix of the space; a sampled
index is clipped to the last positive block and member, so float32 cumulative sums that are
not exactly monotone can never land on an empty slot.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
from flax import struct

from upq_jax.types import Transition

SampleMode = Literal["balanced", "uniform", "symmetric", "online"]


@struct.dataclass
class ReplayState:
    """Balanced replay of one run (every leaf gains a leading ``[R]`` when runs are stacked).

    offline: `Transition` [M, ...] · online: `Transition` [C, ...] (the ring) ·
    ptr, count: int32 [] (next ring slot; filled slots) · priorities: float32 [n_blocks, K] ·
    block_sums: float32 [n_blocks] · max_priority: float32 [] (priority of new online data).
    """

    offline: Transition
    online: Transition
    ptr: jax.Array
    count: jax.Array
    priorities: jax.Array
    block_sums: jax.Array
    max_priority: jax.Array

    @property
    def n_offline(self) -> int:
        return self.offline.reward.shape[-1]

    @property
    def capacity(self) -> int:
        return self.online.reward.shape[-1]

    @property
    def block_size(self) -> int:
        return self.priorities.shape[-1]


def _check_transitions(tr: Transition, where: str) -> int:
    if not isinstance(tr, Transition):
        raise ValueError(f"{where} must be a Transition, got {type(tr).__name__}")
    if tr.reward.ndim != 1:
        raise ValueError(f"{where}.reward must be [K], got shape {tuple(tr.reward.shape)}")
    k = tr.reward.shape[0]
    for name in Transition.__dataclass_fields__:
        shape = getattr(tr, name).shape
        if not shape or shape[0] != k:
            raise ValueError(f"{where}.{name} has shape {tuple(shape)}, expected leading axis {k}")
    return k


def init(
    offline: Transition,
    capacity: int = 250_000,
    init_online_fraction: float = 0.5,
    steps_per_epoch: int = 1000,
    block_size: int = 256,
) -> ReplayState:
    """An empty ring of `capacity` slots next to `offline` ([M, ...]); offline priorities 1.

    New online transitions get priority ``M f / ((1 - f) steps_per_epoch)`` (f =
    init_online_fraction), so after one epoch of online data it holds fraction f of the mass.
    block_size is K of the two-level priority layout (see the module docstring for costs).
    An empty offline part (M = 0) serves plain online training with mode "online".
    """
    m = _check_transitions(offline, "offline")
    if capacity < 1 or steps_per_epoch < 1 or block_size < 1:
        raise ValueError(
            f"need capacity, steps_per_epoch, block_size >= 1, got {capacity}, "
            f"{steps_per_epoch}, {block_size}"
        )
    if not 0.0 < init_online_fraction < 1.0:
        raise ValueError(f"init_online_fraction must be in (0, 1), got {init_online_fraction}")
    online = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape[1:], x.dtype), offline)
    n_blocks = -(-(m + capacity) // block_size)
    flat = jnp.zeros((n_blocks * block_size,), jnp.float32).at[:m].set(1.0)
    priorities = flat.reshape(n_blocks, block_size)
    f = init_online_fraction
    return ReplayState(
        offline=jax.tree.map(jnp.asarray, offline),
        online=online,
        ptr=jnp.zeros((), jnp.int32),
        count=jnp.zeros((), jnp.int32),
        priorities=priorities,
        block_sums=jnp.sum(priorities, axis=1),
        max_priority=jnp.asarray(m * f / ((1.0 - f) * steps_per_epoch), jnp.float32),
    )


def _refresh_blocks(priorities: jax.Array, block_sums: jax.Array, blocks: jax.Array) -> jax.Array:
    """Recompute the sums of `blocks` [J] from their members (repeats write equal values)."""
    return block_sums.at[blocks].set(jnp.sum(priorities[blocks], axis=1))


def add(state: ReplayState, transitions: Transition) -> ReplayState:
    """Write `transitions` [k, ...] (k <= C) at the ring pointer, wrapping around.

    The written slots (new or overwritten) get priority `max_priority`.
    """
    k = _check_transitions(transitions, "transitions")
    m, c, kb = state.n_offline, state.capacity, state.block_size
    if k > c:
        raise ValueError(f"cannot add {k} transitions to a ring of capacity {c} at once")
    for name in Transition.__dataclass_fields__:
        got, want = getattr(transitions, name).shape[1:], getattr(state.online, name).shape[1:]
        if got != want:
            raise ValueError(f"transitions.{name} has trailing shape {got}, expected {want}")
    slots = (state.ptr + jnp.arange(k, dtype=jnp.int32)) % c
    online = jax.tree.map(
        lambda buf, x: buf.at[slots].set(x.astype(buf.dtype), unique_indices=True),
        state.online,
        transitions,
    )
    n_blocks = state.priorities.shape[0]
    flat_idx = m + slots
    priorities = state.priorities.at[flat_idx // kb, flat_idx % kb].set(
        state.max_priority, unique_indices=True
    )
    # The writes are two contiguous runs, [m + ptr, ...) and (after a wrap) [m, ...); each spans
    # at most (k - 1) // kb + 2 blocks. Refreshing a block that was not written is harmless.
    span = jnp.arange((k - 1) // kb + 2, dtype=jnp.int32)
    blocks = jnp.concatenate([(m + state.ptr) // kb + span, m // kb + span])
    block_sums = _refresh_blocks(priorities, state.block_sums, jnp.minimum(blocks, n_blocks - 1))
    return state.replace(
        online=online,
        ptr=(state.ptr + k) % c,
        count=jnp.minimum(state.count + k, c),
        priorities=priorities,
        block_sums=block_sums,
    )


def set_priorities(state: ReplayState, indices: jax.Array, values: jax.Array) -> ReplayState:
    """Rewrite priorities at `indices` [B] with `values` [B] (finite, > 0).

    For repeated indices the last occurrence wins. Indices outside the filled space
    ``[0, M + count)`` are ignored. The running max for new online data becomes
    ``max(max_priority, max(values))`` over the valid indices, repeats included (as the
    official code, which writes one index after another).
    """
    if indices.ndim != 1 or values.shape != indices.shape:
        raise ValueError(
            f"indices and values must both be [B], got {indices.shape}, {values.shape}"
        )
    idx = indices.astype(jnp.int32)
    vals = values.astype(jnp.float32)
    b = idx.shape[0]
    order = jnp.arange(b)
    overwritten = jnp.any(
        (idx[:, None] == idx[None, :]) & (order[:, None] < order[None, :]), axis=1
    )
    valid = (idx >= 0) & (idx < state.n_offline + state.count)
    write = valid & ~overwritten
    n_blocks, kb = state.priorities.shape
    blocks = jnp.clip(idx, 0, n_blocks * kb - 1) // kb
    # 2-D scatter (a flat scatter plus reshape makes XLA copy the whole array every step).
    priorities = state.priorities.at[jnp.where(write, blocks, n_blocks), idx % kb].set(
        vals, mode="drop"
    )
    new_max = jnp.max(jnp.where(valid, vals, -jnp.inf), initial=-jnp.inf)
    return state.replace(
        priorities=priorities,
        block_sums=_refresh_blocks(priorities, state.block_sums, blocks),
        max_priority=jnp.maximum(state.max_priority, new_max),
    )


def _last_positive(x: jax.Array) -> jax.Array:
    """Index of the last entry > 0 along the last axis: ``[..., n] -> [...]`` int32."""
    n = x.shape[-1]
    return (n - 1 - jnp.argmax(jnp.flip(x > 0, axis=-1), axis=-1)).astype(jnp.int32)


def gather(state: ReplayState, indices: jax.Array) -> Transition:
    """Transitions at concatenated indices [B] -> `Transition` [B, ...] (no concatenated copy)."""
    m, c = state.n_offline, state.capacity
    offline = jax.tree.map(lambda x: x[jnp.clip(indices, 0, m - 1)], state.offline)
    online = jax.tree.map(lambda x: x[jnp.clip(indices - m, 0, c - 1)], state.online)

    def select(a, b):
        mask = (indices < m).reshape(indices.shape + (1,) * (a.ndim - indices.ndim))
        return jnp.where(mask, a, b)

    return jax.tree.map(select, offline, online)


def sample_prioritized(
    state: ReplayState, key: jax.Array, batch_size: int
) -> tuple[Transition, jax.Array]:
    """B indices with P(i) = p_i / sum(p), and their transitions: (`Transition` [B], int32 [B])."""
    k_block, k_member = jax.random.split(key)
    cum_blocks = jnp.cumsum(state.block_sums)
    target = jax.random.uniform(k_block, (batch_size,)) * cum_blocks[-1]
    block = jnp.searchsorted(cum_blocks, target, side="right").astype(jnp.int32)
    block = jnp.minimum(block, _last_positive(state.block_sums))
    rows = state.priorities[block]  # [B, K]
    cum_rows = jnp.cumsum(rows, axis=1)
    target = jax.random.uniform(k_member, (batch_size,)) * cum_rows[:, -1]
    member = jnp.sum(cum_rows <= target[:, None], axis=1, dtype=jnp.int32)
    member = jnp.minimum(member, _last_positive(rows))
    indices = block * state.block_size + member
    return gather(state, indices), indices


def sample_offline(
    state: ReplayState, key: jax.Array, batch_size: int
) -> tuple[Transition, jax.Array]:
    """B offline transitions uniformly: (`Transition` [B], indices [B] in ``[0, M)``)."""
    indices = jax.random.randint(key, (batch_size,), 0, state.n_offline, dtype=jnp.int32)
    return jax.tree.map(lambda x: x[indices], state.offline), indices


def sample_online(
    state: ReplayState, key: jax.Array, batch_size: int
) -> tuple[Transition, jax.Array]:
    """B filled ring transitions uniformly (needs count > 0): (`Transition` [B], indices >= M)."""
    slots = jax.random.randint(key, (batch_size,), 0, state.count, dtype=jnp.int32)
    return jax.tree.map(lambda x: x[slots], state.online), state.n_offline + slots


def sample(
    state: ReplayState, key: jax.Array, batch_size: int, mode: SampleMode = "balanced"
) -> tuple[Transition, jax.Array]:
    """A batch of B transitions and their concatenated indices [B] int32.

    mode (static): "balanced" prioritized (Off2OnRL); "uniform" over offline and filled online;
    "symmetric" B // 2 offline and B - B // 2 online, each uniform (RLPD; needs count > 0);
    "online" uniform over the filled ring only (SAC from scratch; needs count > 0).
    """
    if mode == "balanced":
        return sample_prioritized(state, key, batch_size)
    if mode == "uniform":
        n = state.n_offline + state.count
        indices = jax.random.randint(key, (batch_size,), 0, n, dtype=jnp.int32)
        return gather(state, indices), indices
    if mode == "symmetric":
        k_off, k_on = jax.random.split(key)
        off, off_idx = sample_offline(state, k_off, batch_size // 2)
        on, on_idx = sample_online(state, k_on, batch_size - batch_size // 2)
        batch = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), off, on)
        return batch, jnp.concatenate([off_idx, on_idx])
    if mode == "online":
        return sample_online(state, key, batch_size)
    raise ValueError(f"mode must be 'balanced', 'uniform', 'symmetric' or 'online', got {mode!r}")


def is_online(state: ReplayState, indices: jax.Array) -> jax.Array:
    """Whether each concatenated index [B] is a ring slot: bool [B]."""
    return indices >= state.n_offline


def online_mass_fraction(state: ReplayState) -> jax.Array:
    """Share of the total priority mass held by online data: float32 [] (O(M + C))."""
    flat = state.priorities.reshape(-1)
    online = jnp.sum(flat[state.n_offline :])
    return online / (jnp.sum(flat[: state.n_offline]) + online)
