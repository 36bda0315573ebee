"""Online training of an ensemble agent with balanced replay: env and learner in one program.

One epoch (`make_epoch_fn`) is a single jitted call, vmapped over the runs axis R (betas x
seeds): a `lax.scan` of `env_steps` steps of the stochastic ensemble policy in the batched
env, one insertion of those transitions into the replay ring, then `n_chunks` x a `lax.scan`
of `updates` steps, each of which samples a batch (balanced / uniform / symmetric), rewrites
the sampled priorities from the density-ratio net (balanced mode), takes one density-net step
and one UPQ step (`upq.update`; beta = 0 is Off2OnRL). This is the official Off2OnRL order:
collect an epoch of experience, then train on it. The evaluation of the policy an epoch starts
from can ride along in its collection scan (`make_epoch_fn(..., evaluate=True)`) or in its
training scan (`LoopConfig.eval_in="train"`: the C MuJoCo backend's physics then runs on the
host while the accelerator updates), or run on the host CPU while the accelerator trains
(`host_eval`, C MuJoCo backend). `train_beside_collection` (`make_beside_fn`) trains one run
while another collects, in the same way: the staggered schedule of `upq_jax.training.stagger`.

The offline dataset is not part of the per-run state: it is passed to the epoch once and
shared (unbatched) by every run, so a sweep holds one copy of it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
from flax import struct

from upq_jax import pytree, replay
from upq_jax.agents import upq
from upq_jax.agents.ensemble import deterministic_ensemble_action, ensemble_policy
from upq_jax.distributions import tanh_gaussian_sample
from upq_jax.replay import density
from upq_jax.training.evaluate import many_episode_returns, on_host, rollout_init, rollout_steps, rollout_tally
from upq_jax.training.sharding import shard_runs
from upq_jax.types import Transition


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static shape of an epoch."""

    env_steps: int = 1000
    updates: int = 1000
    batch_size: int = 256
    density_batch_size: int = 256
    sampling: replay.SampleMode = "balanced"
    num_envs: int = 1
    """parallel collection envs per run (1 for fine-tuning, as Off2OnRL)"""
    eval_episodes: int = 10
    """evaluation episodes an epoch with eval keys plays (see `collect` and `train`)"""
    eval_in: Literal["collect", "train"] = "collect"
    """the phase whose scan plays them: "collect" (in the collection envs' batched step) or
    "train" (one step per update, the mujoco backend's physics beside the accelerator's update)"""
    reset_each_epoch: bool = False
    """start fresh episodes at every epoch's collection and mark its last step truncated (rlkit's
    path collector: Off2OnRL's fine-tuning, and the runs that made D4RL's medium-replay data);
    else episodes run on across epochs"""
    quantize_actions: bool = False
    """round the collection's actions to float16 before stepping (so a run's exact actions are
    stored in half the bytes: the behaviour runs behind the medium-replay datasets)"""
    record_starts: bool = False
    """also return each step's env state (qpos, qvel) after it, stats["starts"], so the start
    state of every episode can be stored and the run re-simulated exactly (`mujoco_backend`)"""

    @property
    def uses_density(self) -> bool:
        return self.sampling == "balanced"


@struct.dataclass
class FinetuneHParams:
    agent: upq.UPQHParams
    density: density.DensityHParams


@struct.dataclass
class FinetuneState:
    """One run; replay.offline is None here (the shared dataset is an argument of the epoch)."""

    agent: upq.UPQState
    density: density.DensityState
    replay: replay.ReplayState
    env: object
    key: jax.Array
    env_steps: jax.Array


def init_runs(
    keys: jax.Array,
    agent: upq.UPQState,
    offline: Transition,
    env,
    loop: LoopConfig,
    capacity: int,
    init_online_fraction: float = 0.5,
    density_hidden: tuple[int, ...] = (256, 256),
    density_init: str = "torch",
) -> FinetuneState:
    """R runs (one per key [R]) starting from the same agent; leaves get a leading R axis. Each
    run's density-ratio net starts fresh, its hidden kernels drawn by `density_init`
    (`networks.DensityRatioNet`)."""
    spec = agent.config.spec
    rep = replay.init(offline, capacity, init_online_fraction, loop.env_steps * loop.num_envs)
    rep = rep.replace(offline=None)
    dcfg = density.DensityConfig(spec.obs_dim, spec.action_dim, density_hidden, density_init)

    def one(key):
        k_density, k_env, k_run = jax.random.split(key, 3)
        return FinetuneState(
            agent=agent,
            density=density.init(k_density, dcfg),
            replay=rep,
            env=env.reset(k_env, loop.num_envs),
            key=k_run,
            env_steps=jnp.zeros((), jnp.int32),
        )

    return jax.vmap(one)(keys)


