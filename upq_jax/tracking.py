"""Experiment tracking: the tidy per-run metrics table and live loggers, fed one finished epoch
at a time (`open_tracker(...).on_row` is `training.runner.EpochLoop`'s ``on_row``).

A stage's ``metrics.jsonl`` row holds one list per metric, indexed by run. The tidy table has
one row per (stage, epoch, run): `LEAD` (stage, task, method, beta, seed, run, epoch,
env_steps), then every metric of that run; a stage-wide value (the pretraining ensemble's
return, wall_s) repeats in each run's row. Pretraining's runs are its N CQL agents (method
"CQL", no beta, seed = the agent's index); fine-tuning's are betas x seeds (method
`paper.method_name(beta)`). The evaluation of the policy after k epochs is in epoch k's row,
as in metrics.jsonl (fine-tuning's epoch 0: the pretrained policy, a row of its own).
env_steps counts online steps (0 in pretraining).

Loggers (`--log`): ``csv`` writes the table as ``metrics.csv`` in the results folder, one
epoch's rows appended at a time (the file is rewritten whole, atomically, when a stage starts
or resumes, when new columns appear and when the stage ends), and ``metrics.parquet`` when a
stage ends, where pandas and a Parquet engine are installed; `write_tidy` makes both from a
folder's metrics.jsonl files alone (an older folder, say); ``tensorboard`` writes one event
folder per stage and run under ``tensorboard/<stage>/<run label>`` with the run's fields as
hparams; ``wandb`` opens one W&B run per stage and run (config: task, stage, method, beta,
seed and the stage's settings; group ``<task>/<preset>``). The x axis of both is env_steps in
fine-tuning and the epoch in pretraining.
"""

from __future__ import annotations

import csv
import importlib.util
import io
import json
import os
import re
import uuid
from pathlib import Path
from typing import Any

from upq_jax import config as C
from upq_jax.checkpoint import read_jsonl, write_atomic, write_json
from upq_jax.paper import method_name

LEAD = ("stage", "task", "method", "beta", "seed", "run", "epoch", "env_steps")
STAGES = ("pretrain", "finetune")
TEXT = ("stage", "task", "method")
_INT = re.compile(r"[+-]?\d+")


def _hint(extra: str) -> str:
    return f'pip install "upq_jax[{extra}]" (from a checkout: pip install -e ".[{extra}]")'


# ----------------------------------------------------------------------------- the tidy table
def agent_runs(n_agents: int) -> list[dict]:
    """Pretraining's runs: the N CQL agents."""
    return [{"method": "CQL", "beta": None, "seed": i} for i in range(n_agents)]


def sweep_runs(grid: list[dict]) -> list[dict]:
    """Fine-tuning's runs from `pipeline.stages.run_grid` ({"beta", "seed"} each)."""
    return [{"method": method_name(r["beta"]), "beta": float(r["beta"]), "seed": int(r["seed"])} for r in grid]


def run_label(run: dict) -> str:
    """A file-name-safe name of a run: cql-agent0, off2onrl-seed1, upq-b0.01-seed0."""
    if run["method"] == "CQL":
        return f"cql-agent{run['seed']}"
    return ("off2onrl" if not run["beta"] else f"upq-b{run['beta']:g}") + f"-seed{run['seed']}"


def tidy_rows(stage: str, task: str, runs: list[dict], row: dict[str, Any]) -> list[dict[str, Any]]:
    """One metrics.jsonl row -> one tidy row per run. Lists of one value per run are split,
    other values repeat; lists of any other length stay in metrics.jsonl only."""
    n = len(runs)
    steps = row.get("env_steps", row.get("eval_env_steps")) if stage == "finetune" else None
    out = []
    for i, run in enumerate(runs):
        tidy = {"stage": stage, "task": task, **run, "run": i, "epoch": int(row["epoch"]),
                "env_steps": int(steps[i] if isinstance(steps, list) else steps or 0)}
        for k, v in row.items():
            if k in tidy:
                continue
            if isinstance(v, list):
                if len(v) == n:
                    tidy[k] = v[i]
            else:
                tidy[k] = v
        out.append(tidy)
    return out


def stage_rows(out: Path, stage: str, task: str) -> list[dict[str, Any]]:
    """The tidy rows of one stage of a results folder (none before it has a metrics row)."""
    d = Path(out) / stage
    rows = read_jsonl(d / "metrics.jsonl")
    if not rows:
        return []
    if stage == "finetune":
        runs = sweep_runs(json.loads((d / "stage.json").read_text())["runs"])
    else:
        n = max((len(v) for r in rows for v in r.values() if isinstance(v, list)), default=1)
        runs = agent_runs(n)
    return [t for r in rows for t in tidy_rows(stage, task, runs, r)]


def folder_rows(out: str | os.PathLike) -> list[dict[str, Any]]:
    """Every tidy row of a results folder (pretraining's, then fine-tuning's)."""
    out = Path(out)
    task = json.loads((out / "config.json").read_text())["task"]
    return [t for stage in STAGES for t in stage_rows(out, stage, task)]


