"""Reproduce the paper's Table 1 and Figure 2 for a set of tasks through the product's CLI.

    python experiments/table1.py --tasks walker2d-medium-replay hopper-medium-replay \
        halfcheetah-medium-replay --seeds 2            # runs, then tabulates
    python experiments/table1.py --collect-only --results results   # tabulate existing folders

Writes into --out (default experiments/results): table1.md and table1.csv (ours beside the
paper's numbers) and figure2.png (one panel per task), from each task's results folder
``<results>/<task>/<preset>/summary.json`` and its finetune metrics.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path

from upq_jax import cli
from upq_jax import pipeline as P
from upq_jax.checkpoint import write_atomic
from upq_jax.envs import TASKS
from upq_jax.paper import METHODS, paper_value
from upq_jax.pipeline.plots import plot_panels


def collect(results: Path, preset: str, tasks: list[str], device: str | None = None) -> tuple[list[dict], dict]:
    rows, panels = [], {}
    for task in tasks:
        out = results / task / preset
        if not ((out / "finetune" / "stage.json").exists() or (out / "pretrain" / "done.json").exists()):
            print(f"[table1] {task}: no finished pretraining or fine-tuning in {out}; skipped", file=sys.stderr)
            continue
        P.report(out, task, preset, device, log=lambda _: None)  # refresh the folder's own summary
        summary, curves = P.summarize(out, task, preset, device)
        for r in summary["table"]:
            rows.append({"task": task, "method": r["method"], "return_mean": round(r["return_mean"], 1),
                         "return_std": round(r["return_std"], 1), "n": r["n"], "score": round(r["score"], 1),
                         "last5_mean": round(r["last5_mean"], 1) if "last5_mean" in r else None,
                         "comparable": summary["comparable"],
                         "paper": r.get("paper"), "env_steps": summary["env_steps"], "device": summary["device"],
                         "dataset_source": (summary.get("dataset") or {}).get("source")})
        if curves:
            panels[task] = (curves, {m: paper_value(task, m) for m in curves} if preset == "paper" else None)
    return rows, panels


def to_markdown(rows: list[dict], preset: str) -> str:
    lines = [f"Average return after fine-tuning (preset {preset}); ours as mean +- std over seeds "
             "(n), the paper's Table 1 in brackets.", "",
             "| task | " + " | ".join(METHODS) + " |", "|---|" + "---|" * len(METHODS)]
    by_task: dict[str, dict[str, dict]] = {}
    for r in rows:
        by_task.setdefault(r["task"], {})[r["method"]] = r
    for task, cells in by_task.items():
        out = []
        for m in METHODS:
            r, paper = cells.get(m), paper_value(task, m)
            ours = "-" if r is None else f"{r['return_mean']:.1f} +- {r['return_std']:.1f} (n={r['n']})"
            out.append(f"{ours} [{paper if paper is not None else '-'}]")
        lines.append(f"| {task} | " + " | ".join(out) + " |")
    runs = {r["task"]: f"{r['device']}; online env steps: {r['env_steps']}" for r in rows}
    if len(set(runs.values())) == 1:
        lines += ["", f"Device(s): {next(iter(runs.values()))}."]
    else:
        lines += ["", "Device(s):"] + [f"- {task}: {where}." for task, where in runs.items()]
    if not all(r["comparable"] for r in rows):
        lines += ["", "Some runs use a reduced configuration (see each folder's summary.md): NOT comparable "
                  "to the paper."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--preset", default="paper")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--results", type=Path, default=Path("results"), help="where task folders live")
    p.add_argument("--out", type=Path, default=Path("experiments/results"))
    p.add_argument("--collect-only", action="store_true")
    p.add_argument("--device-name", default=None, help="device to name where a folder does not record it")
    p.add_argument("extra", nargs=argparse.REMAINDER, help="more `run` options after --")
    a = p.parse_args(argv)
    if not a.collect_only:
        for task in a.tasks:
            args = ["run", "--task", task, "--preset", a.preset, "--finetune.seeds", str(a.seeds),
                    "--out", str(a.results / task / a.preset)] + [x for x in a.extra if x != "--"]
            if cli.main(args) != 0:
                return 2
    rows, panels = collect(a.results, a.preset, a.tasks, a.device_name)
    if not rows:
        print("[table1] nothing to tabulate", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    write_atomic(a.out / f"table1-{a.preset}.md", to_markdown(rows, a.preset))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_atomic(a.out / f"table1-{a.preset}.csv", buf.getvalue())
    wrote = [a.out / f"table1-{a.preset}.md", a.out / f"table1-{a.preset}.csv"]
    if panels:  # tasks whose fine-tuning has evaluated
        wrote.append(plot_panels(panels, a.out / f"figure2-{a.preset}.png"))
    print(to_markdown(rows, a.preset))
    print(json.dumps({"wrote": [str(f) for f in wrote]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
