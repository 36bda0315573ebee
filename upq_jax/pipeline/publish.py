"""A finished results folder in the form it is shared and committed in (experiments/results/<task>/):
no checkpoints, every stage's metrics gzipped, and the pretrained ensemble as a float16 file by
task name (`upq_jax.pipeline.ensembles`).

    publish(src, dest, ensembles=ensemble_dir())

What ``dest`` gets from ``src``:

- ``config.json``, ``dataset.json``, ``summary.json``, ``summary.md``, ``curves.png`` as they are;
- per stage (``pretrain/``, ``finetune/``): ``stage.json``, ``done.json``, ``devices.json`` (and a
  restored pretraining's ``restored.json``, `upq_jax.pipeline.restore`) as they are and
  ``metrics.jsonl.gz``: ``metrics.jsonl`` with each number written as the shortest decimal that
  reads back to the same float32 (the metrics are float32, so they are kept exactly; wall times
  keep 7 significant digits), gzipped (`upq_jax.checkpoint.read_jsonl` reads it where
  ``metrics.jsonl`` is asked for);
- not the checkpoints, ``pretrain/ensemble.msgpack`` or the tidy ``metrics.csv`` (table1 reads
  the same evaluations from ``finetune/metrics.jsonl.gz``).

``<ensembles>/<task>.msgpack`` gets the ensemble without its target critics, in float16
(`upq_jax.training.pretrain.drop_target_critics`), packed (`upq_jax.checkpoint.save_params`):
about 1.5 MB for 4 agents at 2 x 256, 43% of float32, so that the 12 tasks' ensembles fit the
repository. Fine-tuning from it starts from weights rounded to within 2^-11 of each value
(2^-25 below 2^-14), so it is not bit-identical to the run of the folder; its metadata keeps
the float32 file's sha256, and ``dest/pretrain/ensemble.json`` names the file and its own sha256,
so that the pretraining can be taken up again from the two (`upq_jax.pipeline.restore`). A folder
whose pretraining was itself restored from that same file leaves the file as it is.

Only finished stages are published (a stage folder without ``done.json`` is an error), and an
existing ``dest`` or ensemble file is replaced only with ``force``. Both are written beside
themselves and renamed into place one after the other, the ensemble last, so an interrupted
publish leaves the old ones (or, between the two renames, the new folder beside the old ensemble).
"""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import numpy as np

from upq_jax.checkpoint import read_jsonl, write_atomic, write_json
from upq_jax.data.policies import file_sha256
from upq_jax.training.pretrain import drop_target_critics

FILES = ("config.json", "dataset.json", "summary.json", "summary.md", "curves.png")
STAGES = ("pretrain", "finetune")
STAGE_FILES = ("stage.json", "done.json", "devices.json", "restored.json")
ENSEMBLE_RECORD = "ensemble.json"
"""pretrain/ensemble.json of a published folder: {"file": "<task>.msgpack", "sha256": ...}"""


class PublishError(ValueError):
    """The source folder is not a finished run or cannot be read, or the destination is taken."""


def _float32_short(x):
    """Floats (also inside lists and dicts) as the shortest decimal of their float32 value."""
    if isinstance(x, float):
        return float(np.format_float_positional(np.float32(x), unique=True, trim="-")) if np.isfinite(x) else x
    if isinstance(x, list):
        return [_float32_short(v) for v in x]
    if isinstance(x, dict):
        return {k: _float32_short(v) for k, v in x.items()}
    return x


def packed_metrics(rows: list[dict]) -> bytes:
    """JSON lines of `rows` (float32-shortest numbers), gzipped with no timestamp: the same rows
    give the same bytes."""
    text = "".join(json.dumps(_float32_short(r)) + "\n" for r in rows)
    return gzip.compress(text.encode(), compresslevel=9, mtime=0)


def task_of(src: Path) -> str:
    cfg = src / "config.json"
    if not cfg.is_file():
        raise PublishError(f"{src}: not a results folder (no config.json)")
    return json.loads(cfg.read_text())["task"]