def columns(rows: list[dict[str, Any]]) -> list[str]:
    """`LEAD`, the metrics in the order they first appear, wall_s last."""
    seen = dict.fromkeys(LEAD)
    for r in rows:
        seen.update(dict.fromkeys(r))
    cols = list(seen)
    return [c for c in cols if c != "wall_s"] + ["wall_s"] * ("wall_s" in seen)


def parquet_engine() -> str | None:
    """The installed engine pandas writes Parquet with (pyarrow, fastparquet), None without one
    or without pandas."""
    if importlib.util.find_spec("pandas") is None:
        return None
    return next((e for e in ("pyarrow", "fastparquet") if importlib.util.find_spec(e) is not None), None)


def _csv(rows: list[dict[str, Any]], cols: list[str], header: bool) -> str:
    text = io.StringIO()
    writer = csv.DictWriter(text, cols, lineterminator="\n")
    if header:
        writer.writeheader()
    writer.writerows({k: "" if v is None else v for k, v in r.items()} for r in rows)
    return text.getvalue()


def write_tidy(out: str | os.PathLike, rows: list[dict[str, Any]] | None = None, parquet: bool = True) -> list[Path]:
    """Rewrite ``out/metrics.csv`` (and with `parquet`, ``out/metrics.parquet`` where a Parquet
    engine is installed) atomically from `rows`, by default the folder's (`folder_rows`);
    returns the paths written."""
    out = Path(out)
    rows = folder_rows(out) if rows is None else rows
    cols = columns(rows)
    written = [write_atomic(out / "metrics.csv", _csv(rows, cols, header=True))]
    engine = parquet_engine() if parquet else None
    if engine is not None:
        import pandas as pd

        tmp = out / ".metrics.parquet.tmp"
        pd.DataFrame(rows, columns=cols).to_parquet(tmp, engine=engine, index=False)
        os.replace(tmp, out / "metrics.parquet")
        written.append(out / "metrics.parquet")
    return written


