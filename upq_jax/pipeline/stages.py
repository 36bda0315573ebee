"""The pipeline's stages data -> pretrain -> finetune -> report, run into one results folder.

Layout of a results folder (default ``results/<task>/<preset>``)::

    config.json                 what was asked for (task, preset, every stage's config)
    dataset.json                which dataset was used (source, path, statistics)
    pretrain/  stage.json, metrics.jsonl, ckpt/, ensemble.msgpack, devices.json, done.json
    finetune/  stage.json, metrics.jsonl, ckpt/, devices.json, done.json
    summary.json, summary.md, curves.png

A stage whose ``done.json`` carries the same fingerprint (its config and everything upstream)
is skipped; an unfinished stage resumes from its latest checkpoint; a stage whose fingerprint
differs stops with an error unless ``force`` is set (then it and the stages after it are redone).
"""

from __future__ import annotations

from concurrent.futures import Future
from pathlib import Path

import jax
import numpy as np

from upq_jax import config as C
from upq_jax import tracking
from upq_jax.agents import cql
from upq_jax.checkpoint import Checkpointer, write_json
from upq_jax.data import Dataset, DatasetInfo
from upq_jax.envs import make_env, normalized_score, parse_task
from upq_jax.networks import AgentSpec
from upq_jax.pipeline import compile_ahead
from upq_jax.pipeline.datasets import check_data, data_fingerprint, stage_data
from upq_jax.pipeline.folder import (
    Log,
    finetune_fingerprints,
    prepare_out,
    pretrain_fingerprints,
    record_config,
    record_device,
    stage_dir,
)
from upq_jax.pipeline.placement import eval_site, host_worker
from upq_jax.pipeline.report import report
from upq_jax.pipeline.restore import restore_pretraining
from upq_jax.pipeline.settings import Stages
from upq_jax.pipeline.sweep import base_keys, make_sweep, run_grid, sweep_arrays
from upq_jax.training import finetune as F
from upq_jax.training import pretrain, runner, stagger
from upq_jax.training.evaluate import on_host
from upq_jax.training.sharding import default_mesh


def cql_config(cfg: C.PretrainConfig, spec: AgentSpec) -> cql.CQLConfig:
    """The CQL agents' static settings of a pretraining stage with `spec`'s networks."""
    return cql.CQLConfig(spec, cfg.num_random, cfg.with_lagrange, cfg.deterministic_backup, cfg.next_actions_at,
                         cfg.bc_steps, cfg.net_init)


