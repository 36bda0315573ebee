"""Pretrained CQL ensembles by task name: ``finetune --ensemble hopper-medium`` as well as a path.

Shipped ensembles live in ``upq_jax/assets/ensembles/<task>.msgpack`` (package data), or in
``$UPQ_JAX_ENSEMBLE_DIR`` when set. Each file is what the pretraining stage writes
(`upq_jax.training.pretrain.save_ensemble`), possibly without its target critics and in float16
(`pretrain.drop_target_critics`; the shipped ones are both, written by `upq_jax.pipeline.publish`).
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "UPQ_JAX_ENSEMBLE_DIR"


def ensemble_dir() -> Path:
    """Where ensembles are looked up by name: ``$UPQ_JAX_ENSEMBLE_DIR`` or the package's assets."""
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else Path(__file__).parents[1] / "assets" / "ensembles"


def available_ensembles() -> list[str]:
    """The task names that have an ensemble file (sorted; empty when none is shipped)."""
    folder = ensemble_dir()
    return sorted(p.stem for p in folder.glob("*.msgpack")) if folder.is_dir() else []


def describe_available() -> str:
    names = available_ensembles()
    return ", ".join(names) if names else "none"


def resolve_ensemble(name_or_path: str | Path) -> Path:
    """An existing file is returned as it is; otherwise `name_or_path` is a task name looked up
    in `ensemble_dir()`. Anything else raises a one-line error naming the tasks that have one."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    name = str(name_or_path)
    by_name = ensemble_dir() / f"{name}.msgpack"
    if "/" not in name and not name.endswith(".msgpack") and by_name.is_file():
        return by_name
    if path.exists():
        raise ValueError(f"--ensemble {name}: not a file")
    raise FileNotFoundError(
        f"--ensemble {name}: no such file and no pretrained ensemble of that name "
        f"(tasks with one: {describe_available()}; `python -m upq_jax pretrain --task TASK` makes one)")
