"""The epoch loop: resume gives the same result as an uninterrupted run; NaN stops with a clear message."""

import json
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from upq_jax.checkpoint import Checkpointer, MetricsFile, load_params, read_jsonl, save_params, write_atomic
from upq_jax.training import runner


def _toy_loop(tmp_path, n_epochs, poison_at=None, interrupt_at=None, ckpt_every=1):
    def epoch_fn(state, e):
        if e == interrupt_at:
            raise KeyboardInterrupt
        k = jax.random.fold_in(jax.random.key(0), e)
        w = state["w"] + jax.random.normal(k, state["w"].shape)
        loss = float(jnp.sum(w**2)) if e != poison_at else float("nan")
        return {"w": w, "key": jax.random.split(state["key"])[0]}, {"loss": np.float32(loss)}

    return runner.EpochLoop(name="toy", n_epochs=n_epochs, steps_per_epoch=10, epoch_fn=epoch_fn,
                            eval_fn=lambda s, e: {"eval": float(s["w"].sum())}, eval_every=2,
                            checkpointer=Checkpointer(tmp_path / "ckpt"), ckpt_every=ckpt_every,
                            metrics_path=tmp_path / "m.jsonl", progress=False)


def _init():
    return {"w": jnp.zeros(3), "key": jax.random.key(5)}


def test_resume_matches_uninterrupted(tmp_path, monkeypatch):
    clock = iter(range(10**6))  # a clock that advances 1 s per reading
    monkeypatch.setattr(runner.time, "perf_counter", lambda: float(next(clock)))
    full, rows_full = runner.run(_toy_loop(tmp_path / "a", 4), _init())
    runner.run(_toy_loop(tmp_path / "b", 2), _init())
    resumed, rows = runner.run(_toy_loop(tmp_path / "b", 4), _init(), resume=True)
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


def test_ctrl_c_during_a_checkpoint_write_stops_at_that_whole_checkpoint(tmp_path, monkeypatch, python_sigint):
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
        runner.run(_toy_loop(tmp_path / "b", 5), _init())
    monkeypatch.setattr(ocp.CheckpointManager, "save", real_save)
    assert steps == [1, 2], f"the interrupted write must complete once, not be redone: {steps}"
    assert sorted(p.name for p in (tmp_path / "b" / "ckpt").iterdir()) == ["1", "2"]
    resumed, _ = runner.run(_toy_loop(tmp_path / "b", 5), _init(), resume=True)
    np.testing.assert_array_equal(full["w"], resumed["w"])


def test_nan_stops_with_step_and_checkpoint(tmp_path):
    msg = r"non-finite loss in epoch 3 \(update steps 21-30\); last checkpoint: .*ckpt/2"
    with pytest.raises(runner.TrainingDiverged, match=msg):
        runner.run(_toy_loop(tmp_path, 5, poison_at=2), _init())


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


def test_metrics_file_equals_a_full_rewrite_as_rows_grow_and_merge(tmp_path):
    f, rows = MetricsFile(tmp_path / "m.jsonl"), []
    for e in range(12):
        if rows:
            rows[-1].update({"return": [float(e), 2.5]})  # an evaluation merged into the row before
        rows.append({"epoch": e + 1, "loss": np.float32(e) / 3})
        f.write(rows)
        assert read_jsonl(tmp_path / "m.jsonl") == json.loads(json.dumps(rows, default=float))
