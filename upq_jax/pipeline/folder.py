"""The results folder: its guards (task and preset, writable, fingerprints of finished stages),
the per-stage folders, and the record of which device ran which epochs."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import jax

from upq_jax import config as C
from upq_jax.checkpoint import Checkpointer, write_json
from upq_jax.data.policies import file_sha256
from upq_jax.pipeline.settings import Stages
from upq_jax.version import __version__, source_commit

Log = Callable[[str], None]


class ResultsFolderError(ValueError):
    """The results folder holds something else, or cannot be written."""


def default_out(task: str, preset: str) -> Path:
    return Path("results") / task / preset


def _check_writable(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write_probe"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ResultsFolderError(
            f"results folder {path} is not writable ({e.strerror}); choose another with --out"
        ) from None


def prepare_out(st: Stages) -> Path:
    """Create/validate the results folder: a different task or preset there is an error."""
    out = st.out
    _check_writable(out)
    cfg_path = out / "config.json"
    want = {"task": st.task, "preset": st.preset}
    if cfg_path.exists():
        have = json.loads(cfg_path.read_text())
        if {k: have.get(k) for k in want} != want and not st.force:
            raise ResultsFolderError(
                f"{out} holds results of task={have.get('task')} preset={have.get('preset')}; "
                "pass --force to overwrite or choose another --out"
            )
    else:
        record_config(st)
    return out


def record_config(st: Stages) -> None:
    """config.json: the settings behind the folder's results (rewritten once stages accept them)."""
    write_json(st.out / "config.json", {"task": st.task, "preset": st.preset, "data": C.to_dict(st.data),
                                        "pretrain": C.to_dict(st.pretrain), "finetune": C.to_dict(st.finetune)})


def _describe_data(data: dict) -> str:
    """A data fingerprint (`pipeline.datasets.data_fingerprint`) in words."""
    mean = data.get("return_mean")
    return (f"{data.get('path')}, {data.get('n')} transitions, return mean "
            + (f"{mean:.6g}" if isinstance(mean, float) else str(mean)))


SAME_DATA = ("source", "n", "return_mean")
"""the data fingerprint's fields that identify a dataset wherever it lies"""


def data_identity(data: dict) -> dict:
    """A data fingerprint (`pipeline.datasets.data_fingerprint`) without its path: the same
    dataset in another folder or on another machine (a generated dataset is the same rows on
    every machine, docs/datasets.md) is the same data."""
    return {k: data.get(k) for k in SAME_DATA}


def pretrain_fingerprints(cfg: C.PretrainConfig, data: dict) -> tuple[str, str]:
    """(the pretraining stage's fingerprint: its config and the data's identity; the older one,
    which hashed the data's path too)."""
    return C.fingerprint(cfg, data_identity(data)), C.fingerprint(cfg, data)


def finetune_fingerprints(cfg: C.FinetuneConfig, data: dict, ensemble: Path) -> tuple[str, str]:
    """(the fine-tuning stage's fingerprint: its config, the data's identity and the sha256 of the
    ensemble it starts from; the older one, with the data's path, the ensemble's path and its
    size and modification time)."""
    return (C.fingerprint(cfg, data_identity(data), file_sha256(ensemble)),
            C.fingerprint(cfg, data, str(ensemble), file_stamp(ensemble)))


def stage_dir(out: Path, name: str, fp: str, force: bool, log: Log,
              data: dict | None = None, legacy: str | None = None) -> tuple[Path, bool]:
    """(folder, done) for a stage. A folder made with another fingerprint (its config or
    anything upstream) stops with a one-line error, which names the data where the stage's
    `data` (its data fingerprint, kept in stage.json) is what changed; `force` clears it instead.
    A folder whose fingerprint is `legacy` (the same stage, fingerprinted the older way) counts
    as this one; an unfinished one resumes under `fp`."""
    d = out / name
    done, stage = d / "done.json", d / "stage.json"
    if d.exists():
        rec = json.loads(stage.read_text()) if stage.exists() else {}
        old = rec.get("fingerprint")
        if old is not None and old == legacy and not force:
            old = fp
        if force or (old is not None and old != fp):
            if not force:
                before = rec.get("data")
                if data is not None and before is not None and data_identity(before) != data_identity(data):
                    raise ResultsFolderError(
                        f"{d} was made on other data ({_describe_data(before)}; now {_describe_data(data)}); "
                        "a generated dataset can differ between machines (docs/datasets.md): "
                        "pass --force to redo the stage on this data or choose another --out"
                    )
                raise ResultsFolderError(
                    f"{d} was made with a different {name} config (or upstream data); "
                    "pass --force to redo it or choose another --out"
                )
            log(f"[{name}] --force: removing {d}")
            shutil.rmtree(d)
        elif done.exists():
            log(f"[{name}] done already ({d}); skipping")
            return d, True
        elif stage.exists():
            log(f"[{name}] resuming unfinished stage in {d}")
    d.mkdir(parents=True, exist_ok=True)
    write_json(stage, {"fingerprint": fp, **({"data": data} if data is not None else {})})
    return d, False


