"""How the density-ratio net's initialisation fits a fine-tuning's data: the Jensen-Shannon loss
and the mean ratio w on offline and online samples, epoch by epoch, for each init scheme
(`--finetune.density-init`, `networks.DensityRatioNet`) on one stream of data.

    python experiments/benchmarks/density_init.py OUT.json [--task halfcheetah-medium]
        [--ensemble TASK] [--size 100000] [--epochs 8] [--seeds 3] [--schemes torch rlkit]

The stream: the task's dataset (generated at --size transitions where it has to be) as the
offline data, and --epochs x 1000 online steps of the shipped ensemble's stochastic policy
(`finetune.collect`, the policy held fixed) as the online data. Each (scheme, seed) trains a
fresh net on Off2OnRL's schedule with `density.update`: epoch 1 10 x 1000 updates on the first
1000 online steps, epoch k 1000 updates on the first k x 1000; each update an offline and an
online batch of 256, drawn uniformly. At the optimum w = d_online / d_offline, whose mean over
offline samples is 1, and the loss is at most 0 (its value at w = 1 everywhere).
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax import config as C
from upq_jax import pipeline as P
from upq_jax import pytree
from upq_jax.agents import upq
from upq_jax.bench import record_header
from upq_jax.checkpoint import write_json
from upq_jax.envs import make_env, parse_task
from upq_jax.networks import INIT_SCHEMES
from upq_jax.pipeline.ensembles import resolve_ensemble
from upq_jax.replay import density
from upq_jax.training import finetune as F
from upq_jax.training import pretrain
from upq_jax.types import Transition

STEPS = 1000  # env steps and updates per epoch (Off2OnRL's)
FIRST_EPOCH_MULTIPLIER = C.FinetuneConfig.first_epoch_multiplier
BATCH = C.FinetuneConfig.density_batch_size


def online_stream(task: str, ensemble: str, offline, epochs: int):
    """(obs, action) [epochs x STEPS, ...] of the ensemble's stochastic policy, collected as
    fine-tuning's epochs collect them, the policy never trained."""
    env_name = parse_task(task)[0]
    env = make_env(env_name, "mujoco")
    spec, params, n = pretrain.load_members(resolve_ensemble(ensemble), env, env_name)
    agent = upq.from_members(upq.UPQConfig(spec, n), params["actor"], params["critic"])
    loop = F.LoopConfig(env_steps=STEPS, updates=STEPS, eval_episodes=1)
    states = F.init_runs(jax.random.split(jax.random.key(0), 1), agent, offline, env, loop, capacity=epochs * STEPS)
    hps = pytree.stack([F.FinetuneHParams(upq.UPQHParams.create(env.action_dim), density.DensityHParams.create())])
    collect = F.make_epoch_fn(env, loop, "collect")
    for _ in range(epochs):
        states, _ = collect(states, hps, offline, 1)
    online = states.replay.online
    return online.obs[0], online.action[0]


def fit(scheme: str, seed: int, offline, online, epochs: int) -> list[dict]:
    """Per epoch: the means over its updates of the loss and of w on the offline and online
    batches (before each update), and the same over its last 100 updates."""
    cfg = density.DensityConfig(offline.obs.shape[1], offline.action.shape[1], init_scheme=scheme)
    hp = density.DensityHParams.create()
    state = density.init(jax.random.key(seed), cfg)
    on_obs, on_act = online

    def as_batch(obs, action):  # density.update reads obs and action only
        zeros = jnp.zeros(obs.shape[0])
        return Transition(obs, action, zeros, obs, zeros > 0, zeros > 0)

    @functools.partial(jax.jit, static_argnums=3)
    def epoch(state, key, n_online, updates):
        def step(state, k):
            k_off, k_on = jax.random.split(k)
            i_off = jax.random.randint(k_off, (BATCH,), 0, offline.obs.shape[0])
            i_on = jax.random.randint(k_on, (BATCH,), 0, n_online)
            state, m = density.update(state, as_batch(offline.obs[i_off], offline.action[i_off]),
                                      as_batch(on_obs[i_on], on_act[i_on]), hp)
            return state, (m["loss"], m["w_offline_mean"], m["w_online_mean"])

        return jax.lax.scan(step, state, jax.random.split(key, updates))

    rows, key = [], jax.random.key(1000 + seed)
    for e in range(1, epochs + 1):
        key, k = jax.random.split(key)
        updates = STEPS * (FIRST_EPOCH_MULTIPLIER if e == 1 else 1)
        state, (loss, w_off, w_on) = epoch(state, k, e * STEPS, updates)
        loss, w_off, w_on = (np.asarray(x, np.float64) for x in (loss, w_off, w_on))
        rows.append({"epoch": e, "updates": updates, "loss": loss.mean(), "w_offline_mean": w_off.mean(),
                     "w_online_mean": w_on.mean(), "loss_last100": loss[-100:].mean(),
                     "w_offline_mean_last100": w_off[-100:].mean()})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--task", default="halfcheetah-medium")
    p.add_argument("--ensemble", default=None, help="a shipped ensemble's task name or a file (default: --task)")
    p.add_argument("--size", type=int, default=100_000, help="transitions of a dataset generated for this")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--schemes", nargs="+", choices=INIT_SCHEMES, default=list(INIT_SCHEMES))
    a = p.parse_args(argv)
    if a.epochs < 2 or a.seeds < 1 or a.size < 1:
        p.error(f"need --epochs >= 2, --seeds >= 1 and --size >= 1, got {a.epochs}, {a.seeds}, {a.size}")
    st = P.Stages(a.task, "data", C.DataConfig(size=a.size), C.PretrainConfig(), C.FinetuneConfig(), Path("."))
    dataset, info = P.resolve(st)
    offline = dataset.transitions
    online = online_stream(a.task, a.ensemble or a.task, offline, a.epochs)
    runs, summary = [], {}
    for scheme in a.schemes:
        for seed in range(a.seeds):
            rows = fit(scheme, seed, offline, online, a.epochs)
            runs.append({"scheme": scheme, "seed": seed, "epochs": rows})
            later = rows[1:]
            print(f"{scheme} seed {seed}: epochs 2-{a.epochs} loss {np.mean([r['loss'] for r in later]):.3f}, "
                  f"w on offline data {np.mean([r['w_offline_mean'] for r in later]):.2f}", flush=True)
        later = [r for run in runs if run["scheme"] == scheme for r in run["epochs"][1:]]
        summary[scheme] = {"loss_epochs_2_on": float(np.mean([r["loss"] for r in later])),
                           "w_offline_mean_epochs_2_on": float(np.mean([r["w_offline_mean"] for r in later])),
                           "epochs_with_positive_loss": int(sum(r["loss"] > 0 for r in later)),
                           "epochs": len(later)}
    write_json(a.out, {**record_header("density_init"), "task": a.task, "ensemble": a.ensemble or a.task,
                       "dataset": {"source": info.source, "n_transitions": info.n_transitions},
                       "epochs": a.epochs, "seeds": a.seeds, "summary": summary, "runs": runs})
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
