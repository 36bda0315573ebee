"""The paper's Table 1 and Figure 2 over the 12 tasks, and an aggregate with confidence intervals.

    python experiments/table1.py                       # run what is missing, then tabulate
    python experiments/table1.py --tasks hopper-medium --seeds 4 -- --pretrain.ckpt-every 20
    python experiments/table1.py --collect-only        # tabulate existing results alone
    python experiments/table1.py --run-only --tasks hopper-medium   # run and publish; tabulate later
    make table1 ARGS=--collect-only

Running: each task of --tasks (default: the 12 of `upq_jax.envs.TASKS`) goes through the
product's CLI, ``python -m upq_jax run --task T --preset paper --finetune.seeds 4
--finetune.betas 0.1 0.01 0.001 0 --out <work>/<T>`` (options after ``--`` are passed on),
one process per task. A task whose published folder ``<results>/<T>`` has a
``finetune/done.json`` holding every requested (beta, seed) is not started again, unless it was
made by an older protocol (the protocol column below): then it is made again, from its
published pretraining where only the fine-tuning is superseded; any other is
handed to the pipeline, which skips its finished stages and resumes an unfinished one (a folder
made with other settings stops with the pipeline's error; pass ``-- --force`` to redo it). A task
whose published folder holds a finished pretraining at the preset's settings (CQL's
precision may be TF32 or float16-activations, which learn the same; no ``--pretrain.*`` option
passed) is fine-tuned from it: ``run --pretrained-from <results>/<T>``
restores that pretraining and its shipped ensemble (`upq_jax.pipeline.restore`) instead of
pretraining again, so a row's two stages may run on different machines and days. A
finished run is published (`upq_jax.pipeline.publish`) into ``<results>/<T>``, replacing what
was there: the folder without its checkpoints, the metrics gzipped, and the pretrained ensemble
as ``<ensembles>/<T>.msgpack`` in float16, so that ``--ensemble T`` finds it. A failed task is
reported, the others go on, and the script exits 2 after tabulating. ``--jobs N`` runs N tasks at
once on the machine, each process with its share of the accelerator's memory and its output in
``<work>/<task>.log``. Two processes share a GPU by time-slicing, and a fine-tuning sweep (a host
callback every step) fares badly beside a pretraining: on an H100 machine walker2d-medium's sweep
took 14.2 s per epoch beside halfcheetah-medium's CQL (4.0 s alone, on an H200 machine), whose
epochs took 0.50 s (0.34-0.375 s alone; `experiments/results/benchmarks/table1_jobs.json`): no
gain over one task after the other, so keep --jobs 1 unless a timing on the machine says otherwise.

Tabulating reads only the results folders ``<results>/<task>`` (or ``<results>/<task>/<preset>``,
the pipeline's default layout) and writes into --out (default experiments/results):

- table1.csv: one row per task and method (CQL, Off2OnRL, UPQ b=0.1, b=0.01, b=0.001; all 12
  tasks, empty fields where a cell has not run): ``seeds``, the final return over seeds
  (``return_mean``, ``return_std``: sample std, ddof 1), ``last10_mean`` (each seed's mean of its
  last 10 evaluations, averaged over seeds), ``score`` (the D4RL normalised score of
  ``return_mean``), the paper's Table 1 return and its normalised score, the online env steps,
  ``largest_q`` and ``largest_u`` (over the method's runs and fine-tuning epochs, the largest
  epoch mean of the ensemble's Q on the training batches and of U, the disagreement of the
  members' target Q: `report.critic_extremes`; a run whose critics run away shows there, where
  its final return may not), the dataset's source, whether
  the folder is comparable to the paper (the paper preset, unchanged but for seeds, betas and
  CQL's precision between those that learn the same, on D4RL's data:
  `upq_jax.pipeline.report.comparable`), its
  ``protocol`` ("current", or "superseded: " and why: a dataset of an older recipe or CQL's older
  estimator, `upq_jax.pipeline.report.superseded`; for the fine-tuning cells also episodes that
  ran on across epochs, `finetune_superseded`) and the device that ran it. The CQL row is
  the pretrained agents' final evaluation (``seeds`` counts the agents; no online steps, no
  last-10 mean).
- table1.md: the same, as Table 1 (ours beside the paper's; superseded tasks marked) and one
  line per cell ("-": not run), followed by the aggregate.
- figure2.png: the paper's Figure 2, 12 panels (rows random / medium / medium-replay /
  medium-expert, columns halfcheetah / hopper / walker2d), return vs online env steps, the mean
  over seeds and a band of +- one sample std; the paper's final numbers dashed; panels without
  data say "not run yet"; a superseded task's title says so.
- aggregate.json: beyond the paper, over the tasks made by the current protocol that have every
  method (``superseded_tasks``: those left out): the IQM and the mean
  of the normalised final scores (runs x tasks) with stratified bootstrap 95% confidence
  intervals, and the probability that each UPQ beta improves on Off2OnRL with its 95% interval,
  computed by rliable (``pip install -e ".[stats]"``); --reps bootstrap replications, seeded by
  --bootstrap-seed (the same inputs give the same numbers).

A run's evaluations are read from the folder's tidy ``metrics.csv`` when it has one, else from
``finetune/metrics.jsonl`` or its published ``.gz`` (per-run lists, indexed as
``finetune/stage.json``'s "runs").
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import subprocess
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from upq_jax import config as C
from upq_jax.bench import share_accelerator
from upq_jax.checkpoint import read_jsonl, write_atomic, write_json
from upq_jax.envs import TASKS, normalized_score
from upq_jax.paper import METHODS, method_name, paper_value
from upq_jax.pipeline.ensembles import ENV_VAR, ensemble_dir
from upq_jax.pipeline.folder import stage_devices
from upq_jax.pipeline.plots import plot_figure2
from upq_jax.pipeline.publish import PublishError, publish
from upq_jax.pipeline.report import (
    LAST_EVALS,
    comparable,
    critic_extremes,
    finetune_superseded,
    last_evals_mean,
    magnitude,
    overrides,
    per_run,
    recorded,
    same_protocol,
    sample_std,
    superseded,
)
from upq_jax.pipeline.restore import pretraining_differences

BETAS = (0.1, 0.01, 0.001, 0.0)
COLUMNS = ("task", "method", "seeds", "return_mean", "return_std", "last10_mean", "score", "paper", "paper_score",
           "env_steps", "largest_q", "largest_u", "dataset_source", "comparable", "protocol", "device")


def task_folder(results: Path, task: str, preset: str) -> Path:
    """``results/task``, or the pipeline's default ``results/task/preset`` where only that exists."""
    flat, nested = results / task, results / task / preset
    return nested if not (flat / "config.json").exists() and (nested / "config.json").exists() else flat