def _flatten_steps(tr: Transition) -> Transition:
    """[T, E, ...] -> [T * E, ...]."""
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tr)


def collect(state: FinetuneState, offline: Transition, env, loop: LoopConfig, eval_key=None):
    """`loop.env_steps` steps of the stochastic ensemble policy, then one insertion into the ring.

    With `eval_key`, the same scan also plays `loop.eval_episodes` fresh evaluation episodes of
    the deterministic ensemble policy tanh(mu_E) (the policy this epoch collects with) in extra
    envs of the same batched env step, so the C MuJoCo backend makes one host callback per step
    for both; the scan then runs max(env_steps, max_episode_steps) steps, the collection envs
    standing still after their env_steps. Returns (state, stats); stats["eval_return"] [E].
    """
    spec = state.agent.config.spec
    actor = state.agent.actor
    key, k_collect = jax.random.split(state.key)
    n, n_eval = loop.num_envs, (loop.eval_episodes if eval_key is not None else 0)
    length = max(loop.env_steps, env.max_episode_steps) if n_eval else loop.env_steps
    eval_env = env.reset(eval_key, n_eval) if n_eval else None
    k_collect, train_env = _collection_start(env, loop, k_collect, state.env)
    first = env.qpos_qvel(train_env) if loop.record_starts else None
    env_state = pytree.concat(train_env, eval_env) if n_eval else train_env

    def body(carry, xs):
        env_state, acc = carry
        t, k = xs
        action = _collection_action(spec, actor, env_state.obs[:n], k, loop)
        if n_eval:  # tanh(mu_E), the evaluation policy
            action = jnp.concatenate([action, deterministic_ensemble_action(spec.actor_apply, actor,
                                                                            env_state.obs[n:])])
        # held (their physics skipped): the collection envs once their steps are done, and the
        # evaluation envs whose episode has ended
        active = jnp.concatenate([jnp.broadcast_to(t < loop.env_steps, (n,)), acc[3]]) if n_eval else None
        new_env, tr = env.step(env_state, action, active)
        if n_eval:
            acc = rollout_tally(acc, None, jax.tree.map(lambda x: x[n:], tr))
        done = tr.terminated[:n] | tr.truncated[:n]
        train = _cut_at_epoch_end(jax.tree.map(lambda x: x[:n], tr), t, loop)
        after = jax.tree.map(lambda x: x[:n], env.qpos_qvel(new_env)) if loop.record_starts else ()
        return (new_env, acc), (train, done, new_env.last_return[:n], after)

    acc = (None, *rollout_init(eval_env)[1:]) if n_eval else ()  # the envs are in env_state
    xs = (jnp.arange(length), jax.random.split(k_collect, length))
    (env_state, acc), (tr, done, last_ret, after) = jax.lax.scan(body, (env_state, acc), xs)
    tr, done, last_ret, after = jax.tree.map(lambda x: x[: loop.env_steps], (tr, done, last_ret, after))
    new_state, stats = _end_collection(state, offline, loop, key, jax.tree.map(lambda x: x[:n], env_state),
                                       tr, done, last_ret)
    if loop.record_starts:  # the state before each step: the first, then every step's successor
        stats["starts"] = jax.tree.map(lambda f, a: jnp.concatenate([f[None], a[:-1]]), first, after)
    if n_eval:
        stats["eval_return"] = acc[1]
    return new_state, stats


def _collection_start(env, loop: LoopConfig, key, env_state):
    """(the collection's key, the envs it starts from): with `loop.reset_each_epoch` fresh
    episodes (rlkit's path collector), else the episodes the last collection left running."""
    if loop.reset_each_epoch:
        key, k_reset = jax.random.split(key)
        env_state = env.reset(k_reset, loop.num_envs)
    return key, env_state


def _cut_at_epoch_end(tr: Transition, t, loop: LoopConfig) -> Transition:
    """With `loop.reset_each_epoch`, the episode still running at the collection's last step
    (t) is cut there: marked truncated, so its last transition bootstraps."""
    if not loop.reset_each_epoch:
        return tr
    cut = (t == loop.env_steps - 1) & ~tr.terminated
    return tr.replace(truncated=tr.truncated | cut)


