"""The epoch loop: resume gives the same result as an uninterrupted run; NaN stops with a clear message."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from upq_jax.checkpoint import (
    PACKED_MAGIC,
    Checkpointer,
    MetricsFile,
    load_params,
    read_jsonl,
    save_params,
    write_atomic,
)
from upq_jax.training import runner


def _toy_loop(tmp_path, n_epochs, poison_at=None, interrupt_at=None, ckpt_every=1, background=False):
    def epoch_fn(state, e):
        if e == interrupt_at:
            raise KeyboardInterrupt
        k = jax.random.fold_in(jax.random.key(0), e)
        w = state["w"] + jax.random.normal(k, state["w"].shape)
        loss = float(jnp.sum(w**2)) if e != poison_at else float("nan")
        return {"w": w, "key": jax.random.split(state["key"])[0]}, {"loss": np.float32(loss)}

    return runner.EpochLoop(name="toy", n_epochs=n_epochs, steps_per_epoch=10, epoch_fn=epoch_fn,
                            eval_fn=lambda s, e: {"eval": float(s["w"].sum())}, eval_every=2,
                            checkpointer=Checkpointer(tmp_path / "ckpt", background=background),
                            ckpt_every=ckpt_every, metrics_path=tmp_path / "m.jsonl", progress=False)


def _init():
    return {"w": jnp.zeros(3), "key": jax.random.key(5)}


@pytest.mark.parametrize("background", [False, True], ids=["sync", "background"])
def test_resume_matches_uninterrupted(tmp_path, monkeypatch, background):
    clock = iter(range(10**6))  # a clock that advances 1 s per reading
    monkeypatch.setattr(runner.time, "perf_counter", lambda: float(next(clock)))
    full, rows_full = runner.run(_toy_loop(tmp_path / "a", 4), _init())
    runner.run(_toy_loop(tmp_path / "b", 2, background=background), _init())
    resumed, rows = runner.run(_toy_loop(tmp_path / "b", 4, background=background), _init(), resume=True)
    np.testing.assert_array_equal(full["w"], resumed["w"])
    np.testing.assert_array_equal(jax.random.key_data(full["key"]), jax.random.key_data(resumed["key"]))
    written = read_jsonl(tmp_path / "b" / "m.jsonl")
    assert [r["epoch"] for r in written] == [1, 2, 3, 4]
    walls = [r["wall_s"] for r in written]
    assert walls == sorted(walls), f"wall time must continue across the resume, got {walls}"
    assert [r["loss"] for r in rows] == pytest.approx([r["loss"] for r in rows_full])


def test_ctrl_c_checkpoints_the_last_finished_epoch_and_resume_matches(tmp_path):
    full, _ = runner.run(_toy_loop(tmp_path / "a", 5, ckpt_every=10), _init())
    msg = r"toy: interrupted after 3 of 5 epochs; last checkpoint: .*ckpt/3; run the same command again"
    with pytest.raises(runner.Interrupted, match=msg):
        runner.run(_toy_loop(tmp_path / "b", 5, interrupt_at=3, ckpt_every=10), _init())
    assert Checkpointer(tmp_path / "b" / "ckpt").latest_step() == 3
    resumed, rows = runner.run(_toy_loop(tmp_path / "b", 5, ckpt_every=10), _init(), resume=True)
    np.testing.assert_array_equal(full["w"], resumed["w"])
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4, 5]


@pytest.fixture
def python_sigint():
    """Python's own SIGINT handler during the test, whatever an earlier test or library in this
    process left installed (twice, in whole-suite runs from a cold compile cache, the SIGINT
    below raised no KeyboardInterrupt at all: the cause was not found)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.parametrize("background", [False, True], ids=["sync", "background"])