def run_rows(folder: Path) -> list[tuple[float, int, dict]]:
    """Every fine-tuning run's metrics rows, as (beta, seed, {metric: value}): from ``metrics.csv``'s
    finetune rows where the folder has one (values as text, "" where a row lacks one), else from
    ``finetune/metrics.jsonl`` or its published ``.gz`` (`report.per_run`)."""
    tidy = folder / "metrics.csv"
    if tidy.exists():
        with tidy.open(newline="") as f:
            return [(float(r["beta"]), int(float(r["seed"])), r) for r in csv.DictReader(f)
                    if r.get("stage", "finetune") == "finetune"]
    stage = folder / "finetune" / "stage.json"
    runs = json.loads(stage.read_text()).get("runs", []) if stage.exists() else []
    return per_run(read_jsonl(folder / "finetune" / "metrics.jsonl"), runs) if runs else []


def evaluations(rows: list[tuple[float, int, dict]]) -> list[dict]:
    """The evaluations among `run_rows`, one dict per run and evaluation:
    {"method", "beta", "seed", "env_steps", "return"}."""
    return [{"method": method_name(b), "beta": b, "seed": s,
             "env_steps": int(float(r["eval_env_steps"] if recorded(r.get("eval_env_steps")) else r["env_steps"])),
             "return": float(r["return"])} for b, s, r in rows if recorded(r.get("return"))]


def read_evaluations(folder: Path) -> list[dict]:
    """Every fine-tuning evaluation of a results folder (`evaluations` of its `run_rows`)."""
    return evaluations(run_rows(folder))


