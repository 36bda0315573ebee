"""Tracking: the runner hands each metrics row to `on_row` once, complete; the tidy table (one
row per stage, epoch and run; epoch k's evaluation in epoch k's row); and the pipeline's
csv / TensorBoard / W&B (offline) loggers, read back from what they wrote."""

import glob
import json
import struct

import jax.numpy as jnp
import numpy as np
import pytest
from cli_runs import interrupt_then_resume, write_random_hopper

from upq_jax import cli, tracking
from upq_jax.checkpoint import Checkpointer, read_jsonl
from upq_jax.training import pretrain, runner

# ----------------------------------------------------------------------------- runner.on_row


def _deferred_loop(path, n_epochs, seen, interrupt_at=None):
    """Fine-tuning's shape: epoch e's metrics carry the evaluation of the state after e epochs
    ("prior_eval"), the last state is evaluated by eval_fn; 2 runs."""
    def epoch_fn(state, e):
        if e == interrupt_at:
            raise KeyboardInterrupt
        w = state["w"] + 1.0
        return {"w": w}, {"loss": np.array([e, 10 + e], np.float32),
                          "prior_eval": {"return": np.asarray(state["w"][:2]) * 100}}

    return runner.EpochLoop(name="toy", n_epochs=n_epochs, steps_per_epoch=1, epoch_fn=epoch_fn,
                            eval_fn=lambda s, e: {"return": (np.asarray(s["w"][:2]) * 100).tolist()},
                            eval_initial=True, deferred_eval=True, checkpointer=Checkpointer(path / "ckpt"),
                            ckpt_every=2, metrics_path=path / "m.jsonl", progress=False, on_row=seen.append)


def test_on_row_gets_each_row_once_when_complete(tmp_path):
    seen = []
    runner.run(_deferred_loop(tmp_path / "a", 4, seen), {"w": jnp.zeros(3)})
    written = read_jsonl(tmp_path / "a" / "m.jsonl")
    assert [r["epoch"] for r in seen] == [0, 1, 2, 3, 4]
    assert seen == written  # complete: each row as it is in the file, its evaluation in
    assert [r["return"][0] for r in seen] == [0, 100, 200, 300, 400]

    # interrupted in epoch 3 (index 2), resumed from the checkpoint after epoch 2: rows 2.. come again
    seen_b = []
    with pytest.raises(runner.Interrupted):
        runner.run(_deferred_loop(tmp_path / "b", 4, seen_b, interrupt_at=2), {"w": jnp.zeros(3)})
    assert [r["epoch"] for r in seen_b] == [0, 1]  # row 2 waits for its evaluation
    more = []
    runner.run(_deferred_loop(tmp_path / "b", 4, more), {"w": jnp.zeros(3)}, resume=True)
    assert [r["epoch"] for r in more] == [2, 3, 4]
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in seen_b + more] == \
        [{k: v for k, v in r.items() if k != "wall_s"} for r in seen]


def test_on_row_without_deferred_evaluations(tmp_path):
    seen = []
    loop = runner.EpochLoop(name="toy", n_epochs=3, steps_per_epoch=1,
                            epoch_fn=lambda s, e: (s + 1, {"loss": np.float32(e)}),
                            eval_fn=lambda s, e: {"return": float(s)}, eval_every=2, eval_initial=True,
                            metrics_path=tmp_path / "m.jsonl", progress=False, on_row=seen.append)
    runner.run(loop, jnp.zeros(()))
    assert [r["epoch"] for r in seen] == [0, 1, 2, 3] and seen == read_jsonl(tmp_path / "m.jsonl")
    assert [r.get("return") for r in seen] == [0.0, None, 2.0, 3.0]


# ----------------------------------------------------------------------------- the tidy table