def stage_pretrain(st: Stages, dataset: Dataset, info: DatasetInfo, log: Log = print) -> Path:
    cfg = st.pretrain
    data = data_fingerprint(info)
    fp, legacy = pretrain_fingerprints(cfg, data)
    d, done = stage_dir(st.out, "pretrain", fp, st.force, log, data, legacy)
    ens_path = d / "ensemble.msgpack"
    if done:
        return ens_path
    env = make_env(st.task, cfg.backend)
    spec = AgentSpec(env.obs_dim, env.action_dim, cfg.hidden, cfg.precision, cfg.log_std_min)
    if cfg.normalize_obs:
        spec = pretrain.obs_normalization(dataset, spec)
    ccfg = cql_config(cfg, spec)
    hp = cql.CQLHParams.create(env.action_dim, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr,
                               alpha_lr=cfg.actor_lr, min_q_weight=cfg.min_q_weight,
                               lagrange_threshold=cfg.lagrange_threshold)
    key = jax.random.key(cfg.seed)
    k_init, k_train, k_eval = jax.random.split(key, 3)
    states = pretrain.init_agents(k_init, ccfg, cfg.n_agents)
    epoch_fn = pretrain.make_epoch_fn(cfg.steps_per_epoch, cfg.batch_size, mesh=default_mesh(cfg.n_agents))
    eval_fn = pretrain.make_eval_fn(env, spec, cfg.eval_episodes)
    site = eval_site(cfg)
    env_name = parse_task(st.task)[0]
    log(f"[pretrain] {cfg.n_agents} CQL agents x {cfg.epochs} epochs x {cfg.steps_per_epoch} updates "
        f"on {info.n_transitions} transitions ({jax.default_backend()}); evaluation every {cfg.eval_every} "
        f"epochs on the " + ("host CPU, beside training" if site == "host" else "training device"))

    bound = pretrain.q_bound(dataset.transitions.reward, float(hp.gamma), cfg.q_limit)

    def diverging(m):
        i = pretrain.diverging_agent(m["q_data"], bound)
        if i is None:
            return None
        return (f"agent {i}'s mean Q on the data's actions reached {float(m['q_data'][i]):.4g}, past +-{bound:.4g} "
                f"({cfg.q_limit:g} x max(1, max|r|) / (1 - gamma))",
                "its critic diverges: another --pretrain.seed or --pretrain.min-q-weight may train "
                "(--pretrain.q-limit 0: no limit)")

    def eval_row(returns):
        agent_ret, ens_ret = (np.asarray(x) for x in returns)
        return {
            "return_agents": agent_ret.mean(1), "score_agents": normalized_score(env_name, agent_ret.mean(1)),
            "return_ensemble": float(ens_ret.mean()), "return_ensemble_std": float(ens_ret.std()),
            "score_ensemble": float(normalized_score(env_name, ens_ret.mean())),
        }

    def evaluate(states, e):
        return eval_row(eval_fn(states.actor, jax.random.fold_in(k_eval, e)))

    def epoch(states, e):
        # the agents after e epochs are evaluated before epoch e + 1 (device) or beside epoch e + 1
        # and the next ones (host: the runner merges the evaluation when it is done)
        due = e > 0 and e % cfg.eval_every == 0
        if due and worker is not None:
            prior = worker.submit(lambda a, k: eval_row(on_host(eval_fn, a, k)), states.actor,
                                  jax.random.fold_in(k_eval, e))
        elif due:
            prior = evaluate(states, e)
        keys = jax.random.split(jax.random.fold_in(k_train, e), cfg.n_agents)
        states, m = epoch_fn(states, keys, dataset, hp)
        m = {k: np.asarray(v) for k, v in m.items()}
        if due:
            m["prior_eval"] = prior
        return states, m

    ckpt = Checkpointer(d / "ckpt", background=True)
    record_device(d, ckpt)
    tracker = tracking.open_tracker(st.log, st.out, "pretrain", st.task, st.preset, tracking.agent_runs(cfg.n_agents),
                                    C.to_dict(cfg), st.wandb)
    loop = runner.EpochLoop(
        name="pretrain", n_epochs=cfg.epochs, steps_per_epoch=cfg.steps_per_epoch, epoch_fn=epoch,
        eval_fn=evaluate, eval_every=cfg.eval_every, deferred_eval=True, checkpointer=ckpt,
        ckpt_every=cfg.ckpt_every, metrics_path=d / "metrics.jsonl", progress=st.progress,
        postfix=lambda rows: _latest(rows, ("critic_loss", "return_ensemble"), "{:.1f}"), on_row=tracker.on_row,
        check=diverging,
    )
    with host_worker(site) as worker, tracker:
        states, rows = runner.run(loop, states, resume=True)
    pretrain.save_ensemble(ens_path, states, {"task": st.task, "dataset": data_fingerprint(info)})
    last = next((r for r in reversed(rows) if "return_ensemble" in r), {})
    write_json(d / "done.json", {"fingerprint": fp, "final_eval": last})
    log(f"[pretrain] wrote {ens_path}")
    return ens_path