def _value(column: str, text: str) -> Any:
    if column in TEXT:
        return text
    if text == "":
        return None
    if _INT.fullmatch(text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def read_tidy(path: str | os.PathLike) -> list[dict[str, Any]]:
    """A tidy ``metrics.csv`` (a file or the results folder holding it) -> its rows, with
    numbers as int / float and empty cells as None. pandas users: ``pandas.read_csv(path)``."""
    path = Path(path)
    path = path / "metrics.csv" if path.is_dir() else path
    with path.open(newline="") as f:
        return [{k: _value(k, v) for k, v in r.items()} for r in csv.DictReader(f)]


def log_step(row: dict[str, Any]) -> int:
    """The x axis of the live loggers: env_steps in fine-tuning, the epoch in pretraining."""
    return int(row["env_steps"] if row["stage"] == "finetune" else row["epoch"])


def _scalars(row: dict[str, Any]) -> dict[str, float]:
    """A tidy row's numeric metrics (LEAD and empty values left out)."""
    return {k: float(v) for k, v in row.items()
            if k not in LEAD and isinstance(v, int | float) and not isinstance(v, bool)}


# ----------------------------------------------------------------------------- loggers
class CsvLogger:
    """The results folder's ``metrics.csv``, this stage's rows appended an epoch at a time (see
    the module docstring); Parquet at the end."""

    def __init__(self, out: Path, stage: str, task: str):
        self.out, self.stage, self.task = out, stage, task
        self.cols: list[str] | None = None
        self.first: int | None = None  # the first epoch this process logs (rows before it: metrics.jsonl's)
        self.mine: list[dict[str, Any]] = []

    def _rows(self) -> list[dict[str, Any]]:
        """The folder's rows: the other stages' from their metrics.jsonl, this one's before
        `first` from its own, then those logged here."""
        rows = []
        for stage in STAGES:
            if stage != self.stage:
                rows += stage_rows(self.out, stage, self.task)
            else:
                rows += [r for r in stage_rows(self.out, stage, self.task) if r["epoch"] < self.first] + self.mine
        return rows

    def log(self, rows: list[dict[str, Any]]) -> None:
        if self.first is None:
            self.first = rows[0]["epoch"]
        self.mine += rows
        if self.cols is not None and all(k in self.cols for r in rows for k in r):
            with (self.out / "metrics.csv").open("a", newline="") as f:
                f.write(_csv(rows, self.cols, header=False))
            return
        everything = self._rows()
        write_tidy(self.out, everything, parquet=False)
        self.cols = columns(everything)

    def close(self) -> None:
        if self.mine:
            write_tidy(self.out, self._rows())


class TensorBoardLogger:
    """One event folder per run, ``logdir/<run label>``; scalars at `log_step`. The writers open
    at the first epoch logged, purging (hiding) events a stopped process wrote from that step on."""

    def __init__(self, logdir: Path, runs: list[dict], fields: dict[str, Any], main_metric: str):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            raise ImportError(f"--log tensorboard needs tensorboardX: {_hint('tensorboard')}") from None
        self._writer_cls, self.logdir, self.runs = SummaryWriter, logdir, runs
        self.fields, self.main_metric, self.writers = fields, main_metric, None

    def _open(self, step: int) -> list:
        from tensorboardX.summary import hparams

        writers = []
        for run in self.runs:
            w = self._writer_cls(os.fspath(self.logdir / run_label(run)), purge_step=step)
            values = {k: v for k, v in {**self.fields, **run}.items() if isinstance(v, str | int | float)}
            for summary in hparams(values, {self.main_metric: None}):  # beta, seed, ... in the HPARAMS tab
                w.file_writer.add_summary(summary)
            writers.append(w)
        return writers

    def log(self, rows: list[dict[str, Any]]) -> None:
        if self.writers is None:
            self.writers = self._open(log_step(rows[0]))
        for r in rows:
            w = self.writers[r["run"]]
            for k, v in _scalars(r).items():
                w.add_scalar(k, v, log_step(r))
            w.flush()

    def close(self) -> None:
        for w in self.writers or ():
            w.close()


class WandbLogger:
    """One W&B run per stage and run; its id is kept in ``<stage>/wandb.json`` so that a resumed
    stage continues the same W&B runs (``WANDB_MODE=offline`` writes them locally, under
    ``<results folder>/wandb``, for ``wandb sync``)."""

    def __init__(self, out: Path, stage: str, runs: list[dict], fields: dict[str, Any], settings: C.WandbConfig,
                 group: str):
        try:
            import wandb
        except ImportError:
            raise ImportError(f"--log wandb needs wandb: {_hint('wandb')}") from None
        ids_file = out / stage / "wandb.json"
        ids = json.loads(ids_file.read_text()).get("ids", []) if ids_file.exists() else []
        if len(ids) != len(runs):
            ids = [uuid.uuid4().hex[:12] for _ in runs]
            write_json(ids_file, {"ids": ids})
        self.runs = [
            wandb.init(project=settings.project, entity=settings.entity, group=settings.group or group,
                       job_type=stage, name=f"{stage} {run_label(run)}", id=run_id, resume="allow",
                       config={**fields, "stage": stage, **run}, dir=os.fspath(out), reinit="create_new",
                       settings=wandb.Settings(console="off", silent=True))
            for run, run_id in zip(runs, ids, strict=True)
        ]

    def log(self, rows: list[dict[str, Any]]) -> None:
        for r in rows:
            self.runs[r["run"]].log({**_scalars(r), "epoch": r["epoch"], "env_steps": r["env_steps"]},
                                    step=log_step(r))

    def close(self) -> None:
        for run in self.runs:
            run.finish()


class Tracker:
    """One stage's loggers; `on_row` turns a finished metrics.jsonl row into tidy rows for them."""

    def __init__(self, stage: str, task: str, runs: list[dict], loggers: list):
        self.stage, self.task, self.runs, self.loggers = stage, task, runs, loggers

    def on_row(self, row: dict[str, Any]) -> None:
        rows = tidy_rows(self.stage, self.task, self.runs, row)
        for logger in self.loggers:
            logger.log(rows)

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()

    def __enter__(self) -> Tracker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_NEEDS = {"tensorboard": ("tensorboardX", "tensorboard"), "wandb": ("wandb", "wandb")}


def check_loggers(kinds: tuple[str, ...]) -> None:
    """One-line ValueError / ImportError for --log values that are invalid or whose package is
    not installed, before a run writes anything."""
    for kind in C.log_kinds(tuple(kinds)):
        if kind in _NEEDS and importlib.util.find_spec(_NEEDS[kind][0]) is None:
            raise ImportError(f"--log {kind} needs {_NEEDS[kind][0]}: {_hint(_NEEDS[kind][1])}")


def open_tracker(kinds: tuple[str, ...], out: str | os.PathLike, stage: str, task: str, preset: str,
                 runs: list[dict], settings: dict[str, Any] | None = None,
                 wandb: C.WandbConfig | None = None) -> Tracker:
    """The loggers `kinds` asks for (`config.log_kinds` of --log) for one stage of the results
    folder `out`; `settings` (the stage's config) goes into each W&B run's config."""
    out, kinds = Path(out), C.log_kinds(tuple(kinds))
    fields = {"task": task, "preset": preset, "stage": stage}
    loggers: list = []
    try:
        for kind in kinds:
            if kind == "csv":
                loggers.append(CsvLogger(out, stage, task))
            elif kind == "tensorboard":
                loggers.append(TensorBoardLogger(out / "tensorboard" / stage, runs, fields,
                                                 "return" if stage == "finetune" else "return_ensemble"))
            elif kind == "wandb":
                loggers.append(WandbLogger(out, stage, runs, {**fields, **(settings or {})}, wandb or C.WandbConfig(),
                                           f"{task}/{preset}"))
    except BaseException:
        for logger in loggers:
            logger.close()
        raise
    return Tracker(stage, task, runs, loggers)
