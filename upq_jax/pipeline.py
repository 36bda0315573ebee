"""The product: stages data -> pretrain -> finetune -> report, cached in one results folder.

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

import contextlib
import dataclasses
import json
import os
import shutil
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np

from upq_jax import config as C
from upq_jax import cql, density, pretrain, pytree, runner, upq
from upq_jax import finetune as F
from upq_jax.checkpoint import Checkpointer, read_jsonl, write_json
from upq_jax.data import Dataset, DatasetInfo, resolve_dataset
from upq_jax.envs import make_env, normalized_score, parse_task
from upq_jax.evaluate import on_host
from upq_jax.networks import AgentSpec
from upq_jax.paper import method_name
from upq_jax.sharding import default_mesh

Log = Callable[[str], None]


class ResultsFolderError(ValueError):
    """The results folder holds something else, or cannot be written."""


@dataclasses.dataclass
class Stages:
    """Everything one pipeline run needs."""

    task: str
    preset: str
    data: C.DataConfig
    pretrain: C.PretrainConfig
    finetune: C.FinetuneConfig
    out: Path
    force: bool = False
    progress: bool = True

    def __post_init__(self):
        for section in ("data", "pretrain", "finetune"):
            C.validate(section, getattr(self, section))


def default_out(task: str, preset: str) -> Path:
    return Path("results") / task / preset


def _check_writable(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write_probe"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ResultsFolderError(
            f"results folder {path} is not writable ({e.strerror}); choose another with --out"
        ) from None


def prepare_out(st: Stages) -> Path:
    """Create/validate the results folder: a different task or preset there is an error."""
    out = st.out
    _check_writable(out)
    cfg_path = out / "config.json"
    want = {"task": st.task, "preset": st.preset}
    if cfg_path.exists():
        have = json.loads(cfg_path.read_text())
        if {k: have.get(k) for k in want} != want and not st.force:
            raise ResultsFolderError(
                f"{out} holds results of task={have.get('task')} preset={have.get('preset')}; "
                "pass --force to overwrite or choose another --out"
            )
    else:
        record_config(st)
    return out


def record_config(st: Stages) -> None:
    """config.json: the settings behind the folder's results (rewritten once stages accept them)."""
    write_json(st.out / "config.json", {"task": st.task, "preset": st.preset, "data": C.to_dict(st.data),
                                        "pretrain": C.to_dict(st.pretrain), "finetune": C.to_dict(st.finetune)})


def _stage_dir(out: Path, name: str, fp: str, force: bool, log: Log) -> tuple[Path, bool]:
    """(folder, done) for a stage; clears it when forced or when it belongs to another config."""
    d = out / name
    done, stage = d / "done.json", d / "stage.json"
    if d.exists():
        old = json.loads(stage.read_text()).get("fingerprint") if stage.exists() else None
        if force or (old is not None and old != fp):
            if not force:
                raise ResultsFolderError(
                    f"{d} was made with a different {name} config (or upstream data); "
                    "pass --force to redo it or choose another --out"
                )
            log(f"[{name}] --force: removing {d}")
            shutil.rmtree(d)
        elif done.exists():
            log(f"[{name}] done already ({d}); skipping")
            return d, True
        elif stage.exists():
            log(f"[{name}] resuming unfinished stage in {d}")
    d.mkdir(parents=True, exist_ok=True)
    write_json(stage, {"fingerprint": fp})
    return d, False


def _record_device(d: Path, ckpt: Checkpointer) -> None:
    """``d/devices.json``: which device ran which epochs of the stage, as
    [{"device", "first_epoch"}], one entry per process that resumed it (epochs a process
    ran past its last checkpoint are redone by the next, which replaces its entry)."""
    path, first = d / "devices.json", (ckpt.latest_step() or 0) + 1
    seen = json.loads(path.read_text()) if path.exists() else []
    seen = [x for x in seen if x["first_epoch"] < first] + [{"device": jax.devices()[0].device_kind,
                                                             "first_epoch": first}]
    write_json(path, seen)


