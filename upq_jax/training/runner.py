"""The host-side epoch loop shared by pretraining and fine-tuning.

Each epoch is one call of a jitted function (inside: one `lax.scan`); between epochs this loop
checks for non-finite metrics, evaluates, appends a metrics row (JSON lines, rewritten
atomically), checkpoints, and shows progress with an ETA. Ctrl-C checkpoints the last finished
epoch and stops (`Interrupted`). Resuming restores the latest checkpoint and continues;
per-epoch keys are derived from the epoch index, so a resumed run ends with the same
parameters as an uninterrupted one.

An epoch may also evaluate the state it starts from (fine-tuning plays those episodes during
its collection): it returns them under ``metrics["prior_eval"]``, and they are merged into
the previous epoch's row (epoch 0: a row of its own). The last state is evaluated by `eval_fn`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from upq_jax.checkpoint import Checkpointer, MetricsFile, read_jsonl


class TrainingDiverged(RuntimeError):
    """A loss or metric became NaN/inf; the message names the step and the last checkpoint."""


class Interrupted(RuntimeError):
    """Ctrl-C (SIGINT) between or during epochs; the last finished epoch was checkpointed first."""


@dataclasses.dataclass
class EpochLoop:
    """What to run; `epoch_fn(state, epoch) -> (state, metrics)` with host (numpy) metrics."""

    name: str
    n_epochs: int
    steps_per_epoch: int
    epoch_fn: Callable[[Any, int], tuple[Any, dict[str, Any]]]
    eval_fn: Callable[[Any, int], dict[str, Any]] | None = None
    eval_every: int = 1
    eval_initial: bool = False
    deferred_eval: bool = False
    """evaluations arrive as the next epoch's "prior_eval"; `eval_fn` evaluates only the last state"""
    checkpointer: Checkpointer | None = None
    ckpt_every: int = 10
    metrics_path: Path | None = None
    postfix: Callable[[list[dict[str, Any]]], dict[str, Any]] | None = None
    """rows so far -> progress-bar fields"""
    progress: bool = True
    on_row: Callable[[dict[str, Any]], None] | None = None
    """called once with each row when it is complete and written: at once, or with deferred
    evaluations once the next epoch has merged its evaluation into it (the last row at the end);
    a resumed run passes the rows from its checkpoint on"""


def _first_nonfinite(metrics: dict[str, Any]) -> str | None:
    for k, v in metrics.items():
        arr = np.asarray(v)
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            return k
    return None


def _plain(values: dict[str, Any]) -> dict[str, Any]:
    """Metrics as they are written: numbers and (nested) lists."""
    return {k: np.asarray(v).tolist() for k, v in values.items()}


def run(loop: EpochLoop, state, resume: bool = False):
    """Run epochs [start, n_epochs); returns (state, rows). Raises `TrainingDiverged` on NaN/inf."""
    ckpt, start, rows = loop.checkpointer, 0, []
    if resume and ckpt is not None and ckpt.latest_step() is not None:
        start = ckpt.latest_step()
        state, _ = ckpt.restore(start, state)
        rows = [r for r in read_jsonl(loop.metrics_path) if r["epoch"] <= start] if loop.metrics_path else []
    last_ckpt = str(ckpt.path(start)) if (ckpt is not None and start > 0) else "none"

    metrics_file = MetricsFile(loop.metrics_path) if loop.metrics_path is not None else None

    def record(row):
        rows.append(row)
        if metrics_file is not None:
            metrics_file.write(rows)

    def complete(row):
        if loop.on_row is not None:
            loop.on_row(dict(row))

    if loop.eval_initial and start == 0 and loop.eval_fn is not None and not loop.deferred_eval:
        record({"epoch": 0, **_plain(loop.eval_fn(state, 0)), "wall_s": 0.0})
        complete(rows[-1])

    t0 = time.perf_counter() - (rows[-1].get("wall_s", 0.0) if rows else 0.0)  # wall time continues on resume
    bar = tqdm(total=loop.n_epochs, initial=start, desc=loop.name, unit="epoch",
               disable=not loop.progress, dynamic_ncols=True)
    finished = (start, state)  # the last epoch whose row is recorded, and its state
    try:
        for epoch in range(start, loop.n_epochs):
            state, metrics = loop.epoch_fn(state, epoch)
            prior = metrics.pop("prior_eval", None)
            bad = _first_nonfinite({**metrics, **(prior or {})})
            if bad is not None:
                first, last = epoch * loop.steps_per_epoch + 1, (epoch + 1) * loop.steps_per_epoch
                raise TrainingDiverged(
                    f"{loop.name}: non-finite {bad} in epoch {epoch + 1} (update steps "
                    f"{first}-{last}); last checkpoint: {last_ckpt}"
                )
            if prior is not None:
                prior = _plain(prior)
                if rows and rows[-1]["epoch"] == epoch:
                    rows[-1].update(prior)
                else:
                    rows.append({"epoch": epoch, **prior, "wall_s": 0.0})
            before = rows[-1] if loop.deferred_eval and rows and rows[-1]["epoch"] == epoch else None
            done = epoch + 1
            row = {"epoch": done, **_plain(metrics)}
            due = done == loop.n_epochs or (done % loop.eval_every == 0 and not loop.deferred_eval)
            if loop.eval_fn is not None and due:
                row.update(_plain(loop.eval_fn(state, done)))
            row["wall_s"] = time.perf_counter() - t0
            record(row)
            if before is not None:  # its deferred evaluation is in now
                complete(before)
            if not loop.deferred_eval or done == loop.n_epochs:
                complete(row)
            finished = (done, state)
            if ckpt is not None and (done % loop.ckpt_every == 0 or done == loop.n_epochs):
                last_ckpt = str(ckpt.save(done, state, {"epoch": done}))
            bar.update(1)
            if loop.postfix is not None:
                bar.set_postfix(loop.postfix(rows), refresh=False)
    except KeyboardInterrupt:
        done, state = finished
        if ckpt is not None and done > 0:
            if ckpt.latest_step() != done:  # not saved yet (periodically, or before a resume)
                ckpt.save(done, state, {"epoch": done})
            last_ckpt = str(ckpt.path(done))
        raise Interrupted(f"{loop.name}: interrupted after {done} of {loop.n_epochs} epochs; last checkpoint: "
                          f"{last_ckpt}; run the same command again to resume") from None
    finally:
        bar.close()
    return state, rows