def test_tidy_rows_split_per_run_values_and_repeat_stage_wide_ones():
    runs = tracking.sweep_runs([{"beta": 0.01, "seed": 0}, {"beta": 0.0, "seed": 0}, {"beta": 0.01, "seed": 1}])
    assert [r["method"] for r in runs] == ["UPQ b=0.01", "Off2OnRL", "UPQ b=0.01"]
    first = tracking.tidy_rows("finetune", "hopper-medium", runs,
                               {"epoch": 0, "return": [1.0, 2.0, 3.0], "eval_env_steps": [0, 0, 0], "wall_s": 0.0})
    assert [(r["run"], r["seed"], r["beta"], r["env_steps"], r["return"]) for r in first] == \
        [(0, 0, 0.01, 0, 1.0), (1, 0, 0.0, 0, 2.0), (2, 1, 0.01, 0, 3.0)]
    row = {"epoch": 3, "critic_loss": [0.5, 0.6, 0.7], "env_steps": [3000] * 3, "train_return": [None, 4.0, 5.0],
           "matrix": [[1, 2]], "wall_s": 9.5}
    tidy = tracking.tidy_rows("finetune", "hopper-medium", runs, row)
    assert [r["critic_loss"] for r in tidy] == [0.5, 0.6, 0.7] and tidy[0]["train_return"] is None
    assert all(r["wall_s"] == 9.5 and r["env_steps"] == 3000 and "matrix" not in r for r in tidy)
    agents = tracking.tidy_rows("pretrain", "hopper-medium", tracking.agent_runs(2),
                                {"epoch": 2, "return_agents": [10.0, 20.0], "return_ensemble": 15.0})
    assert [(r["method"], r["beta"], r["seed"], r["env_steps"], r["return_agents"], r["return_ensemble"])
            for r in agents] == [("CQL", None, 0, 0, 10.0, 15.0), ("CQL", None, 1, 0, 20.0, 15.0)]
    assert [tracking.run_label(r) for r in runs + tracking.agent_runs(1)] == \
        ["upq-b0.01-seed0", "off2onrl-seed0", "upq-b0.01-seed1", "cql-agent0"]


def test_write_tidy_of_a_folder_reads_back(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"task": "hopper-medium", "preset": "test"}))
    (tmp_path / "pretrain").mkdir()
    (tmp_path / "pretrain" / "metrics.jsonl").write_text(
        json.dumps({"epoch": 1, "critic_loss": [1.5, 2.5], "return_ensemble": 7.0, "wall_s": 1.0}) + "\n")
    (tmp_path / "finetune").mkdir()
    (tmp_path / "finetune" / "stage.json").write_text(json.dumps({"runs": [{"beta": 0.1, "seed": 0},
                                                                          {"beta": 0.0, "seed": 0}]}))
    (tmp_path / "finetune" / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [
        {"epoch": 0, "return": [3.0, 4.0], "eval_env_steps": [0, 0], "wall_s": 0.0},
        {"epoch": 1, "critic_loss": [0.25, 0.5], "env_steps": [50, 50], "return": [5.0, 6.0], "wall_s": 2.0}]))
    written = tracking.write_tidy(tmp_path)
    assert written[0] == tmp_path / "metrics.csv" and len(written) == 1 + (tracking.parquet_engine() is not None)
    rows = tracking.read_tidy(tmp_path)
    assert list(rows[0])[:8] == list(tracking.LEAD) and list(rows[0])[-1] == "wall_s"
    assert [(r["stage"], r["epoch"], r["run"]) for r in rows] == \
        [("pretrain", 1, 0), ("pretrain", 1, 1), ("finetune", 0, 0), ("finetune", 0, 1),
         ("finetune", 1, 0), ("finetune", 1, 1)]
    assert rows[1] == {**rows[1], "method": "CQL", "beta": None, "seed": 1, "critic_loss": 2.5, "return": None}
    assert [r["return"] for r in rows[2:]] == [3.0, 4.0, 5.0, 6.0]
    assert [r["method"] for r in rows[4:]] == ["UPQ b=0.1", "Off2OnRL"] and rows[5]["env_steps"] == 50
    pd = pytest.importorskip("pandas")
    frame = pd.read_csv(tmp_path / "metrics.csv")
    assert frame.groupby(["stage", "epoch", "run"]).size().max() == 1 and frame["return"].notna().sum() == 4