def format_devices(devices: list[dict], n_epochs: int) -> str:
    """[{"device", "first_epoch"}] -> "A" or "A (epochs 1-620), B (621-1000)"; epochs before
    the first entry (a stage begun before devices.json existed) are "unrecorded"; consecutive
    processes on the same kind of device make one range."""
    if devices and devices[0]["first_epoch"] > 1:
        devices = [{"device": "unrecorded", "first_epoch": 1}, *devices]
    devices = [x for i, x in enumerate(devices) if i == 0 or x["device"] != devices[i - 1]["device"]]
    if len(devices) <= 1:
        return devices[0]["device"] if devices else "unrecorded"
    ends = [x["first_epoch"] - 1 for x in devices[1:]] + [n_epochs]
    return ", ".join(f"{x['device']} ({'epochs ' if i == 0 else ''}{x['first_epoch']}-{end})"
                     for i, (x, end) in enumerate(zip(devices, ends, strict=True)))


# ----------------------------------------------------------------------------- data
def resolve(st: Stages, log: Log = print) -> tuple[Dataset, DatasetInfo]:
    """The task's dataset: --dataset, D4RL folder, Minari, generated cache, else generate it."""
    from upq_jax.data import default_paths
    from upq_jax.generate import build_dataset, cache_mismatch

    d = st.data

    def generate(task, path):
        log(f"[data] generating {task} into {path}")
        build_dataset(task, path, size=d.size, backend=d.backend, seed=d.seed, progress=st.progress, log=log)

    # a dataset generated with other settings lives in its own folder and never shadows the
    # default one (e.g. n5000-seed1-mjx/); a file made from older behaviour policies is remade
    parts = ([f"n{d.size}"] * (d.size is not None) + [f"seed{d.seed}"] * (d.seed != 0)
             + [d.backend] * (d.backend != "mujoco"))
    cache = default_paths()["cache"] / "-".join(parts) if parts else None
    return resolve_dataset(st.task, dataset_path=d.dataset, cache_dir=cache, generate_fn=generate, log=log,
                           cache_check=lambda path: cache_mismatch(st.task, path, d.size, d.backend, d.seed))


def stage_data(st: Stages, log: Log = print) -> tuple[Dataset, DatasetInfo]:
    dataset, info = resolve(st, log)
    write_json(st.out / "dataset.json", dataclasses.asdict(info))
    return dataset, info


def format_datasets(infos: list[dict]) -> str:
    """A Markdown table of dataset statistics (rows are `DatasetInfo` dicts)."""
    lines = ["| task | source | transitions | episodes | return mean +- std | normalised |",
             "|---|---|---|---|---|---|"]
    for i in infos:
        score = "-" if i.get("score_mean") is None else f"{i['score_mean']:.1f} +- {i['score_std']:.1f}"
        lines.append(f"| {i['task']} | {i['source']} | {i['n_transitions']} | {i['n_episodes']} | "
                     f"{i['return_mean']:.1f} +- {i['return_std']:.1f} | {score} |")
    return "\n".join(lines)


def _data_fingerprint(info: DatasetInfo) -> dict:
    return {"source": info.source, "path": str(info.path), "n": info.n_transitions,
            "return_mean": info.return_mean}


# ----------------------------------------------------------------------------- pretrain
def stage_pretrain(st: Stages, dataset: Dataset, info: DatasetInfo, log: Log = print) -> Path:
    cfg = st.pretrain
    fp = C.fingerprint(cfg, _data_fingerprint(info))
    d, done = _stage_dir(st.out, "pretrain", fp, st.force, log)
    ens_path = d / "ensemble.msgpack"
    if done:
        return ens_path
    env = make_env(st.task, cfg.backend)
    spec = AgentSpec(env.obs_dim, env.action_dim, cfg.hidden)
    ccfg = cql.CQLConfig(spec, cfg.num_random, cfg.with_lagrange, cfg.deterministic_backup,
                         cfg.next_actions_at, cfg.bc_steps)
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
        # the agents after e epochs are evaluated beside (host) or before (device) epoch e + 1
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
            m["prior_eval"] = prior.result() if worker is not None else prior
        return states, m

    ckpt = Checkpointer(d / "ckpt")
    _record_device(d, ckpt)
    loop = runner.EpochLoop(
        name="pretrain", n_epochs=cfg.epochs, steps_per_epoch=cfg.steps_per_epoch, epoch_fn=epoch,
        eval_fn=evaluate, eval_every=cfg.eval_every, deferred_eval=True, checkpointer=ckpt,
        ckpt_every=cfg.ckpt_every, metrics_path=d / "metrics.jsonl", progress=st.progress,
        postfix=lambda rows: _latest(rows, ("critic_loss", "return_ensemble"), "{:.1f}"),
    )
    with host_worker(site) as worker:
        states, rows = runner.run(loop, states, resume=True)
    pretrain.save_ensemble(ens_path, states, {"task": st.task, "dataset": _data_fingerprint(info)})
    last = next((r for r in reversed(rows) if "return_ensemble" in r), {})
    write_json(d / "done.json", {"fingerprint": fp, "final_eval": last})
    log(f"[pretrain] wrote {ens_path}")
    return ens_path


