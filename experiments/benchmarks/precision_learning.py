"""A stage at two matmul precisions (or two values of another setting), whole runs: what is
learned and how long it takes.

    python experiments/benchmarks/precision_learning.py OUT.json [--task walker2d-medium]
        [--work DIR] [--precisions default bfloat16] [--preset paper] [--every K] [-- ARGS...]
    python experiments/benchmarks/precision_learning.py OUT.json --stage finetune
        --pretrained-from experiments/results/TASK --task TASK [...] [-- ARGS...]

For each precision, one after the other on one machine, `python -m upq_jax pretrain --task TASK
--preset PRESET --pretrain.precision P --out WORK/P` in a fresh process (the same seeds, so the
runs differ by their precision alone; after `--`: more `pretrain` arguments). A results folder
whose stage is complete is reused as the pipeline reuses it (its record keeps its wall time), so
an interrupted comparison resumes where it stopped.

OUT.json holds, per precision: the pretraining stage's wall seconds as its metrics record them
(compile, evaluations and checkpoints included) and the minutes that make 1M updates of all
agents; each agent's final evaluation return and the ensemble's; the per-epoch curves of the
agents' mean critic loss, CQL gap and Q on the data (every `--every`th epoch). Then, for the
final returns and each curve, the precision's difference from the first precision (the
baseline) against the seed spread: the Welch standard error of the difference of two means over
the agents, sqrt(s_a^2 / n + s_b^2 / n). A difference within 2 of those is "within the seed
spread"; a curve's `within_fraction` is the share of its compared epochs that are.
`experiments/benchmarks/summary.py` reads the default precision's minutes as the headline CQL
figure once such a record exists at the paper's settings on a GPU.

`--stage finetune` compares fine-tuning sweeps instead: `python -m upq_jax finetune --task TASK
--preset PRESET --finetune.precision P --pretrained-from DIR --out WORK/P`, every precision
starting from the same published pretraining (`upq_jax.pipeline.restore`; after `--`: more
`finetune` arguments, such as the seeds and betas, and the pretraining's own settings where they
are not the preset's). Per precision: the stage's wall seconds and the minutes of 200 epochs, each
run's final return (its beta and seed beside it) and the return, critic-loss and Q curves. Runs
of different betas learn differently, so each comparison is stratified by beta: the mean over
betas of each beta's difference of means over seeds, against the standard error
sqrt(sum of each beta's Welch variance) / betas.

`--baseline-from DIR` takes a finished results folder (a published one, such as
experiments/results/TASK) as the first precision's run instead of running it: its stage must have
run at that precision, and its task, data and settings must be what the other runs get but for
the stage's precision (checked before anything runs; its dataset against theirs after). Its
curves and returns are compared as a run of this script's; being timed on another machine or
day, it gets no speed-up (`precision_ab.py` times the precisions side by side).

`--setting density_init --values torch rlkit` (with `--stage finetune`) or `--setting net_init
--values torch rlkit` (pretraining) compares two values of that setting the same way (the
network initialisations, `networks.InitScheme`); the record is then `<setting>_learning`, each
run's and comparison's "value" the setting's (a folder made before the field existed had its
`config.HASHED_UNLESS_AS_BEFORE` value).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import typing
from pathlib import Path

import numpy as np

from upq_jax import config as C
from upq_jax.bench import record_header
from upq_jax.checkpoint import read_jsonl, write_json
from upq_jax.cli import parse_run_args
from upq_jax.networks import PRECISIONS
from upq_jax.pipeline.folder import data_identity
from upq_jax.pipeline.report import episodes_reset_matters

CURVES = ("critic_loss", "cql_gap", "q_data")
FINETUNE_CURVES = ("return", "critic_loss", "q_mean")
SETTINGS = {"precision": ("pretrain", "finetune"), "density_init": ("finetune",), "net_init": ("pretrain",)}
"""the settings this script compares -> the stages whose section holds them"""
SECTIONS = {"pretrain": C.PretrainConfig, "finetune": C.FinetuneConfig}


def setting_values(stage: str, setting: str) -> tuple[str, ...]:
    """The values `setting` of `stage`'s config section may take (its Literal's)."""
    return typing.get_args(typing.get_type_hints(SECTIONS[stage])[setting])


def value_of(section: dict, setting: str):
    """A config.json section's value of `setting` (a field added since: its as-before value)."""
    return section.get(setting, C.HASHED_UNLESS_AS_BEFORE.get(setting))


