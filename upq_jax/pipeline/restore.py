"""A published pretraining taken up again: `finetune` / `run --pretrained-from experiments/results/<task>`.

`upq_jax.pipeline.publish` keeps a finished pretraining's records (``pretrain/done.json`` with the
agents' final evaluation, its metrics, ``devices.json``) and ships its ensemble as
``<ensembles>/<task>.msgpack`` (float16, named with its sha256 in ``pretrain/ensemble.json``).
`restore_pretraining` writes them back as a finished pretraining stage of a results folder, so
that fine-tuning starts from the shipped ensemble and the folder's report still has the CQL row,
without pretraining again:

- the published folder's pretraining settings must be this run's (`config.json`'s "pretrain"
  against `Stages.pretrain`), and the dataset built here must be the one it was made on (the
  same source, transitions and return mean; the path may differ, as generated datasets live in
  each machine's data folder and are the same on every machine, docs/datasets.md);
- the ensemble file must be the one published with it (its sha256);
- the stage's fingerprint is computed here, from this run's settings and this dataset, so the
  pipeline takes the stage as done; ``pretrain/restored.json`` says where it came from and that
  fine-tuning starts from float16-rounded weights (within 2^-11 of each value), not the float32
  file of the original run.

Every problem is a one-line `RestoreError`; nothing is written unless all checks pass, and the
stage folder appears whole (written beside itself, then renamed).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from upq_jax import config as C
from upq_jax.checkpoint import read_jsonl, write_atomic, write_json
from upq_jax.data import DatasetInfo
from upq_jax.data.policies import file_sha256
from upq_jax.pipeline.datasets import data_fingerprint
from upq_jax.pipeline.ensembles import ensemble_dir
from upq_jax.pipeline.folder import SAME_DATA, Log, pretrain_fingerprints
from upq_jax.pipeline.publish import ENSEMBLE_RECORD
from upq_jax.pipeline.settings import Stages


class RestoreError(ValueError):
    """The published folder cannot stand in for this run's pretraining."""


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise RestoreError(f"{path}: cannot be read ({e})") from None


def pretraining_differences(config: dict, pretrain: C.PretrainConfig) -> dict[str, tuple]:
    """The fields in which a results folder's pretraining settings (its config.json, `config`)
    differ from `pretrain`: field -> (there, here), every field compared but `config.UNHASHED`'s
    (they change neither what is learned nor what a result means); a field added since, which
    the folder lacks, had its `config.HASHED_UNLESS_AS_BEFORE` value."""
    mine = json.loads(json.dumps(C.to_dict(pretrain)))  # as config.json holds them (tuples as lists)
    return C.settings_differences(config.get("pretrain") or {}, mine)


def check_published(published: Path, st: Stages, info: DatasetInfo, ensembles: Path) -> tuple[dict, Path, str]:
    """(the published pretrain/done.json, the ensemble file, its sha256) once every check passes."""
    done_path = published / "pretrain" / "done.json"
    if not done_path.is_file():
        raise RestoreError(f"--pretrained-from {published}: no finished pretraining there (no pretrain/done.json)")
    config = _read(published / "config.json")
    if config.get("task") != st.task:
        raise RestoreError(f"--pretrained-from {published}: a {config.get('task')} folder, not {st.task}")
    differ = pretraining_differences(config, st.pretrain)
    if differ:
        raise RestoreError(f"--pretrained-from {published}: its pretraining differs from this run's in "
                           + ", ".join(f"{k} ({there!r} there, {here!r} here)" for k, (there, here) in differ.items())
                           + "; pass the same --pretrain options or pretrain here")
    before = _read(published / "pretrain" / "stage.json").get("data") or {}
    here = data_fingerprint(info)
    if any(before.get(k) != here[k] for k in SAME_DATA):
        raise RestoreError(f"--pretrained-from {published}: made on other data ("
                           + ", ".join(f"{k} {before.get(k)!r}" for k in SAME_DATA) + "; here "
                           + ", ".join(f"{k} {here[k]!r}" for k in SAME_DATA) + ")")
    record_path = published / "pretrain" / ENSEMBLE_RECORD
    if not record_path.is_file():
        raise RestoreError(f"--pretrained-from {published}: no pretrain/{ENSEMBLE_RECORD} naming its shipped "
                           "ensemble (publish the run again to record it)")
    record = _read(record_path)
    ensemble = ensembles / str(record.get("file"))
    if not ensemble.is_file():
        raise RestoreError(f"--pretrained-from {published}: its ensemble {ensemble} does not exist")
    sha = file_sha256(ensemble)
    if sha != record.get("sha256"):
        raise RestoreError(f"--pretrained-from {published}: {ensemble} is not the ensemble published with it "
                           f"(sha256 {sha[:16]}..., recorded {str(record.get('sha256'))[:16]}...)")
    return _read(done_path), ensemble, sha


def restore_pretraining(st: Stages, info: DatasetInfo, published: str | Path, ensembles: str | Path | None = None,
                        log: Log = print) -> Path:
    """Write the published pretraining of `published` as `st.out`'s finished pretraining stage
    (module docstring); a finished stage already there is left to the pipeline's own check.
    Returns the stage folder."""
    published = Path(published)
    d = st.out / "pretrain"
    if (d / "done.json").is_file():
        return d
    if d.exists():
        raise RestoreError(f"--pretrained-from {published}: {d} holds an unfinished pretraining; "
                           "remove it or choose another --out")
    done, ensemble, sha = check_published(published, st, info, Path(ensembles or ensemble_dir()))
    data = data_fingerprint(info)
    fp = pretrain_fingerprints(st.pretrain, data)[0]
    new = d.with_name(d.name + ".restoring")
    shutil.rmtree(new, ignore_errors=True)
    write_json(new / "stage.json", {"fingerprint": fp, "data": data})
    rows = read_jsonl(published / "pretrain" / "metrics.jsonl")  # its .gz
    write_atomic(new / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    if (published / "pretrain" / "devices.json").is_file():
        shutil.copyfile(published / "pretrain" / "devices.json", new / "devices.json")
    shutil.copyfile(ensemble, new / "ensemble.msgpack")
    write_json(new / "restored.json", {
        "from": str(published), "ensemble": str(ensemble), "sha256": sha,
        "note": "the published pretraining: its records, and its shipped ensemble as the stage's ensemble "
                "(float16 weights, each within 2^-11 of the original run's float32 value)"})
    write_json(new / "done.json", {"fingerprint": fp, "final_eval": done.get("final_eval", {})})
    new.rename(d)
    log(f"[pretrain] restored from {published} (ensemble {ensemble})")
    return d
