"""Learner benchmarks: the UPQ update for R vmapped runs, the CQL epoch of N agents, and the
fine-tuning epoch split into collection, learner and evaluation (measured in-process)."""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor

import jax

from upq_jax import pytree
from upq_jax.agents import cql, upq
from upq_jax.bench.common import device_info, random_batch, random_dataset, time_fn
from upq_jax.envs import make_env
from upq_jax.networks import AgentSpec
from upq_jax.pipeline.ensembles import resolve_ensemble
from upq_jax.replay import density
from upq_jax.training import finetune as F
from upq_jax.training import pretrain


def bench_update(
    runs: tuple[int, ...] = (1, 12),
    n_members: int = 4,
    batch: int = 256,
    hidden: tuple[int, ...] = (256, 256),
    obs_dim: int = 17,
    action_dim: int = 6,
    steps: int = 1000,
    repeats: int = 5,
) -> list[dict]:
    """Updates/s of `upq.update` for R vmapped runs (a fresh batch per step, drawn on device)."""
    spec = AgentSpec(obs_dim, action_dim, hidden)
    cfg = upq.UPQConfig(spec, n_members)
    records = []
    for r in runs:
        states = pytree.stack([upq.init(jax.random.key(i), cfg) for i in range(r)])
        hps = pytree.stack([upq.UPQHParams.create(action_dim, beta=0.01 * i) for i in range(r)])
        update = jax.vmap(upq.update, in_axes=(0, 0, 0, 0))

        @jax.jit
        def many(states, key):
            def body(s, k):
                kb, ku = jax.random.split(k)
                batches = jax.vmap(random_batch, in_axes=(0, None, None))(jax.random.split(kb, r), spec, batch)
                s, m = update(s, batches, jax.random.split(ku, r), hps)
                return s, m["critic_loss"]

            return jax.lax.scan(body, states, jax.random.split(key, steps))

        t0 = time.perf_counter()
        jax.block_until_ready(many(states, jax.random.key(0)))
        compile_s = time.perf_counter() - t0
        med, times = time_fn(lambda: many(states, jax.random.key(1)), repeats)
        records.append({
            "bench": "update", "runs": r, "n_members": n_members, "batch": batch,
            "hidden": list(hidden), "steps": steps, "compile_s": compile_s,
            "seconds_per_scan": med, "updates_per_s_per_run": steps / med,
            "updates_per_s_total": r * steps / med, "times": times, **device_info(),
        })
    return records


def bench_pretrain(n_agents: tuple[int, ...] = (4,), steps: int = 1000, batch: int = 256, hidden=(256, 256),
                   env_name: str = "walker2d", size: int = 1_000_000, repeats: int = 3,
                   unrolls: tuple[int, ...] = (1,), precision: str = "default") -> list[dict]:
    """CQL updates/s for N vmapped agents, per N and scan unroll factor (one epoch = one jitted
    scan of `steps` updates), at one matmul `precision` (`upq_jax.networks`)."""
    env = make_env(env_name, "mujoco")
    spec = AgentSpec(env.obs_dim, env.action_dim, tuple(hidden), precision)
    cfg = cql.CQLConfig(spec)
    hp = cql.CQLHParams.create(env.action_dim)
    data = random_dataset(jax.random.key(0), env.obs_dim, env.action_dim, size)
    records = []
    for n, unroll in [(n, u) for n in n_agents for u in unrolls]:
        epoch = pretrain.make_epoch_fn(steps, batch, unroll=unroll)
        states = pretrain.init_agents(jax.random.key(1), cfg, n)
        keys = jax.random.split(jax.random.key(2), n)
        t0 = time.perf_counter()
        jax.block_until_ready(epoch(states, keys, data, hp))
        compile_s = time.perf_counter() - t0
        med, times = time_fn(lambda states=states, keys=keys: epoch(states, keys, data, hp), repeats)
        records.append({
            "bench": "pretrain", "n_agents": n, "unroll": unroll, "steps": steps, "batch": batch,
            "hidden": list(hidden), "precision": precision, "dataset_size": size, "compile_s": compile_s,
            "seconds_per_epoch": med,
            "updates_per_s_per_agent": steps / med,
            "minutes_per_1M_updates_all_agents": 1e6 / (steps / med) / 60, "times": times, **device_info(),
        })
    return records


