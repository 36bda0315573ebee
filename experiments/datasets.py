"""Build the 15 generated datasets (3 environments x random / medium / medium-replay /
medium-expert / expert) and record their statistics beside D4RL's.

    python experiments/datasets.py                       # -> experiments/results/datasets.json
    python experiments/datasets.py --tasks hopper-medium --out /tmp/d.json
    python experiments/datasets.py --tasks hopper-medium hopper-medium-replay --merge --markdown T.md

Each dataset is generated into the pipeline's cache (`$UPQ_JAX_DATA_DIR`, reused when it is
already there and still matches the shipped behaviour policies) from the policies of
`$UPQ_JAX_POLICY_DIR` or the package. A row holds task, transitions, episodes (a segment ends at
a terminal or a time-out, as D4RL's files are counted), return_mean, return_std, the normalised
score, d4rl_return_mean (null where D4RL publishes none), their ratio, seconds, device and the
sha256 of the policy or record behind it; a dataset whose policy is not shipped gets a row of
nulls saying what is missing. `--merge` rebuilds only the given tasks and keeps the other rows
of an existing `--out` (the file and the table then hold them all, in the usual order).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

from upq_jax.checkpoint import write_atomic, write_json
from upq_jax.data import d4rl_filename, default_paths, describe
from upq_jax.data.generate import build_dataset, cache_mismatch
from upq_jax.data.policies import PolicyNotFoundError
from upq_jax.envs import D4RL_RETURN_MEANS, DATASET_KINDS, ENV_NAMES, parse_task

ALL = [f"{env}-{kind}" for kind in DATASET_KINDS for env in ENV_NAMES]


def row(task: str, seed: int = 0) -> dict:
    env_name, kind = parse_task(task)
    path = default_paths()["cache"] / d4rl_filename(env_name, kind)
    t0 = time.perf_counter()
    want = D4RL_RETURN_MEANS.get(task)
    try:
        if not path.is_file() or cache_mismatch(task, path, seed=seed):
            build_dataset(task, path, seed=seed, progress=False, log=lambda *_: None)
    except PolicyNotFoundError as e:  # recorded as missing, with the reason
        return {"task": task, "transitions": None, "episodes": None, "return_mean": None, "return_std": None,
                "score_mean": None, "d4rl_return_mean": want, "ratio_to_d4rl": None, "missing": str(e)}
    d = describe(path)
    return {"task": task, "transitions": d["transitions"], "episodes": d["episodes"],
            "return_mean": round(d["return_mean"], 2), "return_std": round(d["return_std"], 2),
            "score_mean": None if d["score_mean"] is None else round(d["score_mean"], 2),
            "d4rl_return_mean": want, "ratio_to_d4rl": None if want is None else round(d["return_mean"] / want, 3),
            "seconds": round(time.perf_counter() - t0, 1), "device": jax.devices()[0].device_kind,
            "policy_sha256": d["metadata"].get("policy_sha256")}


def merge(old: list[dict], new: list[dict]) -> list[dict]:
    """`old`'s rows with those of `new`'s tasks replaced or added, in the order of ALL."""
    by_task = {r["task"]: r for r in old} | {r["task"]: r for r in new}
    return [by_task[t] for t in ALL if t in by_task]


def markdown(rows: list[dict]) -> str:
    """The rows as docs/datasets.md's table."""
    lines = ["| dataset | transitions | episodes | return mean ± std | normalised | D4RL v2 return mean | ratio |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["transitions"] is None:
            lines.append(f"| {r['task']} | not generated: no behaviour record yet | | | | "
                         f"{r['d4rl_return_mean'] or '-'} | |")
            continue
        d4rl = "-" if r["d4rl_return_mean"] is None else f"{r['d4rl_return_mean']:.1f}"
        ratio = "-" if r["ratio_to_d4rl"] is None else f"{r['ratio_to_d4rl']:.2f}"
        lines.append(f"| {r['task']} | {r['transitions']:,} | {r['episodes']:,} | {r['return_mean']:.1f} ± "
                     f"{r['return_std']:.1f} | {r['score_mean']:.1f} | {d4rl} | {ratio} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=ALL, help="datasets to build (default: all 15)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("experiments/results/datasets.json"))
    p.add_argument("--markdown", type=Path, default=None, help="also write the table of docs/datasets.md here")
    p.add_argument("--merge", action="store_true", help="keep the other tasks' rows of an existing --out")
    args = p.parse_args(argv)
    for t in args.tasks:
        if parse_task(t)[1] is None:
            p.error(f"{t!r} names no dataset kind; e.g. {t}-medium")
    rows = []
    for task in args.tasks:
        rows.append(row(task, args.seed))
        r = rows[-1]
        if r["transitions"] is None:
            print(f"{task:28s} missing: {r['missing']}", flush=True)
            continue
        print(f"{task:28s} {r['transitions']:>9,} transitions {r['episodes']:>6,} episodes "
              f"return {r['return_mean']:9.1f} +- {r['return_std']:7.1f}  D4RL {r['d4rl_return_mean'] or '-'}"
              f"  ({r['seconds']:.0f} s)", flush=True)
    if args.merge and args.out.exists():
        rows = merge(json.loads(args.out.read_text()), rows)
    write_json(args.out, rows)
    print(f"wrote {args.out}")
    if args.markdown:
        write_atomic(args.markdown, markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