def test_metrics_parquet_holds_the_csvs_table(tmp_path):
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pyarrow")  # in the lock: the dev extra's parquet
    rows = [{"stage": "finetune", "epoch": 0, "run": 0, "method": "UPQ b=0.1", "beta": 0.1, "return": 3.5,
             "wall_s": 0.0},
            {"stage": "finetune", "epoch": 1, "run": 0, "method": "UPQ b=0.1", "beta": 0.1, "critic_loss": 0.25,
             "return": None, "wall_s": 2.0},
            {"stage": "pretrain", "epoch": 1, "run": 1, "method": "CQL", "beta": None, "critic_loss": 1.5,
             "wall_s": 1.0}]
    assert tracking.parquet_engine() == "pyarrow"
    assert tracking.write_tidy(tmp_path, rows) == [tmp_path / "metrics.csv", tmp_path / "metrics.parquet"]
    parquet, csv_frame = pd.read_parquet(tmp_path / "metrics.parquet"), pd.read_csv(tmp_path / "metrics.csv")
    assert list(parquet.columns) == list(csv_frame.columns) == tracking.columns(rows)
    pd.testing.assert_frame_equal(parquet, csv_frame, check_dtype=False)
    assert parquet["return"].isna().tolist() == [False, True, True] and parquet.loc[1, "critic_loss"] == 0.25
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically: no temporary file left
    assert tracking.write_tidy(tmp_path, rows, parquet=False) == [tmp_path / "metrics.csv"]


def test_the_csv_logger_appends_and_survives_a_resume(tmp_path, monkeypatch):
    """The csv logger's file, through an interrupted and resumed stage, is the table of the
    folder's metrics.jsonl; epochs whose columns are known are appended, not rewritten."""
    out = tmp_path / "res"
    (out / "finetune").mkdir(parents=True)
    (out / "config.json").write_text(json.dumps({"task": "hopper-medium", "preset": "test"}))
    grid = [{"beta": 0.01, "seed": 0}, {"beta": 0.0, "seed": 0}]
    (out / "finetune" / "stage.json").write_text(json.dumps({"runs": grid}))
    rewrites = []
    real = tracking.write_tidy
    monkeypatch.setattr(tracking, "write_tidy", lambda *a, **k: rewrites.append(k) or real(*a, **k))

    def stage(n_epochs, interrupt_at=None, resume=False):
        tracker = tracking.open_tracker(("csv",), out, "finetune", "hopper-medium", "test", tracking.sweep_runs(grid))
        loop = _deferred_loop(tmp_path / "loop", n_epochs, [], interrupt_at)
        loop.metrics_path, loop.on_row = out / "finetune" / "metrics.jsonl", tracker.on_row
        with tracker:
            runner.run(loop, {"w": jnp.zeros(3)}, resume=resume)

    with pytest.raises(runner.Interrupted):
        stage(6, interrupt_at=4)
    assert [r["epoch"] for r in tracking.read_tidy(out)] == [0, 0, 1, 1, 2, 2, 3, 3]
    # epoch 0 (the evaluation alone) and epoch 1 (training metrics too) bring new columns; 2, 3 are appended
    assert rewrites == [{"parquet": False}, {"parquet": False}, {}]
    rewrites.clear()
    stage(6, resume=True)  # from the checkpoint after epoch 4
    assert rewrites == [{"parquet": False}, {}]  # resumed (its first epoch), then the end; 5 and 6 appended
    got = tracking.read_tidy(out)
    assert [(r["epoch"], r["run"]) for r in got] == [(e, i) for e in range(7) for i in range(2)]
    assert got == tracking.read_tidy(tracking.write_tidy(tmp_path / "res")[0])  # = the table of metrics.jsonl
    assert [r["return"] for r in got if r["run"] == 1] == [100 * e for e in range(7)]


def test_log_kinds_and_missing_packages(monkeypatch):
    from upq_jax import config as C

    assert C.log_kinds(("csv",)) == ("csv",) and C.log_kinds(("csv", "none")) == ()
    assert C.log_kinds(("csv", "wandb", "wandb")) == ("csv", "wandb")
    with pytest.raises(ValueError, match="--log none cannot be combined with wandb"):
        C.log_kinds(("csv", "none", "wandb"))
    with pytest.raises(ValueError, match="'mlflow' is not a logger"):
        C.log_kinds(("mlflow",))
    assert tracking.open_tracker(("csv", "none"), "unused", "finetune", "hopper-medium", "test", []).loggers == []
    real = tracking.importlib.util.find_spec
    monkeypatch.setattr(tracking.importlib.util, "find_spec", lambda n: None if n == "wandb" else real(n))
    with pytest.raises(ImportError, match=r'--log wandb needs wandb: pip install "upq_jax\[wandb\]" \(from a '
                                          r'checkout: pip install -e "\.\[wandb\]"\)'):
        tracking.check_loggers(("csv", "wandb"))
    tracking.check_loggers(("csv", "tensorboard"))