def finetune_inputs(runs: int, loop, env_name: str = "hopper", backend: str = "mujoco", hidden=(256, 256),
                    size: int = 1_000_000, epochs: int = 200, precision: str = "default",
                    ensemble: str | None = None):
    """(env, spec, offline [size], states [runs], hparams [runs]) of a benchmark sweep: a freshly
    initialised 4-member agent (networks at matmul `precision`), a random dataset, betas 0, 0.01,
    0.02, ... (speed does not depend on the values), an online ring for `epochs` epochs of
    `loop.env_steps` steps. `ensemble` (a shipped ensemble's task name or a file,
    `pipeline.resolve_ensemble`): its pretrained members instead of a fresh agent (`hidden` is
    then theirs), so that evaluation episodes last as long as a trained policy's; a fresh actor's
    hopper episodes end within about 150 steps, and the envs of ended episodes are held."""
    env = make_env(env_name, backend)
    offline = random_dataset(jax.random.key(0), env.obs_dim, env.action_dim, size).transitions
    if ensemble is None:
        spec = AgentSpec(env.obs_dim, env.action_dim, tuple(hidden), precision)
        agent = upq.init(jax.random.key(1), upq.UPQConfig(spec, 4))
    else:
        path = resolve_ensemble(ensemble)
        spec, params, n_members = pretrain.load_members(path, env, env_name)
        spec = dataclasses.replace(spec, precision=precision)
        agent = upq.from_members(upq.UPQConfig(spec, n_members), params["actor"], params["critic"])
    states = F.init_runs(jax.random.split(jax.random.key(2), runs), agent, offline, env, loop,
                         capacity=epochs * loop.env_steps)
    hps = pytree.stack([F.FinetuneHParams(upq.UPQHParams.create(env.action_dim, beta=0.01 * i),
                                          density.DensityHParams.create()) for i in range(runs)])
    return env, spec, offline, states, hps


def finetune_epoch_case(runs: int, site: str, env_name: str = "hopper", size: int = 1_000_000, steps: int = 1000,
                        episodes: int = 5, precision: str = "default", ensemble: str | None = None):
    """(an epoch, a first epoch of 10 update chunks) of a benchmark sweep of `runs` (see
    `finetune_inputs`, also for `ensemble`): `steps` env steps and updates, `episodes` evaluation
    episodes played at `site` ("collect" or "train"); each a function to time."""
    loop = F.LoopConfig(env_steps=steps, updates=steps, eval_episodes=episodes, eval_in=site)
    env, _, offline, states, hps = finetune_inputs(runs, loop, env_name=env_name, size=size, precision=precision,
                                                   ensemble=ensemble)
    fn = F.make_epoch_fn(env, loop, "epoch", evaluate=True)
    keys = jax.random.split(jax.random.key(3), runs)
    return (lambda: fn(states, hps, offline, 1, keys)), (lambda: fn(states, hps, offline, 10, keys))


def time_beside_host_eval(epoch_fn, host_eval, states, hps, offline, repeats: int) -> float:
    """Median seconds of one epoch with `host_eval()` running in a worker thread beside it, as
    the pipeline's eval_on "host" runs them (after `time_fn`'s untimed warm call)."""
    with ThreadPoolExecutor(1) as worker:
        def epoch_beside_host_eval():
            pending = worker.submit(lambda: jax.block_until_ready(host_eval()))
            out = jax.block_until_ready(epoch_fn(states, hps, offline, 1))
            pending.result()
            return out

        return time_fn(epoch_beside_host_eval, repeats)[0]