def _write_folder(src: Path, new: Path, stages: list[str]) -> list[Path]:
    """The published files of `src` (`FILES`, each stage's `STAGE_FILES` and packed metrics) in `new`."""
    written = []
    for name in FILES:
        if (src / name).is_file():
            written.append(write_atomic(new / name, (src / name).read_bytes()))
    for s in stages:
        for name in STAGE_FILES:
            if (src / s / name).is_file():
                written.append(write_atomic(new / s / name, (src / s / name).read_bytes()))
        rows = read_jsonl(src / s / "metrics.jsonl")
        written.append(write_atomic(new / s / "metrics.jsonl.gz", packed_metrics(rows)))
    return written


def _restored_from(src: Path, ens_dest: Path) -> str | None:
    """The sha256 of `ens_dest` if `src`'s pretraining was restored from that file as it is now."""
    rec = src / "pretrain" / "restored.json"
    if not (rec.is_file() and ens_dest.is_file()):
        return None
    sha = file_sha256(ens_dest)
    return sha if json.loads(rec.read_text()).get("sha256") == sha else None


def publish(src: str | Path, dest: str | Path, ensembles: str | Path | None = None, force: bool = False) -> list[Path]:
    """Write the shareable form of the results folder `src` to `dest` and, with `ensembles`, its
    float16 ensemble to ``<ensembles>/<task>.msgpack``. Returns the paths written."""
    src, dest = Path(src), Path(dest)
    task = task_of(src)
    if not (src / "pretrain" / "done.json").is_file():
        raise PublishError(f"{src}: pretraining has not finished (no pretrain/done.json); nothing to publish")
    stages = [s for s in STAGES if (src / s).is_dir()]
    for s in stages:
        if not (src / s / "done.json").is_file():
            raise PublishError(f"{src}/{s}: this stage has not finished (no done.json); run it to the end first")
    ens_src = src / "pretrain" / "ensemble.msgpack"
    ens_dest = Path(ensembles) / f"{task}.msgpack" if ensembles is not None else None
    if ens_dest is not None and not ens_src.is_file():
        raise PublishError(f"{src}: no pretrain/ensemble.msgpack to ship (publish without an ensembles folder)")
    if dest.resolve() == src.resolve():
        raise PublishError(f"{dest}: the destination is the source folder; publish into another folder")
    taken = [p for p in (dest, ens_dest) if p is not None and p.exists()]
    if taken and not force:
        raise PublishError(f"{', '.join(map(str, taken))} exists already; pass force to replace it")

    new = dest.with_name(dest.name + ".publishing")
    shutil.rmtree(new, ignore_errors=True)
    ens_new = None
    try:
        if ens_dest is not None:  # first, so that an ensemble that cannot ship leaves dest as it was
            ens_sha = _restored_from(src, ens_dest)  # the shipped file itself: kept, byte for byte
            if ens_sha is None:
                ens_new = drop_target_critics(ens_src, ens_dest.with_name(ens_dest.name + ".publishing"), half=True)
                ens_sha = file_sha256(ens_new)
        written = _write_folder(src, new, stages)
        if ens_dest is not None:
            written.append(write_json(new / "pretrain" / ENSEMBLE_RECORD, {"file": ens_dest.name, "sha256": ens_sha}))
    except BaseException as e:
        shutil.rmtree(new, ignore_errors=True)
        if ens_new is not None:
            ens_new.unlink(missing_ok=True)
        if isinstance(e, ValueError):  # an unreadable ensemble or metrics file, an ensemble beyond float16
            raise PublishError(str(e)) from None
        raise
    old = dest.with_name(dest.name + ".replaced")
    if dest.exists():
        dest.rename(old)
    new.rename(dest)
    shutil.rmtree(old, ignore_errors=True)
    written = [dest / p.relative_to(new) for p in written]
    if ens_new is not None:
        written.append(ens_new.replace(ens_dest))
    return written