def _collection_action(spec, actor, obs, key, loop: LoopConfig):
    """The stochastic ensemble policy's actions [E, A] for the collection envs' obs [E, O]."""
    # the collection's forward sees its own rows only, so its actions (and the run) do not
    # depend on how many evaluation envs step beside it (XLA's CPU GEMMs round by shape)
    mu_e, std_e = ensemble_policy(spec.actor_apply, actor, obs)
    action, _ = tanh_gaussian_sample(key, mu_e, std_e)
    if loop.quantize_actions:  # an explicit rounding: XLA may drop a float32 -> float16 -> float32 pair
        action = jax.lax.reduce_precision(action, exponent_bits=5, mantissa_bits=10)
    return action


def _end_collection(state: FinetuneState, offline, loop: LoopConfig, key, env_state, tr, done, last_ret):
    """A collection's steps (Transitions [T, E], done [T, E], the latest finished episodes'
    returns [T, E]) into the ring: (the state after it, its episode stats)."""
    rep = replay.add(state.replay.replace(offline=offline), _flatten_steps(tr))
    stats = {"train_episodes": jnp.sum(done), "train_return_sum": jnp.sum(jnp.where(done, last_ret, 0.0))}
    new_state = state.replace(replay=rep.replace(offline=None), env=env_state, key=key,
                              env_steps=state.env_steps + loop.env_steps * loop.num_envs)
    return new_state, stats


def _train_step(carry, key, hp: FinetuneHParams, loop: LoopConfig):
    agent, dens, rep = carry
    k_rl, k_off, k_on, k_upd = jax.random.split(key, 4)
    batch, idx = replay.sample(rep, k_rl, loop.batch_size, loop.sampling)
    metrics = {"online_fraction": jnp.mean(replay.is_online(rep, idx).astype(jnp.float32))}
    if loop.uses_density:
        off, _ = replay.sample_offline(rep, k_off, loop.density_batch_size)
        on, _ = replay.sample_online(rep, k_on, loop.density_batch_size)
        prio = density.priorities(dens, batch.obs, batch.action, off.obs, off.action, hp.density)
        rep = replay.set_priorities(rep, idx, prio)
        dens, dm = density.update(dens, off, on, hp.density)
        metrics.update({f"density_{k}": v for k, v in dm.items()})
        metrics["priority_mean"] = jnp.mean(prio)
    agent, am = upq.update(agent, batch, k_upd, hp.agent)
    metrics.update(am)
    return (agent, dens, rep), metrics


def train(state: FinetuneState, hp: FinetuneHParams, offline: Transition, n_chunks, loop: LoopConfig,
          env=None, eval_key=None):
    """n_chunks (a traced int) x a `lax.scan` of `loop.updates` steps; metrics are means.

    With `eval_key` (and `env`), the first chunk also plays `loop.eval_episodes` fresh episodes
    of the deterministic ensemble policy tanh(mu_E) of the state it starts from (the policy
    `collect` evaluates, on the same episodes): one env step per update, begun before the
    update and ended after it (`Env.step_begin`), so that the mujoco backend's host physics runs
    beside the update on the accelerator; the episodes' steps beyond `loop.updates` follow the
    training. Training is the same with or without. metrics["eval_return"] [E].
    """
    new_state, metrics, _ = _train(state, hp, offline, n_chunks, loop, env, eval_key)
    return new_state, metrics


def train_beside_collection(state: FinetuneState, hp: FinetuneHParams, collector: FinetuneState,
                            offline: Transition, n_chunks, loop: LoopConfig, env, eval_key=None):
    """`train(state, ...)` and `collect(collector, ...)` of another run in one program: each of
    the first chunk's first `loop.env_steps` updates begins one step of the collector's envs
    (with `eval_key`, also of this run's evaluation envs, as `train` plays them) before the
    update and ends it after, so the host's physics of the collection runs beside the updates.
    Each state comes out as `train` and `collect` (without evaluation) would make it. Needs
    loop.env_steps <= loop.updates. -> (state, metrics, collector, the collection's stats)."""
    if loop.env_steps > loop.updates:
        raise ValueError(f"a collection beside the updates needs env_steps <= updates, got {loop.env_steps} > "
                         f"{loop.updates}")
    if loop.record_starts:
        raise ValueError("a collection beside the updates does not support record_starts")
    return _train(state, hp, offline, n_chunks, loop, env, eval_key, collector)