# ----------------------------------------------------------------------------- finetune
def run_grid(cfg: C.FinetuneConfig) -> list[dict]:
    """The runs axis: seeds x betas, seed-major."""
    return [{"beta": float(b), "seed": s} for s in range(cfg.seeds) for b in cfg.betas]


def stage_finetune(st: Stages, dataset: Dataset, info: DatasetInfo, ensemble_path: Path,
                   log: Log = print) -> Path:
    cfg = st.finetune
    fp = C.fingerprint(cfg, _data_fingerprint(info), str(ensemble_path), _file_stamp(ensemble_path))
    d, done = _stage_dir(st.out, "finetune", fp, st.force, log)
    if done:
        return d
    spec, params, _ = pretrain.load_ensemble(ensemble_path)
    n = int(params["log_alpha"].shape[0])
    agent = upq.from_members(upq.UPQConfig(spec, n, cfg.target), params["actor"], params["critic"],
                             init_alpha=cfg.init_alpha)
    env = make_env(st.task, cfg.backend)
    if (env.obs_dim, env.action_dim) != (spec.obs_dim, spec.action_dim):
        raise ValueError(f"{ensemble_path}: ensemble dims ({spec.obs_dim}, {spec.action_dim}) do not "
                         f"match {st.task} ({env.obs_dim}, {env.action_dim})")
    runs = run_grid(cfg)
    eval_on = eval_site(cfg)
    loop_cfg = F.LoopConfig(cfg.env_steps_per_epoch, cfg.updates_per_epoch, cfg.batch_size,
                            cfg.density_batch_size, cfg.sampling, eval_episodes=cfg.eval_episodes,
                            eval_in="train" if eval_on == "train" else "collect")
    capacity = cfg.online_capacity or cfg.epochs * cfg.env_steps_per_epoch
    key = jax.random.key(cfg.seed)
    k_runs, k_eval = jax.random.split(key)
    run_keys = jax.numpy.stack([jax.random.fold_in(k_runs, r["seed"]) for r in runs])
    offline = dataset.transitions
    states = F.init_runs(run_keys, agent, offline, env, loop_cfg, capacity, cfg.init_online_fraction)
    hps = pytree.stack([
        F.FinetuneHParams(
            upq.UPQHParams.create(env.action_dim, beta=r["beta"], gamma=cfg.gamma, tau=cfg.tau,
                                  actor_lr=cfg.lr, critic_lr=cfg.lr, alpha_lr=cfg.lr),
            density.DensityHParams.create(lr=cfg.lr, temperature=cfg.temperature),
        ) for r in runs
    ])
    write_json(d / "stage.json", {"fingerprint": fp, "runs": runs})
    mesh = default_mesh(len(runs))
    train_fn = F.make_epoch_fn(env, loop_cfg, mesh=mesh)
    train_eval_fn = F.make_epoch_fn(env, loop_cfg, mesh=mesh, evaluate=True)
    eval_fn = F.make_eval_fn(env, spec, cfg.eval_episodes, mesh=mesh)
    env_name = parse_task(st.task)[0]
    where = f"{mesh.size} devices" if mesh is not None else f"1 {jax.default_backend()} device"
    log(f"[finetune] {len(runs)} runs (betas {list(cfg.betas)} x {cfg.seeds} seeds; runs of one seed share "
        f"its random stream) x {cfg.epochs} epochs of {cfg.env_steps_per_epoch} env steps, "
        f"sampling={cfg.sampling}, backend={cfg.backend}, on {where}; evaluation on the "
        + {"host": "host CPU, beside training", "train": "training device, during training"}.get(
            eval_on, "training device, during collection"))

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
        start_steps = states.env_steps
        due = e % cfg.eval_every == 0
        if due and worker is not None:
            pending = worker.submit(lambda a, k: np.asarray(F.host_eval(env, spec, cfg.eval_episodes, a, k)),
                                    states.agent.actor, eval_keys(e))
            states, m = train_fn(states, hps, offline, n_chunks)
            m = {**m, "eval_return": pending.result()}
        elif due:
            states, m = train_eval_fn(states, hps, offline, n_chunks, eval_keys(e))
        else:
            states, m = train_fn(states, hps, offline, n_chunks)
        m = {k: np.asarray(v) for k, v in m.items()}
        if "eval_return" in m:
            m["prior_eval"] = eval_row(m.pop("eval_return"), start_steps)
        ep = m.pop("train_episodes")
        total = m.pop("train_return_sum")  # mean return of the episodes that ended this epoch
        m["train_return"] = np.array([t / k if k else None for t, k in zip(total, ep, strict=False)], dtype=object)
        m["train_episodes"] = ep
        m["env_steps"] = np.asarray(states.env_steps)
        return states, m

    def evaluate(states, e):
        return eval_row(eval_fn(states.agent.actor, eval_keys(e)), states.env_steps)

    ckpt = Checkpointer(d / "ckpt")
    _record_device(d, ckpt)
    loop = runner.EpochLoop(
        name="finetune", n_epochs=cfg.epochs, steps_per_epoch=cfg.updates_per_epoch, epoch_fn=epoch,
        eval_fn=evaluate, eval_every=cfg.eval_every, eval_initial=True, deferred_eval=True,
        checkpointer=ckpt, ckpt_every=cfg.ckpt_every,
        metrics_path=d / "metrics.jsonl", progress=st.progress,
        postfix=lambda rows: _latest(rows, ("return",), "{:.0f}"),
    )
    with host_worker(eval_on) as worker:
        states, rows = runner.run(loop, states, resume=True)
    write_json(d / "done.json", {"fingerprint": fp, "runs": runs, "wall_s": rows[-1]["wall_s"] if rows else 0.0})
    return d