# ----------------------------------------------------------------------------- finetune
def stage_finetune(st: Stages, dataset: Dataset, info: DatasetInfo, ensemble_path: Path,
                   log: Log = print, ahead: Future | None = None) -> Path:
    """Fine-tune from the ensemble file; `ahead` (`compile_ahead.start`) may hold the epoch
    programs compiled beside the pretraining."""
    cfg = st.finetune
    data = data_fingerprint(info)
    fp, legacy = finetune_fingerprints(cfg, data, ensemble_path)
    d, done = stage_dir(st.out, "finetune", fp, st.force, log, data, legacy)
    if done:
        return d
    env = make_env(st.task, cfg.backend)
    spec, params, n_members = pretrain.load_members(ensemble_path, env, st.task)
    sw = make_sweep(st, spec, n_members, env)
    spec, runs, eval_on, loop_cfg, mesh = sw.spec, sw.runs, sw.eval_on, sw.loop, sw.mesh  # spec at cfg.precision
    k_eval = base_keys(cfg)[1]
    offline = dataset.transitions
    states, hps = sweep_arrays(sw, params, offline)
    write_json(d / "stage.json", {"fingerprint": fp, "data": data, "runs": runs})
    staggered = cfg.schedule == "staggered"
    if staggered:
        stagger.check_runs(len(runs), mesh)
        states = stagger.split(states)
    compiled = compile_ahead.result(ahead, log, spec)
    train_fn = compile_ahead.prefer(compiled.get("train_fn"), sw.train_fn)
    train_eval_fn = compile_ahead.prefer(compiled.get("train_eval_fn"), sw.train_eval_fn)
    eval_fn = compile_ahead.prefer(compiled.get("eval_fn"), sw.eval_fn)
    staggered_epoch = stagger.make_epoch(env, loop_cfg, cfg.epochs) if staggered else None
    env_name = parse_task(st.task)[0]
    where = f"{mesh.size} devices" if mesh is not None else f"1 {jax.default_backend()} device"
    log(f"[finetune] {len(runs)} runs (betas {list(cfg.betas)} x {cfg.seeds} seeds; runs of one seed share "
        f"its random stream) x {cfg.epochs} epochs of {cfg.env_steps_per_epoch} env steps, "
        f"sampling={cfg.sampling}, backend={cfg.backend}, on {where}; evaluation on the "
        + {"host": "host CPU, beside training", "train": "training device, during training"}.get(
            eval_on, "training device, during collection")
        + ("; staggered: two halves of the runs half an epoch apart" if staggered else ""))

    run_seeds = jax.numpy.asarray([r["seed"] for r in runs])

    def eval_keys(e):
        """[R] keys of the evaluation after e epochs: one per seed (its betas play the same
        episodes), whatever else the sweep holds, so a run alone evaluates as in the sweep."""
        return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(jax.random.fold_in(k_eval, e), run_seeds)

    def eval_row(ret, env_steps):
        """returns [R, E] of the policy after `env_steps` [R] online steps -> metrics-row fields."""
        ret = np.asarray(ret)
        return {"return": ret.mean(1), "return_std": ret.std(1), "score": normalized_score(env_name, ret.mean(1)),
                "eval_env_steps": np.asarray(env_steps)}

    def epoch(states, e):
        # the policy after e epochs is evaluated while epoch e + 1 collects with it
        n_chunks = cfg.first_epoch_multiplier if e == 0 else 1
        due = e % cfg.eval_every == 0
        if staggered:
            states, m, start_steps, env_steps = staggered_epoch(states, hps, offline, e, n_chunks,
                                                                eval_keys(e) if due else None)
            return states, epoch_row(m, start_steps, env_steps)
        start_steps = states.env_steps
        if due and worker is not None:
            pending = worker.submit(lambda a, k: np.asarray(F.host_eval(env, spec, cfg.eval_episodes, a, k)),
                                    states.agent.actor, eval_keys(e))
            states, m = train_fn(states, hps, offline, n_chunks)
            m = {**m, "eval_return": pending.result()}
        elif due:
            states, m = train_eval_fn(states, hps, offline, n_chunks, eval_keys(e))
        else:
            states, m = train_fn(states, hps, offline, n_chunks)
        return states, epoch_row(m, start_steps, states.env_steps)

    def epoch_row(m, start_steps, env_steps):
        """An epoch's metrics [R] (and the evaluation of the policy it started from, after
        `start_steps` [R] env steps) -> its metrics-row fields, after `env_steps` [R]."""
        m = {k: np.asarray(v) for k, v in m.items()}
        if "eval_return" in m:
            m["prior_eval"] = eval_row(m.pop("eval_return"), start_steps)
        ep = m.pop("train_episodes")
        total = m.pop("train_return_sum")  # mean return of the episodes that ended this epoch
        m["train_return"] = np.array([t / k if k else None for t, k in zip(total, ep, strict=False)], dtype=object)
        m["train_episodes"] = ep
        m["env_steps"] = np.asarray(env_steps)
        return m

    def evaluate(states, e):
        states = stagger.runs(states) if staggered else states
        return eval_row(eval_fn(states.agent.actor, eval_keys(e)), states.env_steps)

    ckpt = Checkpointer(d / "ckpt", background=True)
    record_device(d, ckpt)
    tracker = tracking.open_tracker(st.log, st.out, "finetune", st.task, st.preset, tracking.sweep_runs(runs),
                                    {**C.to_dict(cfg), "ensemble": str(ensemble_path)}, st.wandb)
    loop = runner.EpochLoop(
        name="finetune", n_epochs=cfg.epochs, steps_per_epoch=cfg.updates_per_epoch, epoch_fn=epoch,
        eval_fn=evaluate, eval_every=cfg.eval_every, eval_initial=True, deferred_eval=True,
        checkpointer=ckpt, ckpt_every=cfg.ckpt_every,
        metrics_path=d / "metrics.jsonl", progress=st.progress,
        postfix=lambda rows: _latest(rows, ("return",), "{:.0f}"), on_row=tracker.on_row,
    )
    with host_worker(eval_on) as worker, tracker:
        states, rows = runner.run(loop, states, resume=True)
    write_json(d / "done.json", {"fingerprint": fp, "runs": runs, "wall_s": rows[-1]["wall_s"] if rows else 0.0})
    return d