def test_ctrl_c_during_a_checkpoint_write_stops_at_that_whole_checkpoint(tmp_path, monkeypatch, python_sigint,
                                                                         background):
    """A real SIGINT delivered while epoch 2's checkpoint is being written: the write completes,
    the run stops with the one-line message naming it, and resuming matches an uninterrupted run."""
    full, _ = runner.run(_toy_loop(tmp_path / "a", 5), _init())
    real_save, steps = ocp.CheckpointManager.save, []

    def save_interrupted_at_2(self, step, *a, **k):
        steps.append(step)
        if steps == [1, 2]:
            os.kill(os.getpid(), signal.SIGINT)  # handled at the next bytecode: inside the write
        return real_save(self, step, *a, **k)

    monkeypatch.setattr(ocp.CheckpointManager, "save", save_interrupted_at_2)
    with pytest.raises(runner.Interrupted, match=r"interrupted after 2 of 5 epochs; last checkpoint: .*ckpt/2;"):
        runner.run(_toy_loop(tmp_path / "b", 5, background=background), _init())
    monkeypatch.setattr(ocp.CheckpointManager, "save", real_save)
    assert steps == [1, 2], f"the interrupted write must complete once, not be redone: {steps}"
    assert sorted(p.name for p in (tmp_path / "b" / "ckpt").iterdir()) == ["1", "2"]
    resumed, _ = runner.run(_toy_loop(tmp_path / "b", 5), _init(), resume=True)
    np.testing.assert_array_equal(full["w"], resumed["w"])


class _SlowBackgroundCheckpointer:
    """The runner's side of a background checkpointer: `save` returns at once and the step
    appears on disk 0.3 s later, unless `wait` is called first (then at once); like orbax's,
    `latest_step` counts a step being written."""

    def __init__(self, folder):
        self.folder, self.thread, self.latest = folder, None, None
        folder.mkdir(parents=True, exist_ok=True)

    def on_disk(self):
        return sorted(int(p.name) for p in self.folder.iterdir())

    def latest_step(self):
        return self.latest

    def path(self, step):
        return self.folder / str(step)

    def save(self, step, state, extra=None):
        self.wait()
        self.latest = step
        self.hurry = threading.Event()
        self.thread = threading.Thread(target=lambda: (self.hurry.wait(0.3), self.path(step).mkdir()))
        self.thread.start()
        return self.path(step)

    def wait(self):
        if self.thread is not None:
            self.hurry.set()
            self.thread.join()
            self.thread = None


@pytest.mark.parametrize("how", ["end", "ctrl-c", "nan"])
def test_a_background_checkpoint_is_on_disk_before_the_run_returns_or_raises(tmp_path, how):
    loop = _toy_loop(tmp_path, 3, ckpt_every=1, interrupt_at=2 if how == "ctrl-c" else None,
                     poison_at=2 if how == "nan" else None)
    loop = dataclasses.replace(loop, checkpointer=_SlowBackgroundCheckpointer(tmp_path / "slow"))
    try:
        runner.run(loop, _init())
    except (runner.Interrupted, runner.TrainingDiverged):
        assert how != "end"
    assert loop.checkpointer.on_disk() == ([1, 2, 3] if how == "end" else [1, 2])  # the last one whole


