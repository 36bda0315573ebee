"""The data stage: a task's dataset (given file, D4RL, Minari, the generated cache, or generated
now) and its statistics."""

from __future__ import annotations

import dataclasses

from upq_jax.checkpoint import write_json
from upq_jax.data import Dataset, DatasetError, DatasetInfo, default_paths, resolve_dataset
from upq_jax.data.generate import build_dataset, cache_mismatch
from upq_jax.data.resolve import source_problem
from upq_jax.pipeline.folder import Log
from upq_jax.pipeline.settings import Stages


def resolve(st: Stages, log: Log = print) -> tuple[Dataset, DatasetInfo]:
    """The task's dataset: --dataset, D4RL folder, Minari, generated cache, else generate it."""
    d = st.data

    def generate(task, path):
        log(f"[data] generating {task} into {path}")
        build_dataset(task, path, size=d.size, backend=d.backend, seed=d.seed, progress=st.progress, log=log)

    # a dataset generated with other settings lives in its own folder and never shadows the
    # default one (e.g. n5000-seed1-mjx/); a file made from older behaviour policies is remade
    parts = ([f"n{d.size}"] * (d.size is not None) + [f"seed{d.seed}"] * (d.seed != 0)
             + [d.backend] * (d.backend != "mujoco"))
    cache = default_paths()["cache"] / "-".join(parts) if parts else None
    return resolve_dataset(st.task, dataset_path=d.dataset, cache_dir=cache, generate_fn=generate, log=log,
                           cache_check=lambda path: cache_mismatch(st.task, path, d.size, d.backend, d.seed),
                           source=d.source)


def check_data(st: Stages) -> None:
    """Refuse, before anything is written, data that `resolve` cannot find (a missing
    --data.dataset, or a D4RL or Minari dataset asked for by --data.source and absent)."""
    problem = source_problem(st.task, st.data.source, st.data.dataset)
    if problem is not None:
        raise DatasetError(problem)


def stage_data(st: Stages, log: Log = print) -> tuple[Dataset, DatasetInfo]:
    dataset, info = resolve(st, log)
    write_json(st.out / "dataset.json", dataclasses.asdict(info))
    return dataset, info


def format_datasets(infos: list[dict]) -> str:
    """A Markdown table of dataset statistics (rows are `DatasetInfo` dicts)."""
    lines = ["| task | source | transitions | episodes | return mean +- std | normalised |",
             "|---|---|---|---|---|---|"]
    for i in infos:
        score = "-" if i.get("score_mean") is None else f"{i['score_mean']:.1f} +- {i['score_std']:.1f}"
        lines.append(f"| {i['task']} | {i['source']} | {i['n_transitions']} | {i['n_episodes']} | "
                     f"{i['return_mean']:.1f} +- {i['return_std']:.1f} | {score} |")
    return "\n".join(lines)


def data_fingerprint(info: DatasetInfo) -> dict:
    return {"source": info.source, "path": str(info.path), "n": info.n_transitions,
            "return_mean": info.return_mean}

