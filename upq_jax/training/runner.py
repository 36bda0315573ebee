"""The host-side epoch loop shared by pretraining and fine-tuning.

Each epoch is one call of a jitted function (inside: one `lax.scan`); between epochs this loop
checks for non-finite (or, with `EpochLoop.check`, diverging) metrics, evaluates, appends a
metrics row (JSON lines, rewritten atomically), checkpoints, and shows progress with an ETA.
Ctrl-C checkpoints the last finished epoch and stops (`Interrupted`). Resuming restores the
latest checkpoint and continues; per-epoch keys are derived from the epoch index, so a resumed
run ends with the same parameters as an uninterrupted one.

An epoch may also evaluate the state it starts from (fine-tuning plays those episodes during
its collection): it returns them under ``metrics["prior_eval"]``, and they are merged into
the previous epoch's row (epoch 0: a row of its own). The last state is evaluated by `eval_fn`.
``prior_eval`` may also be a `concurrent.futures.Future` of that dict (an evaluation running on
a host thread while the next epochs train): it is merged whenever it is done, at the latest
before the next such evaluation is taken in, before each checkpoint, at the end and on Ctrl-C,
so a checkpoint never leaves a row without its evaluation. Rows reach `on_row` in epoch order.
"""

from __future__ import annotations

import dataclasses
import re
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from upq_jax.checkpoint import Checkpointer, MetricsFile, read_jsonl


class TrainingDiverged(RuntimeError):
    """A loss or metric became NaN/inf; the message names the step and the last checkpoint."""


STOPPED_IN_EPOCH = re.compile(r" in epoch (\d+) \(update steps \d+-\d+\)")
"""the epoch a `TrainingDiverged` message of `run` names (group 1), e.g. in a stopped run's output"""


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
    check: Callable[[dict[str, Any]], tuple[str, str] | None] | None = None
    """an epoch's (finite) metrics -> None, or (what diverges, what to do about it), which stops
    the run as a non-finite metric does: "<name>: <what> in epoch .. (update steps ..); last
    checkpoint: ..; <what to do>"; that epoch's metrics are the metrics file's last row, with
    "stopped": <what> (and not passed to `on_row`)"""
    progress: bool = True
    on_row: Callable[[dict[str, Any]], None] | None = None
    """called once with each row when it is complete and written: at once, or with deferred
    evaluations once the next epoch has merged its evaluation into it (the last row at the end);
    a resumed run passes the rows from its checkpoint on"""