KILLED_MID_WRITE = """
import os, signal, sys
import jax.numpy as jnp
from upq_jax.checkpoint import Checkpointer
c = Checkpointer(sys.argv[1], background=True)
c.save(1, {"w": jnp.full((1000,), 1.0)})
c.wait()
c.save(2, {"w": jnp.full((1000,), 2.0), "big": jnp.ones((50_000_000,))})  # 200 MB, still being written
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_process_killed_during_a_background_write_resumes_from_the_checkpoint_before(tmp_path):
    folder = tmp_path / "ckpt"
    proc = subprocess.run([sys.executable, "-c", KILLED_MID_WRITE, str(folder)], capture_output=True)
    assert proc.returncode == -signal.SIGKILL
    like = {"w": jnp.zeros(1000), "big": jnp.zeros(50_000_000)}
    ckpt = Checkpointer(folder, background=True)
    assert ckpt.latest_step() == 1  # the half-written step is orbax's temporary folder, not a checkpoint
    ckpt.save(2, {"w": jnp.full(1000, 3.0), "big": jnp.zeros(50_000_000)})  # the resumed run writes it again
    ckpt.wait()
    assert Checkpointer(folder).latest_step() == 2
    np.testing.assert_array_equal(Checkpointer(folder).restore(2, like)[0]["w"], np.full(1000, 3.0))


def test_nan_stops_with_step_and_checkpoint(tmp_path):
    msg = r"non-finite loss in epoch 3 \(update steps 21-30\); last checkpoint: .*ckpt/2"
    with pytest.raises(runner.TrainingDiverged, match=msg):
        runner.run(_toy_loop(tmp_path, 5, poison_at=2), _init())


def test_the_stop_names_every_non_finite_metric():
    nan, inf = float("nan"), float("inf")
    assert runner._nonfinite({"a": 1.0, "b": np.float32(nan), "c": [1.0, inf], "n": 3}) == "b, c"
    many = {f"m{i}": nan for i in range(6)}
    assert runner._nonfinite(many) == "m0, m1, m2, m3 and 2 more"
    assert runner._nonfinite({"a": [1.0, 2.0], "steps": np.int32(5)}) is None


def test_params_file_round_trip_and_errors(tmp_path):
    params = {"a": {"k": np.arange(6, dtype=np.float32).reshape(2, 3)}, "b": np.float32(2.0)}
    save_params(tmp_path / "p.msgpack", params, {"x": 1})
    back, meta = load_params(tmp_path / "p.msgpack")
    np.testing.assert_array_equal(back["a"]["k"], params["a"]["k"])
    assert float(back["b"]) == 2.0 and meta == {"x": 1}
    with pytest.raises(FileNotFoundError, match="no such parameter file"):
        load_params(tmp_path / "missing.msgpack")
    write_atomic(tmp_path / "bad.msgpack", b"\x00garbage")
    with pytest.raises(ValueError, match="not a valid upq_jax parameter file"):
        load_params(tmp_path / "bad.msgpack")


def test_packed_params_read_back_bit_for_bit_and_smaller(tmp_path):
    """The shipped ensembles' form: byte planes, xz (checkpoint.save_params(packed=True))."""
    rng = np.random.default_rng(0)
    params = {"critic": {"w": (rng.normal(size=(4, 64, 256)) * 0.05).astype(np.float16),
                         "b": np.full((4, 256), -0.0, np.float16)},
              "log_alpha": np.array([-1.5, np.nan, 2.0**-24, -3.0], np.float32), "n": np.int32(7)}
    plain = save_params(tmp_path / "plain.msgpack", params, {"task": "t"})
    packed = save_params(tmp_path / "packed.msgpack", params, {"task": "t"}, packed=True)
    assert packed.read_bytes().startswith(PACKED_MAGIC) and not plain.read_bytes().startswith(PACKED_MAGIC)
    assert packed.stat().st_size < 0.92 * plain.stat().st_size  # interleaved bytes: xz alone gets about 0.94
    back, meta = load_params(packed)
    assert meta == {"task": "t"} and jax.tree.structure(back) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(back), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert (a.dtype, a.shape) == (b.dtype, b.shape) and a.tobytes() == b.tobytes()  # -0.0 and NaN too
    write_atomic(tmp_path / "cut.msgpack", packed.read_bytes()[:-40])
    with pytest.raises(ValueError, match="cut.msgpack: not a valid upq_jax parameter file"):
        load_params(tmp_path / "cut.msgpack")


def test_metrics_file_equals_a_full_rewrite_as_rows_grow_and_merge(tmp_path):
    f, rows = MetricsFile(tmp_path / "m.jsonl"), []
    for e in range(12):
        if rows:
            rows[-1].update({"return": [float(e), 2.5]})  # an evaluation merged into the row before
        rows.append({"epoch": e + 1, "loss": np.float32(e) / 3})
        f.write(rows)
        assert read_jsonl(tmp_path / "m.jsonl") == json.loads(json.dumps(rows, default=float))


# ------------------------------------------------- evaluations that run on behind the epochs