def _latest(rows: list[dict], keys: tuple[str, ...], fmt: str) -> dict:
    """Progress-bar fields: each key's mean in the newest row that has it."""
    out = {}
    for k in keys:
        row = next((r for r in reversed(rows) if r.get(k) is not None), None)
        if row is not None:
            out[k] = fmt.format(float(np.nanmean(np.asarray(row[k], dtype=float))))
    return out


def stage_report(st: Stages, log: Log = print) -> dict:
    return report(st.out, st.task, st.preset, log=log)


def run_all(st: Stages, upto: str = "report", ensemble: Path | None = None, log: Log = print,
            pretrained_from: Path | None = None) -> dict | None:
    """Run the stages in order up to `upto` ("data", "pretrain", "finetune" or "report"); with
    `ensemble`, fine-tuning starts from that file instead of a pretraining stage; with
    `pretrained_from` (a published results folder), the pretraining stage is restored from it
    (`upq_jax.pipeline.restore`) instead of run."""
    check_data(st)
    tracking.check_loggers(st.log)
    if st.finetune.schedule == "staggered" and upto in ("finetune", "report"):  # before any stage runs
        n_runs = len(run_grid(st.finetune))
        stagger.check_runs(n_runs, default_mesh(n_runs))
    prepare_out(st)
    dataset, info = stage_data(st, log)
    if upto == "data":
        return None
    if pretrained_from is not None:
        restore_pretraining(st, info, pretrained_from, log=log)
    # an ensemble of another shape than the pretraining's would compile its own programs
    ahead = compile_ahead.start(st, dataset) if upto != "pretrain" and ensemble is None else None
    try:
        ens = ensemble if ensemble is not None else stage_pretrain(st, dataset, info, log)
        if upto != "pretrain":
            stage_finetune(st, dataset, info, Path(ens), log, ahead)
    except BaseException:  # Ctrl-C, an error: the process exits once the compile has ended
        compile_ahead.stopping(ahead, log)
        raise
    record_config(st)  # every stage run so far accepted these settings
    if upto in ("pretrain", "finetune"):
        return None
    return stage_report(st, log)