def _train(state, hp, offline, n_chunks, loop: LoopConfig, env=None, eval_key=None, collector=None):
    """`train`, and with a `collector` `train_beside_collection`: (state, metrics, None or
    (collector, stats))."""
    key, k_train = jax.random.split(state.key)
    rep = state.replay.replace(offline=offline)
    step = lambda c, k: _train_step(c, k, hp, loop)  # noqa: E731
    keys_of = lambda i: jax.random.split(jax.random.fold_in(k_train, i), loop.updates)  # noqa: E731
    add = lambda sums, m: jax.tree.map(lambda s, x: s + jnp.mean(x), sums, m)  # noqa: E731

    def chunk(i, carry):
        inner, sums = carry
        inner, m = jax.lax.scan(step, inner, keys_of(i))
        return inner, add(sums, m)

    inner = (state.agent, state.density, rep)
    shapes = jax.eval_shape(lambda c, k: step(c, k)[1], inner, k_train)
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, jnp.float32), shapes)
    metrics, collected = {}, None
    if eval_key is None and collector is None:
        (agent, dens, rep), sums = jax.lax.fori_loop(0, n_chunks, chunk, (inner, zeros))
    else:
        spec, actor = state.agent.config.spec, state.agent.actor
        act = lambda a, obs: deterministic_ensemble_action(spec.actor_apply, a, obs)  # noqa: E731
        n = loop.num_envs

        def step_beside_env(carry, xs):
            inner, rollout, c_env = carry
            k, t, k_c = xs
            envs, actions, active = [], [], []
            if collector is not None:
                envs.append(c_env)
                actions.append(_collection_action(spec, collector.agent.actor, c_env.obs, k_c, loop))
                active.append(jnp.broadcast_to(t < loop.env_steps, (n,)))
            if rollout is not None:
                envs.append(rollout[0])
                actions.append(act(actor, rollout[0].obs))
                active.append(rollout[3])
            if len(envs) == 1:
                pending = env.step_begin(envs[0], actions[0], active[0])
            else:
                pending = env.step_begin(pytree.concat(*envs), jnp.concatenate(actions), jnp.concatenate(active))
            pending, inner = jax.lax.optimization_barrier((pending, inner))  # the physics starts first
            inner, m = step(inner, k)
            pending, inner = jax.lax.optimization_barrier((pending, inner))  # and is awaited after
            new_env, tr = env.step_end(pending)
            out = ()
            if collector is not None:
                c_env, c_tr = jax.tree.map(lambda x: x[:n], (new_env, tr))
                out = (_cut_at_epoch_end(c_tr, t, loop), c_tr.terminated | c_tr.truncated, c_env.last_return)
                new_env, tr = jax.tree.map(lambda x: x[n:], (new_env, tr))
            if rollout is not None:
                rollout = rollout_tally(rollout, new_env, tr)
            return (inner, rollout, c_env), (m, out)

        beside = min(loop.updates, env.max_episode_steps) if eval_key is not None else 0
        if collector is not None:
            beside = max(beside, loop.env_steps)
            c_key, k_collect = jax.random.split(collector.key)
            k_collect, c_env = _collection_start(env, loop, k_collect, collector.env)
            c_keys = jax.random.split(k_collect, loop.env_steps)  # collect's keys; held envs' after
            c_keys = jnp.concatenate([c_keys, jnp.broadcast_to(c_keys[-1:], (beside - loop.env_steps,))])
        else:
            c_keys, c_env = None, None  # no collection: empty pytrees in the scan's inputs
        keys = keys_of(0)
        rollout = rollout_init(env.reset(eval_key, loop.eval_episodes)) if eval_key is not None else None
        xs = (keys[:beside], jnp.arange(beside), c_keys)
        (inner, rollout, c_env), (m, out) = jax.lax.scan(step_beside_env, (inner, rollout, c_env), xs)
        if beside < loop.updates:
            inner, rest = jax.lax.scan(step, inner, keys[beside:])
            m = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), m, rest)
        (agent, dens, rep), sums = jax.lax.fori_loop(1, n_chunks, chunk, (inner, add(zeros, m)))
        if rollout is not None:
            rollout = rollout_steps(env, act, actor, rollout, max(env.max_episode_steps - beside, 0))
            metrics["eval_return"] = rollout[1]
        if collector is not None:
            tr, done, last_ret = jax.tree.map(lambda x: x[: loop.env_steps], out)
            collected = _end_collection(collector, offline, loop, c_key, c_env, tr, done, last_ret)
    metrics.update(jax.tree.map(lambda s: s / n_chunks, sums))
    if loop.uses_density:
        metrics["online_mass_fraction"] = replay.online_mass_fraction(rep)
    new_state = state.replace(agent=agent, density=dens, replay=rep.replace(offline=None), key=key)
    return new_state, metrics, collected


