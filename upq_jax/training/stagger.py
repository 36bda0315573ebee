"""A fine-tuning sweep in two halves half an epoch apart: the "staggered" schedule.

The runs axis R (even) splits into halves A = runs[:R/2] and B = runs[R/2:], paired run by
run. Epoch e of the sweep is two calls of one program (`finetune.make_beside_fn`):

1. A trains epoch e while B collects epoch e;
2. B trains epoch e while A collects epoch e + 1 (after the last epoch B trains alone).

Each update of the first chunk begins one env step of the collecting half's envs and of the
training half's evaluation envs on the host and ends it after the update, so the host's
physics of one half runs beside the other half's updates, where the sequential schedule
(collect, then train, every run at once) leaves the accelerator waiting for each collection
step. Every run still collects epoch e with the policy its first e epochs made and then trains
on it: the sequence of the sequential schedule, so the same runs up to the rounding of
programs of R/2 runs instead of R. Epoch 0 starts with A's collection of epoch 0 alone.

Between epochs the state (`Staggered`) holds both halves and the episode statistics of A's
collection ahead, so a checkpoint resumes the schedule where it stopped.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from upq_jax import pytree
from upq_jax.training import finetune as F


@struct.dataclass
class Staggered:
    """A sweep before its epoch e: a, half A with its first e epochs done and epoch e collected
    (nothing collected before epoch 0); b, half B with its first e epochs done; ahead, the
    episode stats of A's collection of epoch e (zeros before epoch 0)."""

    a: F.FinetuneState
    b: F.FinetuneState
    ahead: dict


def check_runs(n_runs: int, mesh=None) -> None:
    """The schedule needs an even number of runs on one device (`config.check_schedule` checks
    the settings before any stage runs)."""
    if n_runs < 2 or n_runs % 2:
        raise ValueError(f"the staggered schedule pairs the runs: it needs an even number of runs, got {n_runs}")
    if mesh is not None:
        raise ValueError(f"the staggered schedule runs on one device, not a mesh of {mesh.size}; use "
                         "--finetune.schedule sequential")


def split(states: F.FinetuneState) -> Staggered:
    """R runs (before their first epoch) -> the schedule's state."""
    check_runs(int(states.env_steps.shape[0]))
    half = int(states.env_steps.shape[0]) // 2
    zero = jnp.zeros((half,), jnp.int32)
    return Staggered(a=jax.tree.map(lambda x: x[:half], states), b=jax.tree.map(lambda x: x[half:], states),
                     ahead={"train_episodes": zero, "train_return_sum": jnp.zeros((half,), jnp.float32)})


def runs(state: Staggered) -> F.FinetuneState:
    """All R runs in their order (A's with its collection ahead, if any)."""
    return pytree.concat(state.a, state.b)


def halves(tree):
    """A tree with a leading runs axis R -> its two halves' trees."""
    half = jax.tree.leaves(tree)[0].shape[0] // 2
    return jax.tree.map(lambda x: x[:half], tree), jax.tree.map(lambda x: x[half:], tree)


def make_epoch(env, loop: F.LoopConfig, n_epochs: int):
    """-> ``epoch(state, hparams [R], offline, e, n_chunks, eval_keys [R] or None) -> (state,
    metrics [R], env steps before [R], env steps after [R])``: epoch e (a host int) of the schedule;
    the metrics are those of `finetune.make_epoch_fn`'s epoch (with eval_keys, "eval_return"
    [R, E] of the policy it starts from) and the env steps those of each run's first e and e + 1
    epochs (not counting A's collection ahead)."""
    loop = dataclasses.replace(loop, eval_in="train")
    per_epoch = loop.env_steps * loop.num_envs

    def epoch(state: Staggered, hps, offline, e: int, n_chunks, eval_keys=None):
        evaluate = eval_keys is not None
        beside = F.make_beside_fn(env, loop, evaluate)
        hp_a, hp_b = halves(hps)
        keys_a, keys_b = ((k,) for k in halves(eval_keys)) if evaluate else ((), ())  # extra arguments
        a, b, stats_a = state.a, state.b, state.ahead
        if e == 0:  # A's epoch 0 collection, alone
            a, stats_a = F.make_epoch_fn(env, loop, "collect")(a, hp_a, offline, 1)
        a, m_a, b, stats_b = beside(a, hp_a, b, offline, n_chunks, *keys_a)
        if e + 1 < n_epochs:
            b, m_b, a, ahead = beside(b, hp_b, a, offline, n_chunks, *keys_b)
            after_a = a.env_steps - per_epoch
        else:
            b, m_b = F.make_epoch_fn(env, loop, "train", evaluate=evaluate)(b, hp_b, offline, n_chunks, *keys_b)
            ahead, after_a = jax.tree.map(jnp.zeros_like, stats_a), a.env_steps
        metrics = pytree.concat({**stats_a, **m_a}, {**stats_b, **m_b})
        after = jnp.concatenate([after_a, b.env_steps])
        return Staggered(a, b, ahead), metrics, after - per_epoch, after

    return epoch