# ----------------------------------------------------------------------------- the pipeline's loggers


def wandb_records(path):
    """The records of a W&B transaction log (.wandb: LevelDB-log framing of Record protos)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data, records, pos, buf = open(path, "rb").read(), [], 7, b""
    assert data[:4] == b":W&B"
    while pos + 7 <= len(data):
        if 32768 - pos % 32768 < 7:  # a block's tail too short for a header is padding
            pos += 32768 - pos % 32768
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        buf, pos = buf + data[pos + 7:pos + 7 + length], pos + 7 + length
        if kind in (1, 4) and buf:  # a FULL record, or the LAST part of one
            records.append(pb.Record.FromString(buf))
            buf = b""
    return records


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """preset test through the CLI with --log tensorboard --log wandb (offline) on a tiny random hopper file."""
    pytest.importorskip("tensorboardX")
    pytest.importorskip("wandb")
    tmp = tmp_path_factory.mktemp("logged")
    write_random_hopper(tmp / "hopper_medium-v2.hdf5", timeouts_every=None)
    mp = pytest.MonkeyPatch()
    mp.setenv("WANDB_MODE", "offline")
    mp.setenv("WANDB_DIR", str(tmp / "wandb_home"))
    mp.setenv("WANDB_CONFIG_DIR", str(tmp / "wandb_home"))
    mp.setenv("WANDB_CACHE_DIR", str(tmp / "wandb_home"))
    out = tmp / "res"
    try:
        rc = cli.main(["run", "--task", "hopper-medium", "--preset", "test", "--out", str(out), "--no-progress",
                       "--data.dataset", str(tmp / "hopper_medium-v2.hdf5"), "--log", "tensorboard", "--log", "wandb",
                       "--wandb.project", "upq-test"])
    finally:
        mp.undo()
    assert rc == 0
    return out


@pytest.mark.slow  # the `logged` run: preset test end to end through the CLI
def test_tidy_csv_of_a_run(logged):
    rows = tracking.read_tidy(logged / "metrics.csv")
    keys = [(r["stage"], r["epoch"], r["run"]) for r in rows]
    assert len(keys) == len(set(keys))
    fine = [r for r in rows if r["stage"] == "finetune"]
    assert sorted({r["epoch"] for r in fine}) == [0, 1, 2] and {r["method"] for r in fine} == {"UPQ b=0.01", "Off2OnRL"}
    assert {(r["beta"], r["seed"]) for r in fine} == {(0.01, 0), (0.0, 0)}
    jsonl = read_jsonl(logged / "finetune" / "metrics.jsonl")
    for r in fine:  # epoch k's row holds the evaluation of the policy after k epochs
        src = next(x for x in jsonl if x["epoch"] == r["epoch"])
        assert r["return"] == src["return"][r["run"]] and r["env_steps"] == src["eval_env_steps"][r["run"]]
    pre = [r for r in rows if r["stage"] == "pretrain"]
    assert {(r["method"], r["seed"]) for r in pre} == {("CQL", 0), ("CQL", 1)} and {r["epoch"] for r in pre} == {1, 2}
    assert all(r["return_agents"] is not None for r in pre if r["epoch"] == 2)


@pytest.mark.slow
def test_tensorboard_event_files_read_back(logged):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    rows = tracking.read_tidy(logged / "metrics.csv")
    for stage, run_label, method, beta, seed, metric in [
            ("finetune", "upq-b0.01-seed0", "UPQ b=0.01", 0.01, 0, "return"),
            ("finetune", "off2onrl-seed0", "Off2OnRL", 0.0, 0, "return"),
            ("pretrain", "cql-agent1", "CQL", None, 1, "critic_loss")]:
        acc = EventAccumulator(str(logged / "tensorboard" / stage / run_label))
        acc.Reload()
        want = [r for r in rows if r["stage"] == stage and r["method"] == method and r["seed"] == seed
                and r[metric] is not None]
        got = acc.Scalars(metric)
        assert [e.step for e in got] == [tracking.log_step(r) for r in want]
        np.testing.assert_allclose([e.value for e in got], [r[metric] for r in want], rtol=1e-6)
        hp = {}
        for c in acc.PluginTagToContent("hparams").values():
            hp.update(plugin_data_pb2.HParamsPluginData.FromString(c).session_start_info.hparams)
        assert hp["method"].string_value == method and hp["seed"].number_value == seed
        assert hp["task"].string_value == "hopper-medium" and ("beta" in hp) == (beta is not None)
        if beta is not None:
            assert hp["beta"].number_value == pytest.approx(beta)


@pytest.mark.slow
def test_wandb_offline_runs_read_back(logged):
    rows = tracking.read_tidy(logged / "metrics.csv")
    files = glob.glob(str(logged / "wandb" / "offline-run-*" / "run-*.wandb"))
    assert len(files) == 4  # 2 pretraining agents + 2 fine-tuning runs
    seen = {}
    for f in files:
        records = wandb_records(f)
        (run,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
        config = {i.key: json.loads(i.value_json) for i in run.config.update}
        history = [{"step": r.history.step.num, **{i.key or "/".join(i.nested_key): json.loads(i.value_json)
                                                     for i in r.history.item}}
                   for r in records if r.WhichOneof("record_type") == "history"]
        assert run.project == "upq-test" and run.run_group == "hopper-medium/test" and run.job_type == config["stage"]
        seen[(config["stage"], config["seed"], config["beta"])] = (config, history)
    assert set(seen) == {("pretrain", 0, None), ("pretrain", 1, None), ("finetune", 0, 0.01), ("finetune", 0, 0.0)}
    config, history = seen[("finetune", 0, 0.01)]
    assert config["method"] == "UPQ b=0.01" and config["task"] == "hopper-medium" and config["epochs"] == 2
    want = [r for r in rows if r["stage"] == "finetune" and r["beta"] == 0.01]
    assert [h["step"] for h in history] == [r["env_steps"] for r in want]
    np.testing.assert_allclose([h["return"] for h in history], [r["return"] for r in want], rtol=1e-6)
    ids = json.loads((logged / "finetune" / "wandb.json").read_text())["ids"]
    assert len(ids) == 2 and all(any(i in f for f in files) for i in ids)


@pytest.mark.slow  # two pretraining processes through the CLI
def test_a_resumed_stage_continues_its_wandb_runs(tmp_path, monkeypatch, capsys):
    """Interrupted (ctrl-c in epoch 3) and run again: each W&B run is continued under its id, and
    the two processes' offline histories of it hold every epoch once, in order."""
    pytest.importorskip("wandb")
    for var in ("WANDB_DIR", "WANDB_CONFIG_DIR", "WANDB_CACHE_DIR"):
        monkeypatch.setenv(var, str(tmp_path / "wandb_home"))
    monkeypatch.setenv("WANDB_MODE", "offline")
    out = tmp_path / "res"
    args = ["pretrain", "--task", "hopper-medium", "--preset", "test", "--no-progress", "--pretrain.epochs", "3",
            "--data.dataset", str(write_random_hopper(tmp_path / "hopper_medium-v2.hdf5")), "--log", "wandb",
            "--out", str(out)]
    assert interrupt_then_resume(pretrain, args, monkeypatch, capsys, "ctrl-c")[0] == 0
    ids = json.loads((out / "pretrain" / "wandb.json").read_text())["ids"]
    steps, opened = {i: [] for i in ids}, {i: 0 for i in ids}
    for f in sorted(glob.glob(str(out / "wandb" / "offline-run-*" / "run-*.wandb"))):  # by start time
        records = wandb_records(f)
        (run,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
        opened[run.run_id] += 1
        steps[run.run_id] += [r.history.step.num for r in records if r.WhichOneof("record_type") == "history"]
    assert len(ids) == 2 and opened == {i: 2 for i in ids}  # each agent's run, opened by both processes
    assert steps == {i: [1, 2, 3] for i in ids}
