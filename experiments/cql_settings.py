"""Which CQL settings keep a task's critics bounded: pretraining variants side by side, one record.

    python experiments/cql_settings.py OUT.json --task walker2d-medium-replay --epochs 200 \\
        --variant preset= --variant seed1="--pretrain.seed 1" \\
        --variant weight10="--pretrain.min-q-weight 10" --variant logstd5="--pretrain.log-std-min -5"
    python experiments/cql_settings.py OUT.json --from tf32=RESULTS_DIR f16=RESULTS_DIR ...

The first form runs each variant as ``python -m upq_jax pretrain --task T --preset P (paper)
--pretrain.epochs E --out <work>/<name> --no-progress ARGS``, all at once on the machine (the
dataset made once before them; each process with its share of the accelerator's memory, which
time-slices between them), and keeps going when one stops (a diverging critic stops its run:
`--pretrain.q-limit`). The second form summarises results
folders that exist already (finished or stopped). Either way OUT.json holds, per variant: its
options, how it ended (the error line of a stopped run), the epochs it finished, each agent's
mean Q on the data's actions every 10th epoch and at its last epoch, each agent's largest |Q|,
the evaluations' returns (agents and ensemble), the median wall time of an epoch (of variants run
at once: each with its share of the machine), the bound the pretraining checks Q against
(`upq_jax.training.pretrain.q_bound` on the dataset's rewards, where the dataset file is at hand)
and which machine and commit ran it (the folder's ``pretrain/devices.json``).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

from upq_jax.agents.cql import CQLHParams
from upq_jax.bench import record_header, share_accelerator
from upq_jax.checkpoint import read_jsonl, write_json
from upq_jax.config import PretrainConfig
from upq_jax.training.pretrain import diverging_agent, q_bound
from upq_jax.training.runner import STOPPED_IN_EPOCH


def summarise(folder: Path, dataset: Path | None = None) -> dict:
    """One variant's record from its results folder (`pretrain/metrics.jsonl`, `config.json`, ...);
    `dataset`: the dataset file, where the folder's own path to it is not at hand."""
    rows = read_jsonl(folder / "pretrain" / "metrics.jsonl")
    q = np.array([r["q_data"] for r in rows], dtype=np.float64) if rows else np.zeros((0, 0))
    out = {
        "folder": str(folder),
        "epochs_done": rows[-1]["epoch"] if rows else 0,
        "q_data_every10": {r["epoch"]: r["q_data"] for r in rows if r["epoch"] % 10 == 0 or r is rows[-1]},
        "q_data_absmax": np.abs(q).max(axis=0).tolist() if q.size else [],
        "returns": {r["epoch"]: {"agents": r["return_agents"], "ensemble": r["return_ensemble"]}
                    for r in rows if "return_ensemble" in r},
        "devices": json.loads((folder / "pretrain" / "devices.json").read_text())
        if (folder / "pretrain" / "devices.json").is_file() else None,
        # wall time per epoch after the first (which compiles); variants run at once share the machine
        "epoch_s_median": float(np.median(np.diff([r["wall_s"] for r in rows]))) if len(rows) >= 2 else None,
    }
    cfg_path, info_path = folder / "config.json", folder / "dataset.json"
    if cfg_path.is_file():
        pre = json.loads(cfg_path.read_text())["pretrain"]
        out["pretrain"] = pre
        data = dataset or (json.loads(info_path.read_text()).get("path") if info_path.is_file() else None)
        if data and Path(data).is_file():
            with h5py.File(data) as f:
                rewards = np.asarray(f["rewards"])
            # the bound at the default limit where the run had none (older folders, --pretrain.q-limit 0)
            limit = pre.get("q_limit") or PretrainConfig().q_limit
            out["q_bound"] = q_bound(rewards, float(CQLHParams.create(1).gamma), limit)
            out["first_epoch_past_bound"] = next(
                (r["epoch"] for r in rows if diverging_agent(r["q_data"], out["q_bound"]) is not None), None)
    return out


