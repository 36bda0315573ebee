"""The report: a results folder's final table beside the paper's Table 1 (summary.json,
summary.md) and its learning curves (curves.png)."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from upq_jax import config as C
from upq_jax.checkpoint import read_jsonl, write_atomic, write_json
from upq_jax.envs import normalized_score, parse_task
from upq_jax.paper import method_name, paper_value
from upq_jax.pipeline.folder import Log, stage_devices
from upq_jax.pipeline.plots import plot_curves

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


def comparable(preset: str, changed: dict[str, object]) -> bool:
    """Comparable to the paper's Table 1: the paper preset, unmodified but for the seeds and betas swept."""
    return preset == "paper" and set(changed) <= _SAME_PROTOCOL


def summarize(out: Path, task: str, preset: str, device: str | None = None) -> tuple[dict, dict]:
    """Final table of a finished (or partial) results folder: ours beside the paper's Table 1.

    `return_mean` is the last evaluation (mean over seeds), `last5_mean` the mean of each run's
    last five evaluations (less noisy); `comparable` is True only for the paper preset, unmodified
    but for the seeds and betas swept.
    A folder whose fine-tuning has not evaluated yet gives the CQL row alone (0 env steps).
    """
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
               "comparable": comparable(preset, changed),
               "device": device or stage_devices(out) or jax.devices()[0].device_kind,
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