def curves(evals: list[dict]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """method -> (env steps [T], returns [seeds, T]; NaN where a seed has not evaluated), in METHODS order."""
    out = {}
    for method in sorted({e["method"] for e in evals}, key=lambda m: (METHODS + (m,)).index(m)):
        mine = [e for e in evals if e["method"] == method]
        steps = np.array(sorted({e["env_steps"] for e in mine}))
        seeds = sorted({e["seed"] for e in mine})
        ret = np.full((len(seeds), len(steps)), np.nan)
        for e in mine:
            ret[seeds.index(e["seed"]), np.searchsorted(steps, e["env_steps"])] = e["return"]
        out[method] = (steps, ret)
    return out


def cql_returns(folder: Path) -> np.ndarray | None:
    """The pretrained agents' final evaluation returns (pretrain/done.json), or None."""
    done = folder / "pretrain" / "done.json"
    ev = json.loads(done.read_text()).get("final_eval", {}) if done.exists() else {}
    return np.asarray(ev["return_agents"], np.float64) if "return_agents" in ev else None


def _cell(task: str, method: str, final: np.ndarray | None, last10: float | None, env_steps: int | None,
          info: dict, critics: dict | None = None) -> dict:
    paper = paper_value(task, method)
    row = {"task": task, "method": method, "seeds": 0 if final is None else len(final), **info,
           "paper": paper, "paper_score": None if paper is None else round(float(normalized_score(task, paper)), 2)}
    if final is not None:
        row.update(return_mean=round(float(final.mean()), 2),
                   return_std=None if len(final) < 2 else round(sample_std(final), 2),
                   last10_mean=None if last10 is None else round(last10, 2),
                   score=round(float(normalized_score(task, final.mean())), 2), env_steps=env_steps)
        row.update({k: round(v, 2) for k, v in (critics or {}).items()})
    return {c: row.get(c) for c in COLUMNS}


def config_and_dataset(folder: Path) -> tuple[dict, dict]:
    """A results folder's config.json and dataset.json ({} where missing)."""
    return tuple(json.loads(p.read_text()) if p.exists() else {}
                 for p in (folder / "config.json", folder / "dataset.json"))


def collect(results: Path, preset: str) -> tuple[list[dict], dict, dict]:
    """(table rows for every task x method, Figure 2 panels, task -> method -> per-seed final
    normalised scores) from the results folders alone."""
    rows, panels, scores = [], {}, {}
    for task in TASKS:
        folder = task_folder(results, task, preset)
        cfg, data = config_and_dataset(folder)
        have = {}  # method -> (final returns [seeds], last-10 mean, env steps)
        if (cql := cql_returns(folder)) is not None:
            have["CQL"] = (cql, None, 0)
        fine_tuning = run_rows(folder)
        task_curves, critics = curves(evaluations(fine_tuning)), critic_extremes(fine_tuning)
        for method, (steps, ret) in task_curves.items():
            done = [r[np.isfinite(r)] for r in ret]
            have[method] = (np.array([r[-1] for r in done]), last_evals_mean(done),
                            int(steps[np.isfinite(ret).any(0)][-1]))
        info, protocol = {}, {}
        if have:
            run_preset = cfg.get("preset", preset)
            old = superseded(cfg, data)  # the data's and CQL's; the fine-tuning cells' own after them, once run
            protocol = {"CQL": old, "online": old + (finetune_superseded(cfg) if task_curves else [])}
            info = {"dataset_source": data.get("source"), "device": stage_devices(folder),
                    "comparable": comparable(run_preset, overrides(folder, run_preset), data.get("source"))}
            scores[task] = {m: normalized_score(task, v[0]) for m, v in have.items()}
        for method in dict.fromkeys(METHODS + tuple(have)):
            why = protocol.get("CQL" if method == "CQL" else "online")
            cell = {**info, "protocol": None if why is None else "superseded: " + "; ".join(why) if why else "current"}
            rows.append(_cell(task, method, *have.get(method, (None, None, None)), cell, critics.get(method)))
        if task_curves:
            panels[task] = (task_curves, {m: paper_value(task, m) for m in task_curves})
        elif "CQL" in have:  # a pretraining alone: its CQL cell, fine-tuning to come
            panels[task] = pretraining_note(task, have["CQL"][0])
    return rows, panels, scores


def pretraining_note(task: str, agents: np.ndarray) -> str:
    """Figure 2's panel text for a task pretrained but not fine-tuned: its CQL cell and the paper's."""
    std = sample_std(agents)
    spread = "" if std is None else f" +- {std:.0f}"
    paper = paper_value(task, "CQL")
    return (f"CQL pretrained: {agents.mean():.0f}{spread} (n={len(agents)})"
            + (f"\n[paper {paper:.0f}]" if paper is not None else "") + "\nfine-tuning not run yet")


def task_settings_note(preset: str) -> list[str]:
    """The preset's departures for single tasks (`config.TASK_SETTINGS`), as lines of table1.md."""
    own = C.describe_task_settings(preset)
    return ["", f"The {preset} preset's own settings for one task (`upq_jax.config.TASK_SETTINGS`, which gives "
            "the reasons): " + "; ".join(own) + "."] if own else []


def _rliable():
    """rliable's (library, metrics), with a one-line hint where the stats extra is missing."""
    try:
        from rliable import library, metrics
    except ImportError as e:
        raise ImportError(f'{e} (install the stats extra: pip install -e ".[stats]")') from None
    return library, metrics


def aggregate(scores: dict[str, dict[str, np.ndarray]], reps: int = 2000, seed: int = 0) -> dict:
    """Over the tasks that have every method: IQM and mean of the normalised final scores with
    stratified bootstrap 95% CIs, and P(UPQ beta > Off2OnRL) with its 95% CI (rliable). Each
    method's runs are its first k seeds (k: its fewest over those tasks; CQL's runs are its agents)."""
    tasks = [t for t in TASKS if t in scores and all(len(scores[t].get(m, ())) for m in METHODS)]
    out = {"tasks": tasks, "n_tasks": len(tasks), "methods": {}, "probability_of_improvement": {},
           "score": "D4RL normalised score of each run's final evaluation", "confidence": 0.95,
           "reps": reps, "bootstrap_seed": seed}
    if not tasks:
        return out
    library, metrics = _rliable()
    k = {m: min(len(scores[t][m]) for t in tasks) for m in METHODS}
    mat = {m: np.stack([scores[t][m][:k[m]] for t in tasks], axis=1) for m in METHODS}  # [runs, tasks]
    pairs = {m: (mat[m], mat["Off2OnRL"]) for m in METHODS if m.startswith("UPQ")}
    state = np.random.get_state()
    np.random.seed(seed)  # rliable's stratified resampling draws from numpy's global generator
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # arch: random_state is deprecated (rliable passes it)
            rs = np.random.RandomState(seed)
            point, ci = library.get_interval_estimates(
                mat, lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)]), reps=reps,
                random_state=rs)
            p_point, p_ci = library.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps,
                                                           random_state=rs)
    finally:
        np.random.set_state(state)
    for m in METHODS:
        lo, hi = np.asarray(ci[m]).reshape(2, 2)
        out["methods"][m] = {"runs": k[m], "iqm": float(point[m][0]), "iqm_ci": [float(lo[0]), float(hi[0])],
                             "mean": float(point[m][1]), "mean_ci": [float(lo[1]), float(hi[1])]}
    for m in pairs:
        out["probability_of_improvement"][m] = {"over": "Off2OnRL", "p": float(p_point[m]),
                                                "ci": [float(x) for x in np.ravel(p_ci[m])]}
    return out