# Fine-tuning's auto evaluates in the training scan from this many runs (C MuJoCo, beside an
# accelerator). Twelfth lease's H100, hopper, one process: 16 runs 2.95 s per epoch there
# against 3.35 s in the collection; 1 run 1.47 s against 1.13 (two callbacks per step cost more
# than the 10 envs' physics they hide). Run counts between were not measured.
TRAIN_EVAL_MIN_RUNS = 16


def eval_site(cfg: C.PretrainConfig | C.FinetuneConfig) -> str:
    """Where a stage evaluates: "host" (a CPU worker thread beside the accelerator) or on the
    training device ("device" when pretraining; "collect" or "train" when fine-tuning: in the
    collection's or the training's scan).

    "auto" is the host for pretraining beside an accelerator (C MuJoCo backend). For
    fine-tuning it is the training scan for sweeps of `TRAIN_EVAL_MIN_RUNS` runs or more beside
    an accelerator with the C MuJoCo backend (the evaluation's physics then overlaps the
    updates), else the collection scan (also on a CPU-only machine, whose cores the physics and
    the update share: one run 41.8 s per small epoch there against 37.2). The host site lost to
    the collection on one H100 host (16 runs: 5.92 s against 4.95) and won on another (3.19
    against 3.34); for one run it is slower (1.89 s against 1.31)."""
    finetune = isinstance(cfg, C.FinetuneConfig)
    stage, inline = ("finetune", "collect") if finetune else ("pretrain", "device")
    try:
        jax.devices("cpu")
        host_ok = True
    except RuntimeError:  # JAX_PLATFORMS names no cpu platform
        host_ok = False
    if cfg.eval_on == "host" and cfg.backend != "mujoco":
        raise ValueError(f"--{stage}.eval-on host needs --{stage}.backend mujoco (the host steps C MuJoCo), "
                         f"got {cfg.backend}; use --{stage}.eval-on {inline}")
    if cfg.eval_on == "host" and not host_ok:
        raise ValueError(f"--{stage}.eval-on host needs JAX's cpu platform, which JAX_PLATFORMS leaves out; "
                         f"add cpu to it or use --{stage}.eval-on {inline}")
    if cfg.eval_on != "auto":
        return cfg.eval_on
    beside_accelerator = cfg.backend == "mujoco" and jax.default_backend() != "cpu"
    if finetune:
        return "train" if beside_accelerator and len(cfg.betas) * cfg.seeds >= TRAIN_EVAL_MIN_RUNS else inline
    return "host" if host_ok and beside_accelerator else inline