def record_device(d: Path, ckpt: Checkpointer) -> None:
    """``d/devices.json``: which device and code ran which epochs of the stage, as
    [{"device", "first_epoch", "commit", "upq_jax"}] (the checkout's commit, "+dirty" when its
    tracked files differ from it; None outside git), one entry per process that resumed it
    (epochs a process ran past its last checkpoint are redone by the next, which replaces its entry)."""
    path, first = d / "devices.json", (ckpt.latest_step() or 0) + 1
    seen = json.loads(path.read_text()) if path.exists() else []
    seen = [x for x in seen if x["first_epoch"] < first] + [{"device": jax.devices()[0].device_kind,
                                                             "first_epoch": first,
                                                             "commit": source_commit(mark_dirty=True),
                                                             "upq_jax": __version__}]
    write_json(path, seen)


def format_devices(devices: list[dict], n_epochs: int) -> str:
    """[{"device", "first_epoch"}] -> "A" or "A (epochs 1-620), B (621-1000)"; epochs before
    the first entry (a stage begun before devices.json existed) are "unrecorded"; consecutive
    processes on the same kind of device make one range, which names where it resumed
    ("A (resumed at epoch 375)", "A (epochs 1-386), B (387-1000, resumed at epoch 922)")."""
    if devices and devices[0]["first_epoch"] > 1:
        devices = [{"device": "unrecorded", "first_epoch": 1}, *devices]
    groups: list[tuple[str, list[int]]] = []  # (device, the first epochs of its processes)
    for x in devices:
        if groups and groups[-1][0] == x["device"]:
            groups[-1][1].append(x["first_epoch"])
        else:
            groups.append((x["device"], [x["first_epoch"]]))
    if not groups:
        return "unrecorded"
    resumed = lambda firsts: f"resumed at epoch{'s' * (len(firsts) > 2)} {', '.join(map(str, firsts[1:]))}"  # noqa: E731
    if len(groups) == 1:
        device, firsts = groups[0]
        return device + (f" ({resumed(firsts)})" if len(firsts) > 1 else "")
    ends = [firsts[0] - 1 for _, firsts in groups[1:]] + [n_epochs]
    return ", ".join(f"{device} ({'epochs ' if i == 0 else ''}{firsts[0]}-{end}"
                     + (f", {resumed(firsts)}" if len(firsts) > 1 else "") + ")"
                     for i, ((device, firsts), end) in enumerate(zip(groups, ends, strict=True)))


def file_stamp(path: Path) -> str:
    s = os.stat(path)
    return f"{s.st_size}-{int(s.st_mtime)}"


def stage_devices(out: Path) -> str | None:
    """Where a folder's finished stages ran, from their devices.json: "X" when one device ran
    both, else "fine-tuning: X; pretraining: A (epochs 1-620), B (621-1000)"."""
    cfg = json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else {}
    have = {}
    for name, label in (("finetune", "fine-tuning"), ("pretrain", "pretraining")):
        done, rec = out / name / "done.json", out / name / "devices.json"
        if not done.exists():
            continue
        if rec.exists():
            devices = json.loads(rec.read_text())
            have[label] = format_devices(devices, cfg.get(name, {}).get("epochs") or devices[-1]["first_epoch"])
        elif "device" in (info := json.loads(done.read_text())):  # fine-tuned before devices.json existed
            have[label] = info["device"]
    if len(set(have.values())) == 1 and "fine-tuning" in have:
        return have["fine-tuning"]
    return "; ".join(f"{k}: {v}" for k, v in have.items()) or None

