"""The headline speed figures of a Table 1 row on one GPU -> experiments/results/benchmarks/summary.json.

    python experiments/benchmarks/summary.py [--dir experiments/results/benchmarks]

Each figure is read from the newest GPU record that measures it and names that record beside it
(`<figure>_source`: the file and the row); nothing is typed in by hand. A figure no record
measures yet is null, with its source null.

- `cql_4x1M_min`: CQL pretraining of 4 vmapped agents for 1M updates each, at the default
  precision (`PretrainConfig.precision`): precision_learning.json's whole paper-setting run of
  that precision (evaluations and checkpoints included; other arguments only fine-tuning's), else
  precision_ab.json's CQL row, else pretrain.json's current code.
- `finetune_16x200_min`: 16 vmapped fine-tuning runs for 200 epochs (the first trains 10x
  longer where the record times it): precision_ab.json's 16-run row (5 evaluation episodes per
  epoch), else finetune.json's 16-run sweep (10 episodes per epoch, 200 equal epochs).
- `finetune_16_over_1`: that 16-run epoch over the 1-run epoch of the same record, each at
  the evaluation site the pipeline picks for its run count.
- `row_end_to_end_min`: one task's whole row (`make run`, paper settings, 4 seeds) as row.json
  records it. Its pretraining and fine-tuning stages, where they ran at today's default
  precisions, give `cql_4x1M_min` and `finetune_16x200_min` instead (the whole stages of a real
  run: compilation, checkpoints and the evaluations of improving policies included).
- `device`: the GPU of the records (a list where they differ).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from upq_jax.checkpoint import write_json
from upq_jax.config import FinetuneConfig, PretrainConfig
from upq_jax.pipeline.placement import finetune_auto_site

DEFAULT_DIR = Path(__file__).resolve().parents[2] / "experiments" / "results" / "benchmarks"


def _load(d: Path, name: str):
    path = d / name
    return json.loads(path.read_text()) if path.exists() else None


def _from_precision_ab(rec: dict | None) -> dict:
    """Figures of a precision_ab.json (the default-precision rows of its newest full-size GPU
    measurement that has them; the file is one record, or several as "measurements", oldest first)."""
    out = {}
    default = {"cql": PretrainConfig().precision, "finetune": FinetuneConfig().precision}
    for m in reversed((rec or {}).get("measurements", [rec] if rec else [])):
        if m.get("small") or m.get("platform") != "gpu":
            continue
        rows = {(r["stage"], r.get("agents", r.get("runs"))): r for r in m["rows"]
                if r["precision"] == default[r["stage"]]}
        src = f"precision_ab.json ({m['date']}, {m['commit']})"
        if ("cql", 4) in rows and "cql_4x1M_min" not in out:
            out["cql_4x1M_min"] = (rows[("cql", 4)]["minutes_4x1M"], f"{src}: cql, 4 agents, default precision",
                                   m["device"])
        if ("finetune", 16) in rows and ("finetune", 1) in rows and "finetune_16x200_min" not in out:
            sweep = rows[("finetune", 16)]
            out["finetune_16x200_min"] = (sweep["minutes_200_epochs"],
                                          f"{src}: finetune, 16 runs, {sweep['eval_episodes']} evaluation episodes",
                                          m["device"])
            out["finetune_16_over_1"] = (sweep["seconds_per_epoch"] / rows[("finetune", 1)]["seconds_per_epoch"],
                                         f"{src}: finetune, 16 runs over 1 run", m["device"])
    return out


def _pretraining_unchanged(extra_args: list[str]) -> bool:
    """Whether `pretrain` arguments leave the pretraining as the preset's: only fine-tuning
    options (``--finetune.<field> VALUE...``, recorded in the folder's config) and ``--no-progress``."""
    finetune_option = False
    for arg in extra_args:
        if arg.startswith("--"):
            finetune_option = arg.startswith("--finetune.")
            if not finetune_option and arg != "--no-progress":
                return False
        elif not finetune_option:
            return False
    return True


def _from_precision_learning(rec: dict | None) -> dict:
    """The CQL figure of a precision_learning.json: its paper-setting run at the default precision."""
    if (rec is None or rec.get("platform") != "gpu" or rec.get("preset") != "paper"
            or rec.get("stage", "pretrain") != "pretrain" or not _pretraining_unchanged(rec.get("extra_args", []))):
        return {}
    default = PretrainConfig().precision
    for r in rec["runs"]:
        if r["precision"] == default and r.get("agents") == 4 and not r.get("reused_from"):  # timed here
            src = (f"precision_learning.json ({rec['date']}, {rec['commit']}): {rec['task']}, the whole pretraining "
                   f"run, {default} precision")
            return {"cql_4x1M_min": (r["minutes_4x1M"], src, rec["device"])}
    return {}


def _gpu_measurements(rec: dict | None):
    """(measurement, its GPU records), newest first (a record's measurements are appended in order)."""
    for m in reversed((rec or {}).get("measurements", [])):
        records = [r for r in m["records"] if r.get("platform") == "gpu"]
        if records:
            yield m, records


def _from_pretrain(rec: dict | None) -> dict:
    for m, records in _gpu_measurements(rec):
        for r in records:
            if r.get("code") == "current" and r.get("n_agents") == 4:
                return {"cql_4x1M_min": (r["minutes_per_1M_updates_all_agents"],
                                         f"pretrain.json ({m['date']}, {m['commit']}): current code, 4 agents",
                                         r["device"])}
    return {}


def _from_finetune(rec: dict | None) -> dict:
    for m, records in _gpu_measurements(rec):
        epochs = {(r["runs"], r["eval_site"]): r["epoch_s"] for r in records if r.get("bench") == "sweep_ratio"}
        one, sweep = (epochs.get((n, finetune_auto_site(n, beside_accelerator=True))) for n in (1, 16))
        if one and sweep:
            src = f"finetune.json ({m['date']}, {m['commit']}): sweep_ratio"
            device = records[0]["device"]
            return {"finetune_16x200_min": (200 * sweep / 60, f"{src}, 16 runs, 10 evaluation episodes", device),
                    "finetune_16_over_1": (sweep / one, f"{src}, 16 runs over 1 run", device)}
    return {}


def _from_row(rec: dict | None) -> dict:
    """The whole row, and each of its stages that ran at today's default precision."""
    if rec is None or rec.get("platform") != "gpu" or rec.get("preset") != "paper":
        return {}
    src = f"row.json ({rec['date']}, {rec['commit']}): {rec['task']}"
    out = {"row_end_to_end_min": (rec["wall_s"] / 60, src, rec["device"])}
    if rec.get("pretrain_s") and rec.get("pretrain_precision") == PretrainConfig().precision:
        out["cql_4x1M_min"] = (rec["pretrain_s"] / 60, f"{src}, its pretraining stage", rec["device"])
    if rec.get("finetune_s") and rec.get("finetune_precision") == FinetuneConfig().precision:
        out["finetune_16x200_min"] = (rec["finetune_s"] / 60, f"{src}, its fine-tuning stage", rec["device"])
    return out


FIGURES = ("cql_4x1M_min", "finetune_16x200_min", "finetune_16_over_1", "row_end_to_end_min")


def summarise(d: Path) -> dict:
    """The summary of the records in folder `d` (later sources in the list below win)."""
    found: dict = {}
    for part in (_from_pretrain(_load(d, "pretrain.json")), _from_finetune(_load(d, "finetune.json")),
                 _from_precision_ab(_load(d, "precision_ab.json")),
                 _from_precision_learning(_load(d, "precision_learning.json")), _from_row(_load(d, "row.json"))):
        found.update(part)
    devices = sorted({dev for _, _, dev in found.values()})
    out: dict = {"device": devices[0] if len(devices) == 1 else (devices or None)}
    for name in FIGURES:
        value, source, _ = found.get(name, (None, None, None))
        out[name] = None if value is None else round(value, 3)
        out[f"{name}_source"] = source
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", type=Path, default=DEFAULT_DIR, help="the benchmark records' folder")
    a = p.parse_args(argv)
    if not a.dir.is_dir():
        p.error(f"--dir {a.dir}: no such folder (the benchmark records live in {DEFAULT_DIR})")
    summary = summarise(a.dir)
    write_json(a.dir / "summary.json", summary)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