def _nonfinite(metrics: dict[str, Any], most: int = 4) -> str | None:
    """The names of the metrics with a non-finite value ("a, b, c, d and 3 more"), None if none:
    all of them, so that a critic gone non-finite (every loss with it) reads apart from one bad term."""
    bad = [k for k, v in metrics.items()
           if (arr := np.asarray(v)).dtype.kind == "f" and not np.all(np.isfinite(arr))]
    if not bad:
        return None
    return ", ".join(bad[:most]) + (f" and {len(bad) - most} more" if len(bad) > most else "")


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
    pending: dict[int, Future] = {}  # epoch -> the evaluation of the state after it, still running
    placeholders: set[int] = set()  # epochs whose row holds nothing but that evaluation, yet to come
    # rows already passed to on_row: a resumed deferred run passes its checkpoint's row again
    completed = len(rows) - (1 if loop.deferred_eval and rows and rows[-1]["epoch"] == start else 0)

    dirty: int | None = None  # the first row an evaluation changed since the last write

    def write():
        nonlocal dirty
        if metrics_file is not None:
            metrics_file.write(rows, since=dirty)
        dirty = None

    def complete_up_to(last_epoch):
        """Pass on the rows, in order, up to `last_epoch` and the first still awaiting an evaluation."""
        nonlocal completed
        while completed < len(rows) and rows[completed]["epoch"] <= last_epoch \
                and rows[completed]["epoch"] not in pending:
            if loop.on_row is not None:
                loop.on_row(dict(rows[completed]))
            completed += 1

    def merge(epoch, prior):
        nonlocal dirty
        bad = _nonfinite(prior)
        if bad is not None:
            raise TrainingDiverged(f"{loop.name}: non-finite {bad} in the evaluation after epoch {epoch}; "
                                   f"last checkpoint: {last_ckpt}")
        at = next((i for i in range(len(rows) - 1, -1, -1) if rows[i]["epoch"] == epoch), None)
        if at is None:  # epoch 0's evaluation: a row of its own
            rows.append({"epoch": epoch, **_plain(prior), "wall_s": 0.0})
            return
        dirty = at if dirty is None else min(dirty, at)
        if epoch in placeholders:  # that row of its own, held while its evaluation ran
            placeholders.discard(epoch)
            rows[at] = {"epoch": epoch, **_plain(prior), "wall_s": 0.0}
        else:
            rows[at].update(_plain(prior))

    def settle(block):
        """Merge the running evaluations that are done (all of them if `block`); the next
        `write` writes them."""
        for epoch in sorted(pending):
            if block or pending[epoch].done():
                merge(epoch, pending.pop(epoch).result())

    if loop.eval_initial and start == 0 and loop.eval_fn is not None and not loop.deferred_eval:
        rows.append({"epoch": 0, **_plain(loop.eval_fn(state, 0)), "wall_s": 0.0})
        write()
        complete_up_to(0)

    t0 = time.perf_counter() - (rows[-1].get("wall_s", 0.0) if rows else 0.0)  # wall time continues on resume
    bar = tqdm(total=loop.n_epochs, initial=start, desc=loop.name, unit="epoch",
               disable=not loop.progress, dynamic_ncols=True)
    finished = (start, state)  # the last epoch whose row is recorded, and its state
    try:
        for epoch in range(start, loop.n_epochs):
            state, metrics = loop.epoch_fn(state, epoch)
            prior = metrics.pop("prior_eval", None)
            nonfinite = _nonfinite(metrics if isinstance(prior, Future) else {**metrics, **(prior or {})})
            if nonfinite is not None:
                bad = (f"non-finite {nonfinite}", "")
            else:
                bad = loop.check(metrics) if loop.check is not None else None
            if bad is not None:
                if nonfinite is None:  # the metrics that stop the run: its last row (a resume drops it)
                    rows.append({"epoch": epoch + 1, **_plain(metrics), "stopped": bad[0],
                                 "wall_s": time.perf_counter() - t0})
                    write()
                first, last = epoch * loop.steps_per_epoch + 1, (epoch + 1) * loop.steps_per_epoch
                raise TrainingDiverged(
                    f"{loop.name}: {bad[0]} in epoch {epoch + 1} (update steps "
                    f"{first}-{last}); last checkpoint: {last_ckpt}" + (f"; {bad[1]}" if bad[1] else "")
                )
            if isinstance(prior, Future):
                settle(block=True)  # at most one evaluation runs behind the epochs
                if not (rows and rows[-1]["epoch"] == epoch):
                    rows.append({"epoch": epoch, "wall_s": 0.0})
                    placeholders.add(epoch)
                pending[epoch] = prior
            elif prior is not None:
                merge(epoch, prior)
            done = epoch + 1
            row = {"epoch": done, **_plain(metrics)}
            due = done == loop.n_epochs or (done % loop.eval_every == 0 and not loop.deferred_eval)
            if loop.eval_fn is not None and due:
                row.update(_plain(loop.eval_fn(state, done)))
            row["wall_s"] = time.perf_counter() - t0
            rows.append(row)
            save = ckpt is not None and (done % loop.ckpt_every == 0 or done == loop.n_epochs)
            settle(block=save or done == loop.n_epochs)
            write()
            # with deferred evaluations, a row is complete once the next epoch has brought its own
            complete_up_to(done if not loop.deferred_eval or done == loop.n_epochs else epoch)
            finished = (done, state)
            if save:
                last_ckpt = str(ckpt.save(done, state, {"epoch": done}))
            bar.update(1)
            if loop.postfix is not None:
                bar.set_postfix(loop.postfix(rows), refresh=False)
    except KeyboardInterrupt:
        done, state = finished
        settle(block=True)  # the rows up to the checkpoint below get their evaluations
        write()
        if ckpt is not None and done > 0:
            if ckpt.latest_step() != done:  # not saved yet (periodically, or before a resume)
                ckpt.save(done, state, {"epoch": done})
            last_ckpt = str(ckpt.path(done))
        raise Interrupted(f"{loop.name}: interrupted after {done} of {loop.n_epochs} epochs; last checkpoint: "
                          f"{last_ckpt}; run the same command again to resume") from None
    finally:
        if ckpt is not None:
            ckpt.wait()  # a checkpoint written in the background is whole before run() returns or raises
        bar.close()
    return state, rows