@contextlib.contextmanager
def host_worker(site: str):
    """A one-thread pool for host evaluations when `site` is "host" (else None), shut down on exit."""
    worker = ThreadPoolExecutor(1, thread_name_prefix="host-eval") if site == "host" else None
    try:
        yield worker
    finally:
        if worker is not None:
            worker.shutdown(cancel_futures=True)


def _latest(rows: list[dict], keys: tuple[str, ...], fmt: str) -> dict:
    """Progress-bar fields: each key's mean in the newest row that has it."""
    out = {}
    for k in keys:
        row = next((r for r in reversed(rows) if r.get(k) is not None), None)
        if row is not None:
            out[k] = fmt.format(float(np.nanmean(np.asarray(row[k], dtype=float))))
    return out


def _file_stamp(path: Path) -> str:
    s = os.stat(path)
    return f"{s.st_size}-{int(s.st_mtime)}"


# ----------------------------------------------------------------------------- report
_NOT_TRAINING = {*C.UNHASHED, "eval_every", "backend"}  # fields that leave the learning unchanged
_SAME_PROTOCOL = {"finetune.seeds", "finetune.betas"}  # more seeds or other betas: each row stays comparable


def overrides(out: Path, preset: str) -> dict[str, object]:
    """Settings in ``out/config.json`` that differ from the preset's defaults ("stage.field": value)."""
    cfg_path = out / "config.json"
    if not cfg_path.exists() or preset not in C.PRESETS:
        return {}
    have = json.loads(cfg_path.read_text())
    diff = {}
    for section, default in zip(("data", "pretrain", "finetune"), C.preset(preset), strict=True):
        for key, value in C.to_dict(default).items():
            got = have.get(section, {}).get(key, value)
            if got != value and key not in _NOT_TRAINING:
                diff[f"{section}.{key}"] = got
    return diff


def _stage_devices(out: Path) -> str | None:
    """Where a folder's finished stages ran, from their devices.json: "X" when one device ran
    both, else "fine-tuning: X; pretraining: A (epochs 1-620), B (621-1000)"."""
    cfg = json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else {}
    have = {}
    for name, label in (("finetune", "fine-tuning"), ("pretrain", "pretraining")):
        done, rec = out / name / "done.json", out / name / "devices.json"
        if not done.exists():
            continue
        if rec.exists():
            devices = json.loads(rec.read_text())
            have[label] = format_devices(devices, cfg.get(name, {}).get("epochs") or devices[-1]["first_epoch"])
        elif "device" in (info := json.loads(done.read_text())):  # fine-tuned before devices.json existed
            have[label] = info["device"]
    if len(set(have.values())) == 1 and "fine-tuning" in have:
        return have["fine-tuning"]
    return "; ".join(f"{k}: {v}" for k, v in have.items()) or None


def summarize(out: Path, task: str, preset: str, device: str | None = None) -> tuple[dict, dict]:
    """Final table of a finished (or partial) results folder: ours beside the paper's Table 1.

    `return_mean` is the last evaluation (mean over seeds), `last5_mean` the mean of each run's
    last five evaluations (less noisy); `comparable` is True only for the paper preset, unmodified
    but for the seeds and betas swept.
    A folder whose fine-tuning has not evaluated yet gives the CQL row alone (0 env steps).
    """
    from upq_jax.paper import paper_value

    env_name = parse_task(task)[0]
    changed = overrides(out, preset)
    stage = out / "finetune" / "stage.json"
    runs = json.loads(stage.read_text())["runs"] if stage.exists() else []
    rows = [r for r in read_jsonl(out / "finetune" / "metrics.jsonl") if "return" in r] if runs else []
    steps = np.array([r["eval_env_steps"][0] for r in rows])
    returns = np.array([r["return"] for r in rows])  # [T, R]
    table, curves = [], {}
    pre = out / "pretrain" / "done.json"
    if pre.exists():
        ev = json.loads(pre.read_text()).get("final_eval", {})
        if "return_agents" in ev:
            agents = np.asarray(ev["return_agents"], np.float64)
            table.append({"method": "CQL", "return_mean": float(agents.mean()), "return_std": float(agents.std()),
                          "n": len(agents), "score": float(normalized_score(env_name, agents.mean())),
                          "paper": paper_value(task, "CQL"),
                          "note": f"mean of {len(agents)} pretrained agents; ensemble {ev['return_ensemble']:.1f}"})
    if not table and not rows:
        raise ValueError(f"{out}: no finished pretraining and no fine-tuning evaluations yet")
    for beta in dict.fromkeys(r["beta"] for r in runs) if rows else ():
        idx = [i for i, r in enumerate(runs) if r["beta"] == beta]
        method = method_name(beta)
        final = returns[-1, idx]
        curves[method] = (steps, returns[:, idx].T)
        table.append({"method": method, "beta": beta, "return_mean": float(final.mean()),
                      "return_std": float(final.std()), "n": len(idx),
                      "last5_mean": float(returns[-5:, idx].mean()),
                      "score": float(normalized_score(env_name, final.mean())),
                      "initial_return": float(returns[0, idx].mean()),
                      "paper": paper_value(task, method), "note": f"after {int(steps[-1])} env steps"})
    summary = {"task": task, "preset": preset, "overrides": changed,
               "comparable": preset == "paper" and set(changed) <= _SAME_PROTOCOL,
               "device": device or _stage_devices(out) or jax.devices()[0].device_kind,
               "env_steps": int(steps[-1]) if rows else 0,
               "table": table,
               "dataset": json.loads((out / "dataset.json").read_text()) if (out / "dataset.json").exists() else None}
    return summary, curves