def run_summary(folder: Path, every: int, setting: str = "precision") -> dict:
    """What one precision's (or `setting` value's) pretraining folder records: time, final
    returns, curves."""
    rows = read_jsonl(folder / "pretrain" / "metrics.jsonl")
    done = json.loads((folder / "pretrain" / "done.json").read_text())
    config = json.loads((folder / "config.json").read_text())["pretrain"]
    final = done["final_eval"]
    updates = config["epochs"] * config["steps_per_epoch"]
    picked = [r for r in rows if r["epoch"] % every == 0 or r["epoch"] == rows[-1]["epoch"]]
    return {
        "folder": str(folder), "precision": config["precision"], "value": value_of(config, setting),
        "agents": config["n_agents"],
        "updates_per_agent": updates, "wall_s": rows[-1]["wall_s"],
        "minutes_4x1M": rows[-1]["wall_s"] / 60 * 1e6 / updates,
        "final_epoch": final.get("epoch"), "return_agents": list(map(float, final["return_agents"])),
        "return_ensemble": float(final["return_ensemble"]),
        "curves": {"epoch": [r["epoch"] for r in picked],
                   **{k: [list(map(float, r[k])) for r in picked] for k in CURVES}},
    }


def finetune_summary(folder: Path, every: int, setting: str = "precision") -> dict:
    """What one precision's (or `setting` value's) fine-tuning folder records: time, each run's
    final return, curves."""
    rows = read_jsonl(folder / "finetune" / "metrics.jsonl")
    done = json.loads((folder / "finetune" / "done.json").read_text())
    config = json.loads((folder / "config.json").read_text())["finetune"]
    evals = [r for r in rows if "return" in r]
    picked = [r for r in rows if all(k in r for k in FINETUNE_CURVES) and (r["epoch"] % every == 0 or r is rows[-1])]
    return {
        "folder": str(folder), "precision": config["precision"], "value": value_of(config, setting),
        "runs": done["runs"],
        "strata": [float(r["beta"]) for r in done["runs"]], "epochs": config["epochs"],
        "wall_s": done["wall_s"], "minutes_200_epochs": done["wall_s"] / 60 * 200 / config["epochs"],
        "final_epoch": evals[-1]["epoch"], "return_runs": list(map(float, evals[-1]["return"])),
        "curves": {"epoch": [r["epoch"] for r in picked],
                   **{k: [list(map(float, r[k])) for r in picked] for k in FINETUNE_CURVES}},
    }


