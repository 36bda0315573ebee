"""One Table 1 row end to end, timed: `make run` at the paper's settings with 4 seeds per beta.

    python experiments/benchmarks/row.py OUT.json [--task hopper-medium] [--results DIR] [--fresh-data]
        [--publish experiments/results/TASK] [-- ARGS...]

Runs `python -m upq_jax run --task TASK --preset paper --finetune.seeds 4 --out DIR` (data,
4 CQL agents x 1M updates, the 16-run fine-tuning sweep, the report) in a fresh process and
writes OUT.json: the wall seconds of the whole command, of pretraining and of fine-tuning (as
their stage records give them, compilation and evaluations included), each stage's matmul
precision, the results folder, and the machine, date and commit. The
results folder must not exist yet, so the row is timed from nothing but the dataset cache
(`$UPQ_JAX_DATA_DIR`; `--fresh-data` points it at an empty folder, so generation is timed too).
`--publish DEST` then publishes the row as `experiments/table1.py` does (`upq_jax.pipeline.publish`:
DEST replaced, the ensemble shipped into `--ensembles`), after the timing, and the record names
DEST. `experiments/benchmarks/summary.py` reads the record as row.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from upq_jax.bench import record_header
from upq_jax.checkpoint import write_json
from upq_jax.pipeline.ensembles import ensemble_dir
from upq_jax.pipeline.publish import publish


def stage_seconds(folder: Path) -> dict:
    """Pretraining's and fine-tuning's wall seconds as the results folder records them."""
    out = {}
    metrics = folder / "pretrain" / "metrics.jsonl"
    if metrics.exists():
        lines = metrics.read_text().splitlines()
        out["pretrain_s"] = json.loads(lines[-1]).get("wall_s") if lines else None
    done = folder / "finetune" / "done.json"
    if done.exists():
        out["finetune_s"] = json.loads(done.read_text()).get("wall_s")
    return out


def stage_precisions(folder: Path) -> dict:
    """The matmul precisions the row's stages ran at, as its config.json records them."""
    cfg = json.loads((folder / "config.json").read_text())
    return {"pretrain_precision": cfg["pretrain"]["precision"], "finetune_precision": cfg["finetune"]["precision"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="the record to write (JSON)")
    p.add_argument("--task", default="hopper-medium")
    p.add_argument("--results", type=Path, default=None, help="results folder (default: a new temporary one)")
    p.add_argument("--preset", default="paper", help="the pipeline's preset (summary.py reads paper rows only)")
    p.add_argument("--fresh-data", action="store_true", help="generate the dataset too (an empty data cache)")
    p.add_argument("--publish", type=Path, default=None, metavar="DEST",
                   help="publish the finished row into DEST (e.g. experiments/results/TASK), replacing it")
    p.add_argument("--ensembles", type=Path, default=ensemble_dir(),
                   help="(with --publish) where the row's float16 ensemble is shipped as <task>.msgpack")
    argv = sys.argv[1:] if argv is None else list(argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    a, extra = p.parse_args(argv[:cut]), argv[cut + 1:]  # after --: more `upq_jax run` arguments
    results = a.results or Path(tempfile.mkdtemp(prefix="row-")) / a.task
    if results.exists():
        p.error(f"--results {results} exists; give a new folder so the row is timed from the start")
    env = dict(os.environ)
    if a.fresh_data:
        env["UPQ_JAX_DATA_DIR"] = tempfile.mkdtemp(prefix="row-data-")
    cmd = [sys.executable, "-m", "upq_jax", "run", "--task", a.task, "--preset", a.preset, "--finetune.seeds", "4",
           "--out", str(results), "--no-progress", *extra]
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, env=env).returncode
    wall = time.perf_counter() - t0
    if rc != 0:
        print(f"row.py: `{' '.join(cmd)}` exited with {rc}; no record written", file=sys.stderr)
        return rc
    # the header after the run: asking JAX for the device makes this process take it
    record = {**record_header("row"), "task": a.task, "preset": a.preset, "command": cmd[1:],
              "fresh_data": a.fresh_data, "wall_s": wall, **stage_seconds(results), **stage_precisions(results),
              "results": str(results)}
    if a.publish is not None:
        publish(results, a.publish, ensembles=a.ensembles, force=True)
        record["published"] = str(a.publish)
    write_json(a.out, record)
    print(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