def _host_eval_loop(path, n_epochs, log, worker=None, ckpt_every=100, interrupt_at=None, on_row=None, every=2,
                    lag=2):
    """Pretraining's shape: the state after e epochs (e = every, 2 every, ...) is evaluated beside
    epoch e + 1 and later ones; with a `worker`, its evaluation is a Future that finishes only
    once epoch e + lag has started (or after 1 s, when the loop waits for it), else a dict at once."""
    started = []

    def evaluate(w, e):
        if worker is not None:
            deadline = time.monotonic() + 1.0
            while len(started) < e + lag + 1 and time.monotonic() < deadline:
                time.sleep(0.005)
        log.append(("evaluated", e))
        return {"return": [float(w.sum()), float(w.sum()) + 1.0]}

    def epoch_fn(state, e):
        started.append(e)
        if e == interrupt_at:
            raise KeyboardInterrupt
        log.append(("epoch", e))
        prior = None
        if e > 0 and e % every == 0:
            w = np.asarray(state["w"])
            prior = worker.submit(evaluate, w, e) if worker is not None else evaluate(w, e)
        w = state["w"] + jax.random.normal(jax.random.fold_in(jax.random.key(0), e), state["w"].shape)
        m = {"loss": np.float32(jnp.sum(w**2))}
        return {"w": w}, m if prior is None else {**m, "prior_eval": prior}

    return runner.EpochLoop(name="toy", n_epochs=n_epochs, steps_per_epoch=10, epoch_fn=epoch_fn,
                            eval_fn=lambda s, e: {"return": [float(s["w"].sum()), float(s["w"].sum()) + 1.0]},
                            eval_every=every, deferred_eval=True, checkpointer=Checkpointer(path / "ckpt"),
                            ckpt_every=ckpt_every, metrics_path=path / "m.jsonl", progress=False, on_row=on_row)