def preset_label(summary: dict) -> str:
    """"paper", "paper, finetune.seeds=2" (more seeds or other betas: same protocol) or
    "paper (modified)" (any other change)."""
    changed = summary.get("overrides") or {}
    if changed and set(changed) <= _SAME_PROTOCOL:
        return summary["preset"] + ", " + ", ".join(f"{k}={v}" for k, v in changed.items())
    return summary["preset"] + (" (modified)" if changed else "")


def format_table(summary: dict) -> str:
    lines = [f"{summary['task']} (preset {preset_label(summary)}, {summary['env_steps']} online env steps, "
             f"{summary['device']})", "",
             "| method | final return (ours) | mean of last 5 evals | normalised | paper (Table 1) | note |",
             "|---|---|---|---|---|---|"]
    for r in summary["table"]:
        paper = "-" if r.get("paper") is None else f"{r['paper']:.1f}"
        last5 = f"{r['last5_mean']:.1f}" if "last5_mean" in r else "-"
        lines.append(f"| {r['method']} | {r['return_mean']:.1f} +- {r['return_std']:.1f} (n={r['n']}) | {last5} | "
                     f"{r['score']:.1f} | {paper} | {r.get('note', '')} |")
    if summary.get("overrides"):
        changed = ", ".join(f"{k}={v}" for k, v in summary["overrides"].items())
        lines += ["", f"Changed from the preset: {changed}."]
    if not summary.get("comparable", summary["preset"] == "paper"):
        lines += ["", "This is a reduced configuration: NOT comparable to the paper."]
    return "\n".join(lines) + "\n"


def report(out: Path, task: str, preset: str, device: str | None = None, log: Log = print) -> dict:
    """Write summary.json, summary.md and curves.png of a results folder from its metrics."""
    from upq_jax.checkpoint import write_atomic
    from upq_jax.paper import paper_value
    from upq_jax.plots import plot_curves

    summary, curves = summarize(out, task, preset, device)
    write_json(out / "summary.json", summary)
    text = format_table(summary)
    write_atomic(out / "summary.md", text)
    if curves:  # none before fine-tuning evaluates
        ref = {m: paper_value(task, m) for m in curves} if preset == "paper" else None
        plot_curves(curves, out / "curves.png", f"{task} ({preset_label(summary)})", reference=ref)
    log(text)
    log(f"results: {out}")
    return summary


def stage_report(st: Stages, log: Log = print) -> dict:
    return report(st.out, st.task, st.preset, log=log)


def run_all(st: Stages, upto: str = "report", ensemble: Path | None = None, log: Log = print) -> dict | None:
    """Run the stages in order up to `upto` ("data", "pretrain", "finetune" or "report")."""
    prepare_out(st)
    dataset, info = stage_data(st, log)
    if upto == "data":
        return None
    ens = ensemble if ensemble is not None else stage_pretrain(st, dataset, info, log)
    if upto != "pretrain":
        stage_finetune(st, dataset, info, Path(ens), log)
    record_config(st)  # every stage run so far accepted these settings
    if upto in ("pretrain", "finetune"):
        return None
    return stage_report(st, log)