def _is_superseded(row: dict) -> bool:
    return (row["protocol"] or "").startswith("superseded")


def _num(x, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def to_markdown(rows: list[dict], agg: dict, preset: str = "paper") -> str:
    by = {(r["task"], r["method"]): r for r in rows}
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    old_task = lambda t: any(_is_superseded(r) for r in rows if r["task"] == t)  # noqa: E731
    lines = ["# Table 1: average return after online fine-tuning", "",
             "Ours: the final evaluation, mean +- sample std over seeds (n seeds; for CQL, n pretrained agents); "
             "the paper's Table 1 in brackets; \"-\": not run.", "",
             "| task | " + " | ".join(METHODS) + " |", "|---|" + "---|" * len(METHODS)]
    for t in tasks:
        cells = []
        for m in METHODS:
            r = by[(t, m)]
            ours = "-" if not r["seeds"] else f"{r['return_mean']:.1f} +- {_num(r['return_std'])} (n={r['seeds']})"
            cells.append(f"{ours} [{_num(r['paper'])}]")
        lines.append(f"| {t}{' (superseded)' if old_task(t) else ''} | " + " | ".join(cells) + " |")
    ran = [t for t in tasks if by[(t, "CQL")]["comparable"] is not None]
    current = [t for t in ran if not old_task(t)]
    same = [t for t in ran if by[(t, "CQL")]["comparable"]]
    pretrained_only = [t for t in ran if not any(by[(t, m)]["seeds"] for m in METHODS if m != "CQL")]
    lines += ["", f"Tasks with results: {len(ran)} of {len(tasks)}"
              + (f" ({len(pretrained_only)} pretrained, not yet fine-tuned: {', '.join(pretrained_only)})"
                 if pretrained_only else "")
              + f"; made by the current protocol: {len(current)}"
              + (f" ({', '.join(current)})" if current else "") + f"; comparable to the paper: {len(same)}"
              + (f" ({', '.join(same)})." if same else ".")]
    if any(old_task(t) for t in ran):
        lines += ["", "(superseded): made on a dataset of an older recipe, with CQL's older estimator, or fine-tuned "
                  "with episodes running on across epochs (the protocol column below says which cells and why); "
                  "kept until the task is made again, and left out of the aggregate."]
    lines += [*task_settings_note(preset), "", "## Every cell", "",
              f"last {LAST_EVALS}: each seed's mean of its last {LAST_EVALS} evaluations, averaged over seeds; "
              "normalised: D4RL score of the final mean; comparable: the paper preset, unchanged but for seeds, "
              "betas and CQL's precision, on D4RL's data; largest Q / U: over the runs' fine-tuning epochs, "
              "the largest epoch mean of the ensemble's Q on the training batches and of U, the disagreement of "
              "the members' target Q (Eq. 3), where a run's critics running away show.", "",
              "| task | method | seeds | final return | last 10 | normalised | paper | paper normalised | "
              "online env steps | largest Q | largest U | data | comparable | protocol | device |", "|" + "---|" * 15]
    for r in rows:
        ran = bool(r["seeds"])
        lines.append(f"| {r['task']} | {r['method']} | {r['seeds']} | "
                     + (f"{r['return_mean']:.1f} +- {_num(r['return_std'])}" if ran else "-")
                     + f" | {_num(r['last10_mean'])} | {_num(r['score'])} | {_num(r['paper'])} | "
                       f"{_num(r['paper_score'])} | {r['env_steps'] if ran else '-'} | {magnitude(r['largest_q'])} | "
                       f"{magnitude(r['largest_u'])} | {r['dataset_source'] or '-'} | "
                       f"{'-' if r['comparable'] is None else 'yes' if r['comparable'] else 'no'} | "
                       f"{r['protocol'] or '-'} | {r['device'] or '-'} |")
    return "\n".join(lines + ["", *aggregate_markdown(agg)]) + "\n"


def aggregate_markdown(agg: dict) -> list[str]:
    lines = ["## Aggregate over tasks (beyond the paper)", ""]
    old = agg.get("superseded_tasks") or []
    left_out = f" Left out as superseded: {', '.join(old)}." if old else ""
    if not agg["tasks"]:
        return lines + ["No task made by the current protocol has every method yet." + left_out]
    runs = ", ".join(f"{m} {v['runs']}" for m, v in agg["methods"].items())
    lines += [f"Over the {agg['n_tasks']} of {len(TASKS)} tasks that have every method, made by the current protocol "
              f"({', '.join(agg['tasks'])}), {len(agg['comparable_tasks'])} of them comparable to the paper; "
              f"{agg['score']}; runs per task: {runs}. Stratified bootstrap {agg['confidence']:.0%} confidence "
              f"intervals ({agg['reps']} replications, seed {agg['bootstrap_seed']}), computed by rliable."
              f"{left_out}", "",
              "| method | IQM [95% CI] | mean [95% CI] |", "|---|---|---|"]
    for m, v in agg["methods"].items():
        lines.append(f"| {m} | {v['iqm']:.1f} [{v['iqm_ci'][0]:.1f}, {v['iqm_ci'][1]:.1f}] | "
                     f"{v['mean']:.1f} [{v['mean_ci'][0]:.1f}, {v['mean_ci'][1]:.1f}] |")
    lines += ["", "Probability of improvement over Off2OnRL (P(X > Off2OnRL) on a task, averaged over tasks):", ""]
    for m, v in agg["probability_of_improvement"].items():
        lines.append(f"- {m}: {v['p']:.2f} [{v['ci'][0]:.2f}, {v['ci'][1]:.2f}]")
    return lines


def to_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def finished(folder: Path, seeds: int, betas: tuple[float, ...]) -> bool:
    """Fine-tuning done there with every requested (beta, seed)."""
    done = folder / "finetune" / "done.json"
    have = {(float(r["beta"]), r["seed"]) for r in json.loads(done.read_text())["runs"]} if done.exists() else set()
    return {(float(b), s) for s in range(seeds) for b in betas} <= have


def take_up(folder: Path, run_dir: Path, preset: str, extra: list[str], ensembles: Path | None) -> list[str] | None:
    """The `run` options that start the task from the published pretraining in `folder`
    (``--pretrained-from``, and the settings it differs from the preset in), or None: the folder
    must have one (and name its shipped ensemble), the run must not have pretrained itself
    (a pretraining it restored from `folder` is resumed with the same options) nor pass
    ``--pretrain.*`` options, and the pretraining must be the preset's but for what keeps
    the protocol (`upq_jax.pipeline.report.same_protocol`: CQL's precision between TF32 and
    float16-activations)."""
    pre = folder / "pretrain"
    if ensembles is None or not ((pre / "done.json").is_file() and (pre / "ensemble.json").is_file()):
        return None
    own = (run_dir / "pretrain").exists() and not (run_dir / "pretrain" / "restored.json").exists()
    if own or any(x.startswith("--pretrain.") for x in extra):  # (a restored one resumes with the same options)
        return None
    cfg = json.loads((folder / "config.json").read_text())
    differ = pretraining_differences(cfg, C.preset(preset, cfg.get("task"))[1])
    changed = {f"pretrain.{k}": there for k, (there, _) in differ.items()}
    if not same_protocol(changed):
        return None
    options = ["--pretrained-from", str(folder)]
    for k, v in sorted(changed.items()):  # e.g. --pretrain.precision default
        options += [f"--{k.replace('_', '-')}", str(v)]
    return options


def run_missing(tasks: list[str], results: Path, work: Path, ensembles: Path | None, preset: str, seeds: int,
                betas: tuple[float, ...], extra: list[str], jobs: int = 1) -> list[str]:
    """Run each task unfinished in `results` through the CLI in ``work/<task>``, one process each,
    `jobs` at a time (on one machine; with more than one, each process's output goes to
    ``work/<task>.log`` and takes its share of the accelerator's memory), and publish each
    finished one into ``results/<task>`` (its ensemble into `ensembles`, unless None); the tasks
    that failed, in the order of `tasks`."""
    one = lambda task: _run_task(task, results, work, ensembles, preset, seeds, betas, extra, jobs)  # noqa: E731
    if jobs == 1:
        outcomes = [one(task) for task in tasks]
    else:
        with ThreadPoolExecutor(jobs) as pool:
            outcomes = list(pool.map(one, tasks))
    return [task for task, ok in zip(tasks, outcomes, strict=True) if not ok]


def _run_task(task: str, results: Path, work: Path, ensembles: Path | None, preset: str, seeds: int,
              betas: tuple[float, ...], extra: list[str], jobs: int) -> bool:
    """`run_missing` for one task: whether it is finished and published (or was already)."""
    folder, run_dir = task_folder(results, task, preset), work / task
    if finished(folder, seeds, betas):
        cfg, data = config_and_dataset(folder)
        why = superseded(cfg, data) + finetune_superseded(cfg)
        if not why:
            print(f"[table1] {task}: fine-tuned already in {folder}; skipped", file=sys.stderr)
            return True
        print(f"[table1] {task}: {folder} is superseded ({'; '.join(why)}); making it again", file=sys.stderr)
    if not finished(run_dir, seeds, betas):
        cmd = [sys.executable, "-m", "upq_jax", "run", "--task", task, "--preset", preset, "--finetune.seeds",
               str(seeds), "--finetune.betas", *map(str, betas), "--out", str(run_dir), *extra]
        env, options = None, take_up(folder, run_dir, preset, extra, ensembles)
        if options is not None:
            cmd += options
            env = {**os.environ, ENV_VAR: str(ensembles)}
        if jobs > 1:
            env = share_accelerator(jobs, env)
        log = work / f"{task}.log" if jobs > 1 else None
        print("[table1] " + " ".join(cmd[1:]) + (f" (output: {log})" if log else ""), file=sys.stderr)
        if _call(cmd, env, log) != 0:
            print(f"[table1] {task}: the run failed" + (f" (see {log})" if log else "") + "; going on",
                  file=sys.stderr)
            return False
    dest = results / task
    print(f"[table1] {task}: publishing {run_dir} into {dest}" + (" (replacing it)" if dest.exists() else "")
          + (f" and its ensemble into {ensembles}" if ensembles is not None else ""), file=sys.stderr)
    try:
        publish(run_dir, dest, ensembles, force=True)
    except PublishError as e:
        print(f"[table1] {task}: not published: {e}; going on", file=sys.stderr)
        return False
    return True


def _call(cmd: list[str], env: dict | None, log: Path | None) -> int:
    """The command's exit status; its output to `log` (appended) when one is given."""
    if log is None:
        return subprocess.call(cmd, env=env)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        return subprocess.call(cmd, env=env, stdout=f, stderr=subprocess.STDOUT)


def write_outputs(results: Path, out: Path, preset: str, reps: int, seed: int) -> dict:
    rows, panels, scores = collect(results, preset)
    old = {r["task"] for r in rows if _is_superseded(r)}
    agg = aggregate({t: v for t, v in scores.items() if t not in old}, reps, seed)
    agg["superseded_tasks"] = [t for t in TASKS if t in old]
    agg["comparable_tasks"] = [r["task"] for r in rows if r["method"] == "Off2OnRL" and r["task"] in agg["tasks"]
                               and r["comparable"]]
    written = [write_atomic(out / "table1.csv", to_csv(rows)),
               write_atomic(out / "table1.md", to_markdown(rows, agg, preset)),
               write_json(out / "aggregate.json", agg)]
    fig = plot_figure2(panels, out / "figure2.png", labels={t: f"{t} (superseded)" for t in old if t in panels})
    return {"rows": rows, "aggregate": agg, "figure": fig, "wrote": [str(p) for p in written + [out / "figure2.png"]]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), help="tasks to run (all 12 are tabulated)")
    p.add_argument("--preset", default="paper")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--betas", type=float, nargs="+", default=list(BETAS))
    p.add_argument("--results", type=Path, default=Path("experiments/results"),
                   help="where the published task folders live (read to tabulate)")
    p.add_argument("--work", type=Path, default=Path("results/table1"),
                   help="where tasks run (checkpoints, full metrics; resumed from there)")
    p.add_argument("--ensembles", type=Path, default=ensemble_dir(),
                   help="where each finished task's float16 ensemble goes, by task name")
    p.add_argument("--out", type=Path, default=Path("experiments/results"))
    p.add_argument("--collect-only", action="store_true", help="tabulate existing results; run nothing")
    p.add_argument("--run-only", action="store_true",
                   help="run and publish the tasks; tabulate nothing (no rliable needed; --collect-only later)")
    p.add_argument("--jobs", type=int, default=1,
                   help="tasks run at once on this machine (each its share of the accelerator's memory; "
                        "output to <work>/<task>.log); default 1")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replications of the aggregate")
    p.add_argument("--bootstrap-seed", type=int, default=0)
    p.add_argument("extra", nargs=argparse.REMAINDER, help="more `run` options after --")
    a = p.parse_args(argv)
    unknown = sorted(set(a.tasks) - set(TASKS))
    if unknown:
        p.error(f"unknown tasks {', '.join(unknown)}; valid: {', '.join(TASKS)}")
    if a.jobs < 1:
        p.error(f"--jobs must be at least 1, got {a.jobs}")
    if a.collect_only and a.run_only:
        p.error("--collect-only and --run-only exclude each other (one tabulates only, the other runs only)")
    if not a.run_only:
        try:  # before any task runs: tabulating needs it at the end
            _rliable()
        except ImportError as e:
            p.error(f"the aggregate needs rliable: {e} (or pass --run-only and tabulate later)")
    failed = [] if a.collect_only else run_missing(a.tasks, a.results, a.work, a.ensembles, a.preset, a.seeds,
                                                   tuple(a.betas), [x for x in a.extra if x != "--"], a.jobs)
    if a.run_only:
        print(json.dumps({"ran": a.tasks, "failed": failed}))
        return 2 if failed else 0
    res = write_outputs(a.results, a.out, a.preset, a.reps, a.bootstrap_seed)
    print(json.dumps({"wrote": res["wrote"], "aggregate_tasks": res["aggregate"]["n_tasks"], "failed": failed}))
    return 2 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