def run_variants(task: str, preset: str, epochs: int, variants: dict[str, list[str]], work: Path) -> dict:
    """Start every variant's pretraining at once, wait for all; {name: {command, returncode, last
    output line, stopped_in_epoch (a stopped run's, else None)}}.
    The task's dataset is resolved (found or generated) once first, unless every variant names
    its own (``--data.dataset``)."""
    if not all("--data.dataset" in extra for extra in variants.values()):
        subprocess.run([sys.executable, "-m", "upq_jax", "data", task], check=True)
    env = share_accelerator(len(variants))
    procs = {}
    for name, extra in variants.items():
        out = work / name
        if out.exists():
            raise SystemExit(f"cql_settings.py: {out} exists; give a new --work folder")
        cmd = [sys.executable, "-m", "upq_jax", "pretrain", "--task", task, "--preset", preset,
               "--pretrain.epochs", str(epochs), "--out", str(out), "--no-progress", *extra]
        log = open(work / f"{name}.log", "w")  # noqa: SIM115 (closed below)
        procs[name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log, cmd)
    ended = {}
    for name, (proc, log, cmd) in procs.items():
        rc = proc.wait()
        log.close()
        lines = (work / f"{name}.log").read_text().strip().splitlines()
        last = lines[-1] if lines else ""
        stop = STOPPED_IN_EPOCH.search(last)  # a stopped run's error line names the epoch
        ended[name] = {"command": cmd[1:], "returncode": rc, "last_line": last,
                       "stopped_in_epoch": int(stop.group(1)) if stop else None}
        print(f"[cql_settings] {name}: exit {rc}: {ended[name]['last_line']}", flush=True)
    return ended


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="the record to write (JSON)")
    p.add_argument("--task", default="walker2d-medium-replay")
    p.add_argument("--preset", default="paper")
    p.add_argument("--epochs", type=int, default=200, help="pretraining epochs per variant")
    p.add_argument("--variant", action="append", default=[], metavar='NAME="OPTIONS"',
                   help="a variant: its name and its `pretrain` options (empty: the preset as it is); repeatable")
    p.add_argument("--work", type=Path, default=Path("results/cql_settings"), help="where the variants' folders go")
    p.add_argument("--from", dest="existing", nargs="+", default=[], metavar="NAME=FOLDER",
                   help="summarise these results folders instead of running anything")
    p.add_argument("--dataset", type=Path, default=None,
                   help="(with --from) the dataset file, where the folders' own path to it is elsewhere")
    p.add_argument("--ran-on", default=None, metavar="TEXT",
                   help="(with --from) the machine, date and commit of folders without pretrain/devices.json")
    a = p.parse_args(argv)
    pairs = a.existing or a.variant
    if not pairs or any("=" not in x for x in pairs):
        p.error("give --variant NAME=OPTIONS (one or more) or --from NAME=FOLDER (one or more)")
    named = dict(x.split("=", 1) for x in pairs)
    if a.existing:
        folders, ended = {k: Path(v) for k, v in named.items()}, {}
    else:
        a.work.mkdir(parents=True, exist_ok=True)
        ended = run_variants(a.task, a.preset, a.epochs, {k: shlex.split(v) for k, v in named.items()}, a.work)
        folders = {k: a.work / k for k in named}
    record = {**record_header("cql_settings"), "task": a.task,
              "variants": {k: {**ended.get(k, {}), **summarise(f, a.dataset)} for k, f in folders.items()}}
    if a.existing:  # the header describes the machine that summarised, not the one that trained
        record["summarised_from_folders"] = True
        record["ran_on"] = a.ran_on
    write_json(a.out, record)
    for k, v in record["variants"].items():
        print(f"{k}: {v['epochs_done']} epochs, max |Q| per agent {[round(x) for x in v['q_data_absmax']]}, "
              f"past the bound at epoch {v.get('first_epoch_past_bound')}"
              + (f", stopped in epoch {v['stopped_in_epoch']}" if v.get("stopped_in_epoch") else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