@functools.lru_cache(maxsize=32)
def make_epoch_fn(env, loop: LoopConfig, phase: str = "epoch", mesh=None, evaluate: bool = False):
    """jitted ``(states [R], hparams [R], offline, n_chunks[, eval_keys [R]]) -> (states, metrics [R])``.

    phase "epoch" = collect then train (Off2OnRL's order); "collect" / "train" run one phase
    (benchmarks). n_chunks repeats the update scan: Off2OnRL's first epoch trains 10x longer.
    `evaluate` adds the eval_keys argument and metrics["eval_return"] [R, E]: the returns of
    the policy the epoch starts from (the previous epoch's result), played during the phase
    `loop.eval_in` names (collection or training; the same returns either way).
    With a `mesh` (see `upq_jax.training.sharding`) the runs are split over its devices.
    """

    def epoch(state: FinetuneState, hp: FinetuneHParams, offline: Transition, n_chunks, eval_key=None):
        metrics = {}
        if phase in ("epoch", "collect"):
            state, stats = collect(state, offline, env, loop, eval_key if loop.eval_in == "collect" else None)
            metrics.update(stats)
        if phase in ("epoch", "train"):
            state, m = train(state, hp, offline, n_chunks, loop, env, eval_key if loop.eval_in == "train" else None)
            metrics.update(m)
        return state, metrics

    if phase not in ("epoch", "collect", "train"):
        raise ValueError(f"phase must be 'epoch', 'collect' or 'train', got {phase!r}")
    if loop.eval_in not in ("collect", "train"):
        raise ValueError(f"eval_in must be 'collect' or 'train', got {loop.eval_in!r}")
    if evaluate and phase not in ("epoch", loop.eval_in):
        raise ValueError(f"evaluate with eval_in {loop.eval_in!r} needs phase 'epoch' or {loop.eval_in!r}")
    axes = (0, 0, None, None, 0) if evaluate else (0, 0, None, None)
    fn = jax.vmap(epoch, in_axes=axes)
    if mesh is not None:
        fn = shard_runs(fn, mesh, (True, True, False, False, True)[: len(axes)], n_out=2)
    return jax.jit(fn)


@functools.lru_cache(maxsize=32)
def make_beside_fn(env, loop: LoopConfig, evaluate: bool = False):
    """jitted ``(states [P], hparams [P], collectors [P], offline, n_chunks[, eval_keys [P]]) ->
    (states, metrics [P], collectors, stats [P])``: `train_beside_collection` vmapped over P
    pairs of runs, run i training beside the collection of collector i (one device). With
    `evaluate`, metrics["eval_return"] [P, E] as `make_epoch_fn`'s."""

    def pair(state, hp, collector, offline, n_chunks, eval_key=None):
        state, metrics, (collector, stats) = train_beside_collection(state, hp, collector, offline, n_chunks, loop,
                                                                     env, eval_key)
        return state, metrics, collector, stats

    axes = (0, 0, 0, None, None, 0) if evaluate else (0, 0, 0, None, None)
    return jax.jit(jax.vmap(pair, in_axes=axes))


@functools.lru_cache(maxsize=32)
def make_eval_fn(env, spec, num_episodes: int, mesh=None):
    """jitted ``(actor [R, N, ...], keys [R]) -> returns [R, E]`` of the deterministic ensemble
    policy tanh(mu_E); `spec` is the agents' `AgentSpec`. It runs where its inputs are: actor
    and keys put on the host CPU evaluate there (`host_eval`), beside the accelerator's work."""

    def evaluate(actor, keys):
        act = lambda a, obs: deterministic_ensemble_action(spec.actor_apply, a, obs)
        return many_episode_returns(env, act, actor, keys, num_episodes)

    if mesh is not None:
        evaluate = shard_runs(evaluate, mesh, (True, True), n_out=1)
    return jax.jit(evaluate)


def host_eval(env, spec, num_episodes: int, actor, keys):
    """`make_eval_fn` on the host CPU (`evaluate.on_host`): actor [R, N, ...], keys [R] -> the
    (asynchronously dispatched) returns [R, E], computed beside the accelerator's work."""
    return on_host(make_eval_fn(env, spec, num_episodes), actor, keys)