def _no_wall(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def test_a_running_evaluation_lets_the_next_epochs_train_and_lands_in_its_row(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    seen_sync, seen_async, log_sync, log_async = [], [], [], []
    runner.run(_host_eval_loop(tmp_path / "sync", 10, log_sync, on_row=seen_sync.append, every=4),
               {"w": jnp.zeros(3)})
    with ThreadPoolExecutor(1) as worker:  # the evaluation after 4 epochs lands 3 epochs later
        _, rows = runner.run(_host_eval_loop(tmp_path / "async", 10, log_async, worker, on_row=seen_async.append,
                                             every=4, lag=3), {"w": jnp.zeros(3)})
    assert log_async.index(("epoch", 6)) < log_async.index(("evaluated", 4))  # epochs went on meanwhile
    assert log_sync.index(("evaluated", 4)) < log_sync.index(("epoch", 5))
    written = read_jsonl(tmp_path / "async" / "m.jsonl")
    assert _no_wall(written) == _no_wall(read_jsonl(tmp_path / "sync" / "m.jsonl"))  # the same rows
    assert [r["epoch"] for r in written if "return" in r] == [4, 8, 10] and written == rows
    assert [r["epoch"] for r in seen_async] == list(range(1, 11)) and seen_async == written  # in order, complete
    log = []  # an evaluation slower than the gap to the next: the loop waits before taking that one in
    with ThreadPoolExecutor(1) as worker:
        runner.run(_host_eval_loop(tmp_path / "slow", 6, log, worker, every=2, lag=5), {"w": jnp.zeros(3)})
    assert log.index(("evaluated", 2)) < log.index(("epoch", 5))


def test_a_checkpoint_and_ctrl_c_wait_for_the_running_evaluation(tmp_path, monkeypatch):
    from concurrent.futures import ThreadPoolExecutor

    full, rows_full = runner.run(_host_eval_loop(tmp_path / "a", 7, []), {"w": jnp.zeros(3)})
    real_save, at_save = Checkpointer.save, {}

    def save(self, step, *a, **k):  # what the metrics file holds when each checkpoint is written
        at_save[step] = read_jsonl(tmp_path / "b" / "m.jsonl")
        return real_save(self, step, *a, **k)

    monkeypatch.setattr(Checkpointer, "save", save)
    with ThreadPoolExecutor(1) as worker, pytest.raises(runner.Interrupted, match="after 5 of 7 epochs"):
        # epoch index 2's evaluation is still running when the checkpoint after 3 epochs is written;
        # index 4's when Ctrl-C comes at index 5
        runner.run(_host_eval_loop(tmp_path / "b", 7, [], worker, ckpt_every=3, interrupt_at=5), {"w": jnp.zeros(3)})
    assert sorted(at_save) == [3, 5]
    assert "return" in at_save[3][1] and at_save[3][1]["epoch"] == 2  # in its row before the checkpoint
    assert "return" in at_save[5][3] and at_save[5][3]["epoch"] == 4
    with ThreadPoolExecutor(1) as worker:
        resumed, _ = runner.run(_host_eval_loop(tmp_path / "b", 7, [], worker, ckpt_every=3), {"w": jnp.zeros(3)},
                                resume=True)
    np.testing.assert_array_equal(full["w"], resumed["w"])
    assert _no_wall(read_jsonl(tmp_path / "b" / "m.jsonl")) == _no_wall(rows_full)


def test_a_non_finite_running_evaluation_names_its_epoch(tmp_path):
    from concurrent.futures import Future

    def epoch_fn(state, e):
        prior = Future()
        prior.set_result({"return": float("nan") if e == 2 else 1.0})
        return state + 1, {"loss": np.float32(e), "prior_eval": prior}

    loop = runner.EpochLoop(name="toy", n_epochs=4, steps_per_epoch=1, epoch_fn=epoch_fn, deferred_eval=True,
                            eval_fn=lambda s, e: {"return": 1.0}, metrics_path=tmp_path / "m.jsonl", progress=False)
    with pytest.raises(runner.TrainingDiverged, match="non-finite return in the evaluation after epoch 2"):
        runner.run(loop, jnp.zeros(()))


def test_metrics_file_rewrites_an_older_row_from_since(tmp_path):
    f = MetricsFile(tmp_path / "m.jsonl", tail=2)
    rows = [{"epoch": e} for e in range(8)]
    f.write(rows)
    rows[2]["return"] = 5.0  # older than the tail: written only when named
    f.write(rows)
    assert "return" not in read_jsonl(tmp_path / "m.jsonl")[2]
    f.write(rows, since=2)
    assert read_jsonl(tmp_path / "m.jsonl") == rows


def test_a_check_message_stops_the_run_like_a_non_finite_metric(tmp_path):
    loop = _toy_loop(tmp_path, 5)
    loop.check = lambda m: (f"loss {float(m['loss']):.3g} past 1e-9", "do this") if m["loss"] > 1e-9 else None
    with pytest.raises(runner.TrainingDiverged, match=r"^toy: loss \S+ past 1e-9 in epoch 1 \(update steps 1-10\); "
                                                      r"last checkpoint: none; do this$"):
        runner.run(loop, _init())
    loop = _toy_loop(tmp_path / "b", 4)
    seen = []
    loop.check = lambda m: seen.append(float(m["loss"])) or ((f"loss {seen[-1]:.3g}", "") if len(seen) == 3 else None)
    with pytest.raises(runner.TrainingDiverged, match=r"loss \S+ in epoch 3 \(update steps 21-30\); .*ckpt/2$") as e:
        runner.run(loop, _init())
    assert runner.STOPPED_IN_EPOCH.search(f"error: {e.value}").group(1) == "3"  # as cql_settings.py reads it
    rows = read_jsonl(tmp_path / "b" / "m.jsonl")
    assert len(seen) == 3 and [r["epoch"] for r in rows] == [1, 2, 3]  # the stopping epoch's metrics are kept
    assert rows[-1]["stopped"] == f"loss {seen[-1]:.3g}" and rows[-1]["loss"] == pytest.approx(seen[-1])
    assert all("stopped" not in r for r in rows[:-1])
    _, resumed = runner.run(dataclasses.replace(loop, check=None), _init(), resume=True)
    assert [r["epoch"] for r in resumed] == [1, 2, 3, 4] and all("stopped" not in r for r in resumed)