def within_spread(a, b, strata=None) -> dict:
    """The difference of the means of b and a (samples over agents or seeds) against its Welch
    standard error; with `strata` (a label per sample, the same for a and b), the mean over the
    strata of each one's difference, against sqrt(sum of their Welch variances) / strata."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    labels = np.zeros(a.size) if strata is None else np.asarray(strata)
    groups = [labels == g for g in np.unique(labels)]
    diffs = [b[m].mean() - a[m].mean() for m in groups]
    var = sum(a[m].var(ddof=1) / m.sum() + b[m].var(ddof=1) / m.sum() for m in groups)
    se, diff = float(np.sqrt(var) / len(groups)), float(np.mean(diffs))
    return {"mean_a": float(a.mean()), "mean_b": float(b.mean()), "diff": diff, "se": se,
            "within": bool(abs(diff) <= 2 * se)}


def compare(base: dict, other: dict, stage: str) -> dict:
    """`other` against `base`, two summaries of `stage` ("pretrain": `run_summary`'s, "finetune":
    `finetune_summary`'s): the final returns and each curve over the epochs both recorded
    (fine-tuning runs stratified by their beta)."""
    final, curves = {"pretrain": ("return_agents", CURVES), "finetune": ("return_runs", FINETUNE_CURVES)}[stage]
    strata = base.get("strata")
    out = {"baseline": base.get("value", base["precision"]), "value": other.get("value", other["precision"]),
           "precision": other["precision"],
           "speedup": base["wall_s"] / other["wall_s"],
           "final_return": within_spread(base[final], other[final], strata)}
    epochs_b = {e: i for i, e in enumerate(base["curves"]["epoch"])}
    common = [(epochs_b[e], j) for j, e in enumerate(other["curves"]["epoch"]) if e in epochs_b]
    for k in curves:
        tests = [within_spread(base["curves"][k][i], other["curves"][k][j], strata) for i, j in common]
        last = tests[-1] if tests else None
        out[k] = {"epochs_compared": len(tests),
                  "within_fraction": float(np.mean([t["within"] for t in tests])) if tests else None,
                  "last": last}
    return out


def run_command(stage: str, task: str, preset: str, value: str, folder: Path, extra: list[str],
                pretrained_from: Path | None, setting: str = "precision") -> list[str]:
    """The `python -m upq_jax` arguments of one precision's (or `setting` value's) run."""
    flag = f"--{stage}.{setting.replace('_', '-')}"
    cmd = ["-m", "upq_jax", stage, "--task", task, "--preset", preset, flag, value, "--out", str(folder),
           "--no-progress", *extra]
    return cmd + (["--pretrained-from", str(pretrained_from)] if pretrained_from is not None else [])


def baseline_problem(folder: Path, stage: str, task: str, value: str, others: list[list[str]],
                     setting: str = "precision") -> str | None:
    """Why results folder `folder` cannot stand in for the baseline run (`setting` at `value`) of
    `stage` beside the runs of `others` (their `python -m upq_jax` arguments), or None where it
    can: its stage finished at that value, on `task`, with each other run's settings but that one
    (and but `reset_each_epoch` where the task's episodes are the same either way,
    `report.episodes_reset_matters`)."""
    done, cfg_path = folder / stage / "done.json", folder / "config.json"
    if not done.is_file() or not cfg_path.is_file():
        return f"{folder}: no finished {stage} stage there (no {stage}/done.json or config.json)"
    cfg = json.loads(cfg_path.read_text())
    if cfg.get("task") != task:
        return f"{folder}: a {cfg.get('task')} folder, not {task}"
    ran_at = value_of(cfg.get(stage) or {}, setting)
    if ran_at != value:
        return (f"{folder}: its {stage} ran at {setting} {ran_at!r}, not the baseline's {value!r} "
                "(the first of --values)")
    sections = ("data", "pretrain") + (("finetune",) if stage == "finetune" else ())
    for cmd in others:
        args = parse_run_args(stage, cmd[3:])
        for sec in sections:
            mine = json.loads(json.dumps(C.to_dict(getattr(args, sec))))
            there = dict(cfg.get(sec) or {})
            if sec == stage:
                mine.pop(setting), there.pop(setting, None)
            if sec == "finetune" and not episodes_reset_matters(task, mine["env_steps_per_epoch"]):
                mine.pop("reset_each_epoch"), there.pop("reset_each_epoch", None)  # the same episodes either way
            differ = C.settings_differences(there, mine)
            if differ:
                return (f"{folder}: its {sec} settings differ from the runs' in "
                        + ", ".join(f"{k} ({a!r} there, {b!r} here)" for k, (a, b) in differ.items()))
    return None


def data_problem(base: Path, folder: Path, stage: str) -> str | None:
    """Why the dataset of `folder`'s stage is not the one `base`'s ran on (source, transitions,
    return mean), or None."""
    a, b = (data_identity(json.loads((f / stage / "stage.json").read_text()).get("data") or {}) for f in (base, folder))
    differ = [k for k in a if a[k] != b[k]]
    if differ:
        return (f"{folder} ran on other data than --baseline-from {base}: "
                + ", ".join(f"{k} {b.get(k)!r} against {a.get(k)!r}" for k in differ))
    return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="the record to write (JSON)")
    p.add_argument("--task", default="walker2d-medium")
    p.add_argument("--work", type=Path, default=None,
                   help="where the runs' results folders go (WORK/<value>; reused when complete; "
                        "default results/<setting>_learning/<task>/<stage>, as the pipeline's results/<task>)")
    p.add_argument("--setting", choices=list(SETTINGS), default="precision",
                   help="what the runs differ in (density_init: --stage finetune; net_init: pretrain)")
    p.add_argument("--values", "--precisions", nargs="+", default=None, dest="values",
                   help=f"the setting's values, the first the baseline (precision: default bfloat16 unless given; "
                        f"valid: {', '.join(PRECISIONS)})")
    p.add_argument("--preset", default="paper", help="the pipeline's preset (summary.py reads paper records only)")
    p.add_argument("--every", type=int, default=10, help="keep every k-th epoch of the curves in the record")
    p.add_argument("--stage", choices=["pretrain", "finetune"], default="pretrain")
    p.add_argument("--pretrained-from", type=Path, default=None,
                   help="(--stage finetune) the published results folder every precision fine-tunes from")
    p.add_argument("--baseline-from", type=Path, default=None,
                   help="a finished results folder (e.g. experiments/results/TASK) that is the first precision's "
                        "run, not rerun: its task, data and settings must be the other runs' but for the precision")
    argv = sys.argv[1:] if argv is None else list(argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    a, extra = p.parse_args(argv[:cut]), argv[cut + 1:]
    if a.stage not in SETTINGS[a.setting]:
        p.error(f"--setting {a.setting} is a {' or '.join(SETTINGS[a.setting])} setting, not --stage {a.stage}'s")
    valid = setting_values(a.stage, a.setting)
    values = a.values or (["default", "bfloat16"] if a.setting == "precision" else list(valid))
    if any(x not in valid for x in values) or len(set(values)) != len(values) or len(values) < 2:
        p.error(f"--values {' '.join(values)}: give two or more distinct {a.setting} values of {', '.join(valid)}")
    if a.every < 1:
        p.error(f"--every {a.every}: must be at least 1")
    if (a.stage == "finetune") != (a.pretrained_from is not None):
        p.error("--pretrained-from DIR goes with --stage finetune (the pretraining every precision starts from)")
    name = f"{a.setting}_learning"
    work = a.work or Path("results") / name / a.task / a.stage
    commands = {v: run_command(a.stage, a.task, a.preset, v, work / v, extra, a.pretrained_from, a.setting)
                for v in values}
    summary = run_summary if a.stage == "pretrain" else finetune_summary
    runs = []
    if a.baseline_from is not None:
        problem = baseline_problem(a.baseline_from, a.stage, a.task, values[0], [commands[v] for v in values[1:]],
                                   a.setting)
        if problem:
            p.error(f"--baseline-from {problem}")
        devices = a.baseline_from / a.stage / "devices.json"
        runs.append({**summary(a.baseline_from, a.every, a.setting), "process_s": None,
                     "reused_from": str(a.baseline_from),
                     "devices": json.loads(devices.read_text()) if devices.is_file() else None})
    for v in values[len(runs):]:
        folder, cmd = work / v, commands[v]
        print(f"{name}: {v}: {' '.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.run([sys.executable, *cmd]).returncode
        if rc != 0:
            print(f"precision_learning.py: `{' '.join(cmd)}` exited with {rc}; no record written", file=sys.stderr)
            return rc
        problem = data_problem(a.baseline_from, folder, a.stage) if a.baseline_from is not None else None
        if problem:
            print(f"precision_learning.py: {problem}; no record written", file=sys.stderr)
            return 2
        runs.append({**summary(folder, a.every, a.setting), "process_s": time.perf_counter() - t0})
    # the header after the runs: asking JAX for the device makes this process take it
    record = {**record_header(name), "setting": a.setting, "stage": a.stage, "task": a.task, "preset": a.preset,
              "extra_args": extra, **({"pretrained_from": str(a.pretrained_from)} if a.pretrained_from else {}),
              **({"baseline_from": str(a.baseline_from)} if a.baseline_from else {}),
              "runs": runs, "comparisons": [compare(runs[0], r, a.stage) for r in runs[1:]]}
    if a.baseline_from is not None:  # timed on another machine or day: no speed-up
        for c in record["comparisons"]:
            c["speedup"] = None
    write_json(a.out, record)
    brief = {k: v for k, v in record.items() if k != "runs"}
    print(json.dumps(brief, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
