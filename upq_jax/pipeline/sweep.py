"""A fine-tuning sweep before its arrays: its settings, its runs (betas x seeds) and its jitted
programs (`make_sweep`), and the runs' first states from an ensemble's parameters
(`sweep_arrays`). `stages.stage_finetune` runs it; `compile_ahead` compiles its programs from
the arrays' shapes."""

from __future__ import annotations

import dataclasses

import jax

from upq_jax import config as C
from upq_jax import pytree
from upq_jax.agents import upq
from upq_jax.envs import make_env
from upq_jax.networks import AgentSpec
from upq_jax.pipeline.placement import eval_site
from upq_jax.pipeline.settings import Stages
from upq_jax.replay import density
from upq_jax.training import finetune as F
from upq_jax.training.sharding import default_mesh


def run_grid(cfg: C.FinetuneConfig) -> list[dict]:
    """The runs axis: seeds x betas, seed-major."""
    return [{"beta": float(b), "seed": s} for s in range(cfg.seeds) for b in cfg.betas]


def base_keys(cfg: C.FinetuneConfig) -> tuple[jax.Array, jax.Array]:
    """(the key the runs' keys fold their seeds into, the key of the evaluations) of `cfg.seed`."""
    k_runs, k_eval = jax.random.split(jax.random.key(cfg.seed))
    return k_runs, k_eval


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A fine-tuning sweep's settings and programs, before its arrays (`sweep_arrays`)."""

    cfg: C.FinetuneConfig
    env: object
    spec: AgentSpec
    n_members: int
    runs: list
    loop: F.LoopConfig
    eval_on: str
    mesh: object
    train_fn: object
    """epochs without an evaluation"""
    train_eval_fn: object
    """epochs that evaluate the policy they start from"""
    eval_fn: object
    """the final policy's evaluation"""


def make_sweep(st: Stages, spec: AgentSpec, n_members: int, env=None) -> Sweep:
    """The sweep `st.finetune` asks for, of ensembles of `n_members` members of `spec`'s shape
    (on `env`, default the task's env at the sweep's backend)."""
    cfg = st.finetune
    spec = dataclasses.replace(spec, precision=cfg.precision)
    env = make_env(st.task, cfg.backend) if env is None else env
    runs = run_grid(cfg)
    eval_on = eval_site(cfg)
    loop = F.LoopConfig(cfg.env_steps_per_epoch, cfg.updates_per_epoch, cfg.batch_size,
                        cfg.density_batch_size, cfg.sampling, eval_episodes=cfg.eval_episodes,
                        eval_in="train" if eval_on == "train" else "collect",
                        reset_each_epoch=cfg.reset_each_epoch)
    mesh = default_mesh(len(runs))
    return Sweep(cfg, env, spec, n_members, runs, loop, eval_on, mesh,
                 train_fn=F.make_epoch_fn(env, loop, mesh=mesh),
                 train_eval_fn=F.make_epoch_fn(env, loop, mesh=mesh, evaluate=True),
                 eval_fn=F.make_eval_fn(env, spec, cfg.final_eval_episodes, mesh=mesh))


def sweep_arrays(sw: Sweep, params: dict, offline) -> tuple[F.FinetuneState, F.FinetuneHParams]:
    """The runs' first states [R] from the ensemble's stacked `params` (`pretrain.load_ensemble`)
    and their hyperparameters [R]."""
    cfg = sw.cfg
    agent = upq.from_members(upq.UPQConfig(sw.spec, sw.n_members, cfg.target), params["actor"], params["critic"],
                             init_alpha=cfg.init_alpha)
    capacity = cfg.online_capacity or cfg.epochs * cfg.env_steps_per_epoch
    k_runs = base_keys(cfg)[0]
    run_keys = jax.numpy.stack([jax.random.fold_in(k_runs, r["seed"]) for r in sw.runs])
    states = F.init_runs(run_keys, agent, offline, sw.env, sw.loop, capacity, cfg.init_online_fraction,
                         density_init=cfg.density_init)
    hps = pytree.stack([
        F.FinetuneHParams(
            upq.UPQHParams.create(sw.env.action_dim, beta=r["beta"], gamma=cfg.gamma, tau=cfg.tau,
                                  actor_lr=cfg.lr, critic_lr=cfg.lr, alpha_lr=cfg.lr),
            density.DensityHParams.create(lr=cfg.lr, temperature=cfg.temperature),
        ) for r in sw.runs
    ])
    return states, hps