def bench_finetune(runs: tuple[int, ...] = (1, 16), env_name: str = "hopper", backend: str = "mujoco",
                   env_steps: int = 1000, updates: int = 1000, eval_episodes: int = 10,
                   hidden=(256, 256), size: int = 1_000_000, epochs: int = 200, repeats: int = 2,
                   phases: tuple[str, ...] = ("collect", "train", "train_uniform")) -> list[dict]:
    """Seconds per fine-tuning epoch for R vmapped runs, split into env collection, learner
    (UPQ update, and the density net's share: balanced minus uniform sampling) and evaluation,
    and the projected wall time of `epochs` epochs as the pipeline runs them: each epoch
    evaluates the policy it starts from, during its collection (`epoch_eval_s`, eval_on
    "collect"), during its training (`epoch_train_eval_s`, eval_on "train") or on the host CPU
    in a worker thread while it runs (`epoch_host_eval_s`, eval_on "host"). `phases` picks the
    split's parts to time (the whole epoch always is)."""
    loop = F.LoopConfig(env_steps=env_steps, updates=updates, eval_episodes=eval_episodes)
    uniform = dataclasses.replace(loop, sampling="uniform")
    beside_updates = dataclasses.replace(loop, eval_in="train")
    records = []
    for r in runs:
        env, spec, offline, states, hps = finetune_inputs(r, loop, env_name, backend, hidden, size, epochs)
        eval_keys = jax.random.split(jax.random.key(3), r)
        rec = {"bench": "finetune", "runs": r, "env": env_name, "backend": backend, "env_steps": env_steps,
               "updates": updates, "eval_episodes": eval_episodes, "hidden": list(hidden)}
        timed = {"collect": (loop, "collect", False), "train": (loop, "train", False),
                 "train_uniform": (uniform, "train", False), "epoch": (loop, "epoch", False),
                 "epoch_eval": (loop, "epoch", True), "epoch_train_eval": (beside_updates, "epoch", True)}
        for name, (lc, phase, evaluate) in timed.items():
            if name not in (*phases, "epoch", "epoch_eval", "epoch_train_eval"):
                continue
            fn = F.make_epoch_fn(env, lc, phase, evaluate=evaluate)
            args = (eval_keys,) if evaluate else ()
            t0 = time.perf_counter()
            states_after, _ = jax.block_until_ready(fn(states, hps, offline, 1, *args))
            rec[f"compile_{name}_s"] = time.perf_counter() - t0
            rec[f"{name}_s"], _ = time_fn(lambda fn=fn, st=states_after, a=args: fn(st, hps, offline, 1, *a), repeats)
            if lc is loop:
                states = states_after
        ev = F.make_eval_fn(env, spec, eval_episodes)
        t0 = time.perf_counter()
        jax.block_until_ready(ev(states.agent.actor, eval_keys))
        rec["compile_eval_s"] = time.perf_counter() - t0
        rec["eval_s"], _ = time_fn(lambda: ev(states.agent.actor, eval_keys), repeats)
        # the pipeline's eval_on="host": the host CPU evaluates in a worker thread during the epoch
        host = lambda: F.host_eval(env, spec, eval_episodes, states.agent.actor, eval_keys)  # noqa: E731
        t0 = time.perf_counter()
        jax.block_until_ready(host())
        rec["compile_host_eval_s"] = time.perf_counter() - t0
        rec["host_eval_s"], _ = time_fn(host, repeats)
        rec["epoch_host_eval_s"] = time_beside_host_eval(F.make_epoch_fn(env, loop, "epoch"), host, states, hps,
                                                         offline, repeats)
        if "train_s" in rec and "train_uniform_s" in rec:
            rec["density_s"] = rec["train_s"] - rec["train_uniform_s"]
        rec["projected_run_minutes"] = epochs * rec["epoch_eval_s"] / 60
        rec["projected_run_minutes_train_eval"] = epochs * rec["epoch_train_eval_s"] / 60
        rec["projected_run_minutes_host_eval"] = epochs * rec["epoch_host_eval_s"] / 60
        rec["projected_run_minutes_separate_eval"] = epochs * (rec["epoch_s"] + rec["eval_s"]) / 60
        rec.update(device_info())
        records.append(rec)
    return records


