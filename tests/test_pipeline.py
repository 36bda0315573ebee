"""End to end through the CLI (preset `test`): results folder, caching, resume, user errors."""

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys

import h5py
import jax
import mujoco
import numpy as np
import pytest
from cli_runs import interrupt_then_resume, run, stand_in_epoch, write_random_hopper
from scripts import ROOT

from upq_jax import config as C
from upq_jax.checkpoint import Checkpointer
from upq_jax.networks import AgentSpec
from upq_jax.pipeline import folder as results_folder
from upq_jax.pipeline import placement
from upq_jax.pipeline.stages import cql_config
from upq_jax.training import pretrain as P
from upq_jax.version import RESULTS_PATHS, __version__, source_commit


@pytest.fixture(scope="module")
def hopper_file(tmp_path_factory):
    """A small D4RL-layout hopper file (random data; speed and plumbing only)."""
    return write_random_hopper(tmp_path_factory.mktemp("d4rl") / "hopper_medium-v2.hdf5")


def agent_steps_per_epoch(monkeypatch):
    """The runs' agent step counters after each fine-tuning epoch the pipeline runs (a list that
    fills as `finetune.make_epoch_fn`'s programs are called)."""
    from upq_jax.training import finetune as F

    real, steps = F.make_epoch_fn, []

    def recording(*a, **k):
        fn = real(*a, **k)

        def wrapped(*args):
            states, metrics = fn(*args)
            steps.append(np.asarray(states.agent.step).tolist())
            return states, metrics

        return wrapped

    monkeypatch.setattr(F, "make_epoch_fn", recording)
    return steps


def test_run_end_to_end_then_cached(tmp_path, monkeypatch, capsys):
    """A fresh machine: no dataset anywhere, so it is generated from the committed hopper policy.
    Without MJX installed (the default backends are C MuJoCo: GPU calls carry no MJX wheel).
    Fine-tuning's first epoch runs first_epoch_multiplier times the updates of the others
    (Off2OnRL: 10 x 1000 at the paper's settings; the test preset's 2 x 20), read off the runs'
    agent step counters."""
    from upq_jax import config as C

    steps = agent_steps_per_epoch(monkeypatch)
    monkeypatch.delattr(mujoco, "mjx", raising=False)
    for name in ("mujoco.mjx", "upq_jax.envs.mjx_backend"):
        monkeypatch.setitem(sys.modules, name, None)  # any import of them raises ImportError
    from upq_jax.envs import core

    with pytest.raises(ImportError, match="the 'mjx' backend needs the mujoco-mjx package"):
        core._make.__wrapped__("hopper", "mjx", 1000, ())  # make_env, past its cache of made Envs
    monkeypatch.setenv("UPQ_JAX_DATA_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "no_d4rl"))
    out = tmp_path / "res"
    args = ["run", "--task", "hopper-medium", "--preset", "test", "--out", str(out), "--no-progress"]
    rc, cap = run(args, capsys)
    assert rc == 0, cap.err
    assert "generated" in cap.out and list((tmp_path / "cache").rglob("hopper_medium-v2.hdf5"))
    rows = [json.loads(x) for x in (out / "finetune" / "metrics.jsonl").read_text().splitlines()]
    assert rows and rows[0]["epoch"] == 0 and "return" in rows[-1] and len(rows[-1]["return"]) == 2
    fine = C.preset("test")[2]
    assert (fine.first_epoch_multiplier, fine.updates_per_epoch, fine.epochs) == (2, 20, 2)
    assert steps == [[40, 40], [60, 60]]  # two runs (betas 0.01, 0): 2 x 20 updates, then 20 more
    assert (C.FinetuneConfig().first_epoch_multiplier, C.FinetuneConfig().updates_per_epoch) == (10, 1000)
    assert (out / "curves.png").stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert {r["method"] for r in summary["table"]} == {"CQL", "UPQ b=0.01", "Off2OnRL"}
    assert "NOT comparable" in (out / "summary.md").read_text()
    assert json.loads((out / "dataset.json").read_text())["source"] == "generated"
    rc, cap = run(args, capsys)
    assert rc == 0 and "[pretrain] done already" in cap.out and "[finetune] done already" in cap.out


@pytest.mark.slow  # each: three pretraining runs through the CLI
@pytest.mark.parametrize("how", ["kill", "ctrl-c"])
def test_interrupted_pretrain_resumes_to_same_parameters(tmp_path, hopper_file, monkeypatch, capsys, how):
    base = ["pretrain", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
            "--no-progress", "--pretrain.epochs", "3", "--pretrain.ckpt-every", "1" if how == "kill" else "10"]
    assert run(base + ["--out", str(tmp_path / "a")])[0] == 0
    rc, cap = interrupt_then_resume(P, base + ["--out", str(tmp_path / "b")], monkeypatch, capsys, how)
    assert rc == 0 and "resuming" in cap.out
    first, second = json.loads((tmp_path / "b" / "pretrain" / "devices.json").read_text())
    assert first["first_epoch"] == 1 and 1 < second["first_epoch"] <= 3  # the resumed process's epochs
    rows = {k: [json.loads(x) for x in (tmp_path / k / "pretrain" / "metrics.jsonl").read_text().splitlines()]
            for k in ("a", "b")}
    assert rows["a"] == [{**r, "wall_s": ra["wall_s"]} for r, ra in zip(rows["b"], rows["a"], strict=True)]
    assert "return_ensemble" in rows["a"][1], "epoch 2's evaluation (made during epoch 3) is in its row"
    _, pa, _ = P.load_ensemble(tmp_path / "a" / "pretrain" / "ensemble.msgpack")
    _, pb, _ = P.load_ensemble(tmp_path / "b" / "pretrain" / "ensemble.msgpack")
    for x, y in zip(__import__("jax").tree.leaves(pa), __import__("jax").tree.leaves(pb), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
@pytest.mark.parametrize("how", ["kill", "ctrl-c"])
def test_interrupted_finetune_resumes_to_same_metrics(tmp_path, hopper_file, monkeypatch, capsys, how):
    """Evaluations ride in the next epoch's collection; a run cut during epoch 3 and resumed
    writes the same metrics rows (returns included) as an uninterrupted one."""
    from upq_jax.training import finetune as F

    base = ["finetune", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
            "--no-progress", "--finetune.epochs", "4", "--finetune.ckpt-every", "1" if how == "kill" else "10"]
    assert run(base + ["--out", str(tmp_path / "a")])[0] == 0
    rc, cap = interrupt_then_resume(F, base + ["--out", str(tmp_path / "b")], monkeypatch, capsys, how)
    assert rc == 0 and "resuming" in cap.out
    rows = {k: [json.loads(x) for x in (tmp_path / k / "finetune" / "metrics.jsonl").read_text().splitlines()]
            for k in ("a", "b")}
    assert [r["epoch"] for r in rows["a"]] == [0, 1, 2, 3, 4] and all("return" in r for r in rows["a"])
    for ra, rb in zip(rows["a"], rows["b"], strict=True):
        assert ra["return"] == rb["return"] and ra.get("critic_loss") == rb.get("critic_loss")


@pytest.mark.slow
@pytest.mark.parametrize("how", ["kill", "ctrl-c"])
def test_the_staggered_schedule_writes_the_sequential_rows_and_resumes(tmp_path, hopper_file, monkeypatch, capsys,
                                                                       how):
    """--finetune.schedule staggered (the runs in two halves half an epoch apart) writes the
    rows of the sequential schedule, and a run cut in epoch 3 (the 5th call of its program) and
    resumed writes them too."""
    from upq_jax.training import finetune as F

    base = ["finetune", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
            "--no-progress", "--finetune.epochs", "4", "--finetune.updates-per-epoch", "50",
            "--finetune.ckpt-every", "1" if how == "kill" else "10"]
    assert run(base + ["--out", str(tmp_path / "sequential")])[0] == 0
    staggered = base + ["--finetune.schedule", "staggered"]
    rc, cap = run(staggered + ["--out", str(tmp_path / "staggered")], capsys)
    assert rc == 0 and "staggered: two halves of the runs half an epoch apart" in cap.out, cap.out
    rc, cap = interrupt_then_resume(F, staggered + ["--out", str(tmp_path / "resumed")], monkeypatch, capsys, how,
                                    factory="make_beside_fn", at=5)
    assert rc == 0 and "resuming" in cap.out
    rows = {k: [json.loads(x) for x in (tmp_path / k / "finetune" / "metrics.jsonl").read_text().splitlines()]
            for k in ("sequential", "staggered", "resumed")}
    assert [r["epoch"] for r in rows["staggered"]] == [0, 1, 2, 3, 4] and all("return" in r for r in rows["staggered"])
    for a, b, c in zip(rows["sequential"], rows["staggered"], rows["resumed"], strict=True):
        assert set(a) == set(b) == set(c) and b["return"] == c["return"]
        assert b.get("critic_loss") == c.get("critic_loss")
        assert a["eval_env_steps"] == b["eval_env_steps"] and a.get("env_steps") == b.get("env_steps")
        np.testing.assert_allclose(a["return"], b["return"], rtol=1e-5)
        np.testing.assert_allclose(a.get("critic_loss", 0.0), b.get("critic_loss", 0.0), rtol=1e-5)
        assert a.get("train_episodes") == b.get("train_episodes") == c.get("train_episodes")
    config = json.loads((tmp_path / "staggered" / "config.json").read_text())
    assert config["finetune"]["schedule"] == "staggered"


@pytest.mark.slow
def test_finetune_eval_sites_give_the_same_rows(tmp_path, hopper_file, capsys):
    """--finetune.eval-on collect, train (beside the updates) and host (a CPU worker thread
    beside training): same training metrics, same returns; switching it does not invalidate
    the cached stage."""
    base = ["finetune", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
            "--no-progress"]
    rows = {}
    for where in ("collect", "host", "train"):
        rc, cap = run(base + ["--out", str(tmp_path / where), "--finetune.eval-on", where], capsys)
        assert rc == 0 and ("host CPU" in cap.out) == (where == "host"), cap.out
        assert ("during training" in cap.out) == (where == "train"), cap.out
        lines = (tmp_path / where / "finetune" / "metrics.jsonl").read_text().splitlines()
        rows[where] = [json.loads(x) for x in lines]
    for where in ("host", "train"):
        assert [r["epoch"] for r in rows[where]] == [r["epoch"] for r in rows["collect"]]
        for a, b in zip(rows["collect"], rows[where], strict=True):
            np.testing.assert_allclose(a["return"], b["return"], rtol=1e-5)
            np.testing.assert_allclose(a.get("critic_loss", 0.0), b.get("critic_loss", 0.0), rtol=1e-6)
    rc, cap = run(base + ["--out", str(tmp_path / "host"), "--finetune.eval-on", "collect"], capsys)
    assert rc == 0 and "[finetune] done already" in cap.out, "a finished stage must stay cached"


@pytest.mark.slow
def test_finetune_run_alone_equals_its_row_in_the_sweep(tmp_path, hopper_file, capsys):
    """`--finetune.betas 0.01 0` and `--finetune.betas 0` from the same pretrained ensemble:
    the beta = 0 run's metrics and evaluation returns are the same in both folders. The
    ensemble without its target critics (`drop_target_critics`) fine-tunes to the same rows."""
    base = ["finetune", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
            "--no-progress"]
    assert run(base + ["--out", str(tmp_path / "sweep"), "--finetune.betas", "0.01", "0"])[0] == 0
    ens = tmp_path / "sweep" / "pretrain" / "ensemble.msgpack"
    slim = P.drop_target_critics(ens, tmp_path / "slim.msgpack")
    assert slim.stat().st_size < 0.7 * ens.stat().st_size
    _, sp, _ = P.load_ensemble(slim)
    for a, b in zip(jax.tree.leaves(sp["target_critic"]), jax.tree.leaves(sp["critic"]), strict=True):
        np.testing.assert_array_equal(a, b)
    for name, path in (("alone", ens), ("slim", slim)):
        assert run(base + ["--out", str(tmp_path / name), "--finetune.betas", "0", "--ensemble", str(path)])[0] == 0
    rows = {k: [json.loads(x) for x in (tmp_path / k / "finetune" / "metrics.jsonl").read_text().splitlines()]
            for k in ("sweep", "alone", "slim")}
    strip = lambda rs: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]  # noqa: E731
    assert strip(rows["slim"]) == strip(rows["alone"])
    assert [r["epoch"] for r in rows["sweep"]] == [r["epoch"] for r in rows["alone"]]
    assert all("return" in r for r in rows["alone"]) and all("critic_loss" in r for r in rows["alone"][1:])
    for s, a in zip(rows["sweep"], rows["alone"], strict=True):
        for k in ("return", "critic_loss", "online_fraction"):
            if k in s:
                np.testing.assert_allclose(s[k][1], a[k][0], rtol=1e-3, err_msg=f"epoch {s['epoch']} {k}")


def test_finetune_stage_runs_the_first_epoch_first_epoch_multiplier_times(tmp_path, hopper_file, monkeypatch):
    """The fine-tuning stage's loop asks its epoch program for first_epoch_multiplier update
    chunks in its first epoch and one in every later epoch (whose updates `finetune.train`
    repeats; the end-to-end test reads the resulting step counters). The epoch and evaluation
    programs are stand-ins here, so nothing is compiled."""
    from upq_jax.agents import cql
    from upq_jax.networks import AgentSpec
    from upq_jax.training import finetune as F

    chunks, loops = [], []

    def fake_epoch_fn(env, loop, phase="epoch", mesh=None, evaluate=False):
        loops.append(loop)

        def seen(n_chunks, eval_keys):
            assert bool(eval_keys) == evaluate
            chunks.append(int(n_chunks))

        return stand_in_epoch(loop, evaluate, seen)

    monkeypatch.setattr(F, "make_epoch_fn", fake_epoch_fn)
    monkeypatch.setattr(F, "make_eval_fn", lambda env, spec, n, mesh=None: lambda a, keys: np.zeros((len(keys), n)))
    agents = P.init_agents(jax.random.key(0), cql.CQLConfig(AgentSpec(11, 3, (8, 8))), 2)
    ens = P.save_ensemble(tmp_path / "ens.msgpack", agents, {"task": "hopper-medium"})
    rc, cap = run(["finetune", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
                   "--no-progress", "--ensemble", str(ens), "--out", str(tmp_path / "r"), "--finetune.epochs", "4",
                   "--finetune.first-epoch-multiplier", "3"], capsys=None)
    assert rc == 0
    assert chunks == [3, 1, 1, 1]
    assert loops and all(loop.reset_each_epoch for loop in loops)  # fresh episodes each epoch, as Off2OnRL
    loops.clear()
    rc, _ = run(["finetune", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
                 "--no-progress", "--ensemble", str(ens), "--out", str(tmp_path / "r2"), "--finetune.epochs", "1",
                 "--finetune.no-reset-each-epoch"], capsys=None)
    assert rc == 0 and loops and not any(loop.reset_each_epoch for loop in loops)


@pytest.mark.slow
def test_pretrain_eval_on_host_gives_the_rows_of_device_eval(tmp_path, hopper_file, capsys):
    """--pretrain.eval-on host (a CPU worker thread beside the next epoch) and device: the same
    rows, evaluations included; switching it or the checkpoint interval keeps the stage cached."""
    base = ["pretrain", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
            "--no-progress", "--pretrain.epochs", "5"]
    rows = {}
    for where in ("device", "host"):
        rc, cap = run(base + ["--out", str(tmp_path / where), "--pretrain.eval-on", where], capsys)
        assert rc == 0 and ("host CPU" in cap.out) == (where == "host"), cap.out
        lines = (tmp_path / where / "pretrain" / "metrics.jsonl").read_text().splitlines()
        rows[where] = [{k: v for k, v in json.loads(x).items() if k != "wall_s"} for x in lines]
    assert [sorted(r) for r in rows["host"]] == [sorted(r) for r in rows["device"]]
    assert [r["epoch"] for r in rows["host"] if "return_ensemble" in r] == [2, 4, 5]
    for a, b in zip(rows["device"], rows["host"], strict=True):
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-5, err_msg=k)
    rc, cap = run(base + ["--out", str(tmp_path / "host"), "--pretrain.eval-on", "device",
                          "--pretrain.ckpt-every", "3"], capsys)
    assert rc == 0 and "[pretrain] done already" in cap.out, "a finished stage must stay cached"


@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "--task", "hopper-mediocre"], "unknown task 'hopper-mediocre'; valid names"),
        (["run", "--task", "hopper"], "names an environment but no dataset"),
        (["run", "--preset", "huge"], "unknown preset 'huge'; valid presets: paper, quick, test"),
        (["run", "--device", "gpu", "--preset", "test"], "--device gpu was requested but JAX sees only cpu"),
        (["frobnicate"], "unknown command 'frobnicate'"),
        (["data"], "name at least one task"),
        (["run", "--preset", "test", "--finetune.eval-every", "0"], "--finetune.eval-every must be >= 1, got 0"),
        (["run", "--preset", "test", "--finetune.betas", "0.1", "-1"],
         "--finetune.betas must be one or more values >= 0, got (0.1, -1.0)"),
        (["run", "--preset", "test", "--pretrain.n-agents", "0"], "--pretrain.n-agents must be >= 1, got 0"),
        (["run", "--preset", "test", "--finetune.gamma", "1.0"], "--finetune.gamma must be in [0, 1), got 1.0"),
        (["data", "hopper-medium", "--size", "0"], "--data.size must be >= 1"),
        (["run", "--preset", "test", "--finetune.schedule", "staggered", "--finetune.betas", "0"],
         "--finetune.schedule staggered pairs the runs: it needs an even number of runs, got 1"),
        (["run", "--preset", "test", "--finetune.schedule", "staggered"],
         "(50) must not exceed --finetune.updates-per-epoch (20)"),
    ],
)
def test_user_errors_are_one_line(args, message, capsys):
    rc, cap = run(args, capsys)
    assert rc == 2
    err = cap.err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_missing_and_corrupt_dataset_files(tmp_path, capsys):
    rc, cap = run(["run", "--preset", "test", "--task", "hopper-medium", "--out", str(tmp_path / "r"),
                   "--data.dataset", str(tmp_path / "nope.hdf5")], capsys)
    assert rc == 2 and "nope.hdf5" in cap.err and len(cap.err.strip().splitlines()) == 1
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"not hdf5 at all")
    rc, cap = run(["run", "--preset", "test", "--task", "hopper-medium", "--out", str(tmp_path / "r2"),
                   "--data.dataset", str(bad)], capsys)
    assert rc == 2 and "bad.hdf5" in cap.err


def test_results_folder_guards(tmp_path, hopper_file, capsys):
    out = tmp_path / "res"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"task": "walker2d-medium", "preset": "paper"}))
    rc, cap = run(["run", "--task", "hopper-medium", "--preset", "test", "--out", str(out),
                   "--data.dataset", str(hopper_file)], capsys)
    assert rc == 2 and "holds results of task=walker2d-medium" in cap.err
    blocker = tmp_path / "a_file"
    blocker.write_text("")  # a folder cannot be made inside a file (holds even for root)
    rc, cap = run(["run", "--task", "hopper-medium", "--preset", "test", "--out", str(blocker / "x")], capsys)
    assert rc == 2 and "not writable" in cap.err and len(cap.err.strip().splitlines()) == 1


@pytest.mark.slow  # four CLI runs (~25 s)
def test_a_stage_made_otherwise_is_never_overwritten_without_force(tmp_path, hopper_file, capsys):
    out = tmp_path / "res"
    base = ["pretrain", "--task", "hopper-medium", "--preset", "test", "--no-progress", "--out", str(out)]
    one = ["--pretrain.epochs", "1", "--pretrain.eval-every", "1"]
    assert run(base + one + ["--data.dataset", str(hopper_file)], capsys)[0] == 0
    done = (out / "pretrain" / "done.json").read_text()
    other = write_random_hopper(tmp_path / "other" / "hopper_medium-v2.hdf5", timeouts_every=None)
    rc, cap = run(base + one + ["--data.dataset", str(other)], capsys)
    assert rc == 2 and len(cap.err.strip().splitlines()) == 1
    assert "was made on other data" in cap.err and str(hopper_file) in cap.err and str(other) in cap.err
    rc, cap = run(base + ["--pretrain.epochs", "2", "--pretrain.eval-every", "1", "--data.dataset", str(hopper_file)],
                  capsys)
    assert rc == 2 and "was made with a different pretrain config" in cap.err and "--force" in cap.err
    assert (out / "pretrain" / "done.json").read_text() == done  # both refusals left the stage as it was
    rc, cap = run(base + one + ["--data.dataset", str(other), "--force"], capsys)
    assert rc == 0 and "--force: removing" in cap.out
    assert json.loads((out / "pretrain" / "stage.json").read_text())["data"]["path"] == str(other)
    assert (out / "pretrain" / "done.json").read_text() != done


def test_the_same_data_elsewhere_is_the_same_stage_and_older_fingerprints_count(tmp_path, hopper_file, capsys):
    """A dataset's path is not part of a stage's fingerprint (the same rows in another folder or
    on another machine), an ensemble's bytes are (not its path or modification time), and a stage
    fingerprinted the older way (with the paths) is taken as the same stage."""
    import dataclasses

    from upq_jax import config as C
    from upq_jax.pipeline import folder as F_

    out = tmp_path / "res"
    base = ["pretrain", "--task", "hopper-medium", "--preset", "test", "--no-progress", "--out", str(out),
            "--pretrain.epochs", "1", "--pretrain.eval-every", "1"]
    assert run(base + ["--data.dataset", str(hopper_file)], capsys)[0] == 0
    moved = tmp_path / "elsewhere" / "hopper_medium-v2.hdf5"
    moved.parent.mkdir()
    shutil.copyfile(hopper_file, moved)
    rc, cap = run(base + ["--data.dataset", str(moved)], capsys)
    assert rc == 0 and "[pretrain] done already" in cap.out, cap.err

    pre, fine = C.preset("test")[1:]
    data = {"source": "generated", "path": "/a/x.hdf5", "n": 10, "return_mean": 1.5}
    fp, legacy = F_.pretrain_fingerprints(pre, data)
    assert fp == F_.pretrain_fingerprints(pre, {**data, "path": "/b/x.hdf5"})[0] != legacy
    assert fp != F_.pretrain_fingerprints(pre, {**data, "n": 11})[0]
    assert fp != F_.pretrain_fingerprints(dataclasses.replace(pre, epochs=pre.epochs + 1), data)[0]
    a, b = tmp_path / "a.msgpack", tmp_path / "b.msgpack"
    a.write_bytes(b"ensemble")
    b.write_bytes(b"ensemble")
    os.utime(b, (1, 1))
    assert F_.finetune_fingerprints(fine, data, a)[0] == F_.finetune_fingerprints(fine, data, b)[0]
    b.write_bytes(b"ensemblf")
    assert F_.finetune_fingerprints(fine, data, a)[0] != F_.finetune_fingerprints(fine, data, b)[0]

    logs = []
    for done in (False, True):  # a stage whose stage.json holds the older fingerprint
        d = tmp_path / f"legacy{done}" / "pretrain"
        d.mkdir(parents=True)
        (d / "stage.json").write_text(json.dumps({"fingerprint": legacy, "data": data}))
        if done:
            (d / "done.json").write_text(json.dumps({"fingerprint": legacy}))
        assert F_.stage_dir(d.parent, "pretrain", fp, False, logs.append, data, legacy) == (d, done)
        # an unfinished one resumes under the new fingerprint; a finished one is left as it is
        assert json.loads((d / "stage.json").read_text())["fingerprint"] == (legacy if done else fp)
    other = {**data, "n": 11}
    other_fp, other_legacy = F_.pretrain_fingerprints(pre, other)
    with pytest.raises(F_.ResultsFolderError, match="made on other data"):
        F_.stage_dir(d.parent, "pretrain", other_fp, False, logs.append, other, other_legacy)


def test_eval_site_choices(monkeypatch):
    import dataclasses

    from upq_jax import config as C
    from upq_jax import pipeline as P_

    cfg = C.preset("paper")[2]
    assert P_.eval_site(cfg) == "collect"  # auto on a CPU-only machine
    assert P_.eval_site(dataclasses.replace(cfg, eval_on="host")) == "host"
    assert P_.eval_site(dataclasses.replace(cfg, seeds=16 // len(cfg.betas))) == "collect"  # 16 runs, CPU only
    monkeypatch.setattr(placement.jax, "default_backend", lambda: "gpu")
    assert P_.eval_site(cfg) == "collect"  # fine-tuning's auto beside an accelerator: the collection scan
    cfg = dataclasses.replace(cfg, seeds=P_.TRAIN_EVAL_MIN_RUNS // len(cfg.betas))
    assert P_.eval_site(cfg) == "train"  # ... and the training scan for a 16-run sweep
    assert P_.eval_site(dataclasses.replace(cfg, eval_on="host")) == "host"
    assert P_.eval_site(dataclasses.replace(cfg, eval_on="collect")) == "collect"
    assert P_.eval_site(C.preset("paper")[1]) == "host"  # pretraining: the host beside an accelerator
    assert P_.eval_site(dataclasses.replace(cfg, backend="mjx")) == "collect"
    with pytest.raises(ValueError, match="needs --finetune.backend mujoco"):
        P_.eval_site(dataclasses.replace(cfg, backend="mjx", eval_on="host"))

    def no_cpu(*a):
        raise RuntimeError("Unknown backend: 'cpu' requested")

    monkeypatch.setattr(placement.jax, "devices", no_cpu)
    assert P_.eval_site(cfg) == "train"
    with pytest.raises(ValueError, match="needs JAX's cpu platform"):
        P_.eval_site(dataclasses.replace(cfg, eval_on="host"))
    pre = C.preset("paper")[1]  # pretraining's on-device choice is called "device"
    assert P_.eval_site(pre) == "device"
    with pytest.raises(ValueError, match="--pretrain.eval-on host needs JAX's cpu platform.*--pretrain.eval-on device"):
        P_.eval_site(dataclasses.replace(pre, eval_on="host"))


def test_summary_rows_match_table1s_definitions(tmp_path):
    """A fine-tuning row's spread is the sample std over seeds (ddof 1) and its last-10 mean each
    seed's mean of its last ten evaluations, as experiments/table1.py tabulates them; one seed
    has no spread."""
    from upq_jax import pipeline as P_

    rng = np.random.default_rng(0)
    out = tmp_path / "hopper-medium"
    (out / "finetune").mkdir(parents=True)
    runs = [{"beta": b, "seed": s} for s in range(3) for b in (0.01, 0.0)] + [{"beta": 0.1, "seed": 0}]
    (out / "finetune" / "stage.json").write_text(json.dumps({"runs": runs}))
    ret = rng.normal(2000.0, 300.0, (14, len(runs)))  # 14 evaluations x 7 runs
    q, u = rng.uniform(200.0, 300.0, (15, len(runs))), rng.uniform(1.0, 5.0, (15, len(runs)))
    q[9, 3], u[12, 3] = 3.2e8, 4.1e6  # Off2OnRL's seed 1 runs away (in a row without an evaluation)
    (out / "finetune" / "metrics.jsonl").write_text("".join(
        json.dumps({"epoch": t, "return": list(ret[t]), "eval_env_steps": [1000 * t] * len(runs),
                    "q_mean": list(q[t]), "u_mean": list(u[t])}) + "\n" for t in range(14))
        + json.dumps({"epoch": 14, "q_mean": list(q[14]), "u_mean": list(u[14])}) + "\n")
    s, curves = P_.summarize(out, "hopper-medium", "paper", device="test-device")
    rows = {r["method"]: r for r in s["table"]}
    for method, cols in (("UPQ b=0.01", [0, 2, 4]), ("Off2OnRL", [1, 3, 5])):
        r = rows[method]
        assert r["n"] == 3 and r["return_mean"] == pytest.approx(ret[-1, cols].mean())
        assert r["return_std"] == pytest.approx(ret[-1, cols].std(ddof=1))
        assert r["last10_mean"] == pytest.approx(np.mean([ret[-10:, c].mean() for c in cols]))
        assert curves[method][1].shape == (3, 14)
        assert r["largest_q"] == pytest.approx(q[:, cols].max()) and r["largest_u"] == pytest.approx(u[:, cols].max())
    assert rows["Off2OnRL"]["largest_q"] == 3.2e8 and "largest_q" not in rows.get("CQL", {})
    single = rows["UPQ b=0.1"]
    assert single["n"] == 1 and single["return_std"] is None
    text = P_.format_table(s)
    assert f"| UPQ b=0.1 | {ret[-1, 6]:.1f} (n=1) |" in text and "mean of last 10 evals" in text
    assert f"| {q[:, 6].max():.1f} / {u[:, 6].max():.1f} |" in next(
        x for x in text.splitlines() if x.startswith("| UPQ b=0.1 |"))
    assert "| 3.2e+08 / 4.1e+06 |" in next(x for x in text.splitlines() if x.startswith("| Off2OnRL |"))


def test_summary_of_a_folder_with_pretraining_only(tmp_path):
    """Before fine-tuning evaluates, a folder's table is the CQL row (Table 1's CQL column);
    more seeds keep a paper-preset run comparable, a shorter pretraining does not."""
    import dataclasses

    from upq_jax import config as C
    from upq_jax import pipeline as P_

    data, pre, fine = C.preset("paper", "walker2d-medium-replay")  # its own pretraining seed (TASK_SETTINGS)
    out = tmp_path / "walker2d-medium-replay" / "paper"
    (out / "pretrain").mkdir(parents=True)
    (out / "pretrain" / "done.json").write_text(json.dumps(
        {"final_eval": {"return_agents": [1000.0, 1200.0], "return_ensemble": 1100.0}}))
    (out / "dataset.json").write_text(json.dumps({"source": "d4rl"}))  # only D4RL's own data are comparable

    def summary(pre_cfg):
        cfg = {"task": "walker2d-medium-replay", "preset": "paper", "data": C.to_dict(data),
               "pretrain": C.to_dict(pre_cfg), "finetune": {**C.to_dict(fine), "seeds": 2}}
        (out / "config.json").write_text(json.dumps(cfg))
        return P_.summarize(out, "walker2d-medium-replay", "paper", device="test-device")

    s, curves = summary(pre)
    assert curves == {} and s["env_steps"] == 0 and s["comparable"] and s["overrides"] == {"finetune.seeds": 2}
    (row,) = s["table"]
    assert row["method"] == "CQL" and row["return_mean"] == 1100.0 and row["paper"] == 3142.1
    assert row["return_std"] == pytest.approx(np.std([1000.0, 1200.0], ddof=1))  # the sample std, as table1.py's
    assert P_.preset_label(s) == "paper, finetune.seeds=2"
    assert "| 1100.0 +- 141.4 (n=2) | - | " in P_.format_table(s) and "| - | 3142.1 |" in P_.format_table(s)  # no Q / U
    short = summary(dataclasses.replace(pre, epochs=10))[0]
    assert not short["comparable"] and P_.preset_label(short) == "paper (modified)"
    # CQL at TF32 learns as at the default float16-activations (docs/performance.md); bfloat16 is another protocol
    other = "default" if pre.precision != "default" else "float16-activations"
    tf32 = summary(dataclasses.replace(pre, precision=other))[0]
    assert tf32["comparable"] and P_.preset_label(tf32) == f"paper, pretrain.precision={other}, finetune.seeds=2"
    assert not summary(dataclasses.replace(pre, precision="bfloat16-activations"))[0]["comparable"]
    seed2 = summary(dataclasses.replace(pre, seed=2))[0]  # another draw of the pretraining: the same protocol
    assert seed2["comparable"] and P_.preset_label(seed2) == "paper, pretrain.seed=2, finetune.seeds=2"
    summary(pre)  # config.json back to 1000 pretraining epochs
    (out / "pretrain" / "devices.json").write_text(json.dumps(
        [{"device": "H100", "first_epoch": 1}, {"device": "H200", "first_epoch": 621}]))
    assert P_.summarize(out, "walker2d-medium-replay", "paper")[0]["device"] == \
        "pretraining: H100 (epochs 1-620), H200 (621-1000)"
    (out / "finetune").mkdir()
    (out / "finetune" / "done.json").write_text("{}")
    (out / "finetune" / "devices.json").write_text(json.dumps([{"device": "H100", "first_epoch": 1}]))
    assert P_.summarize(out, "walker2d-medium-replay", "paper")[0]["device"] == \
        "fine-tuning: H100; pretraining: H100 (epochs 1-620), H200 (621-1000)"
    assert P_.format_devices([{"device": "H100", "first_epoch": 1}, {"device": "H100", "first_epoch": 9}], 20) \
        == "H100 (resumed at epoch 9)"
    assert P_.format_devices([{"device": "H100", "first_epoch": 1}], 20) == "H100" and P_.format_devices([], 5) == \
        "unrecorded"
    assert P_.format_devices([{"device": "H100", "first_epoch": 9}], 20) == "unrecorded (epochs 1-8), H100 (9-20)"
    three = [{"device": "H200", "first_epoch": 1}, {"device": "H100", "first_epoch": 387},
             {"device": "H100", "first_epoch": 922}]  # two processes on H100s: one range
    assert P_.format_devices(three, 1000) == "H200 (epochs 1-386), H100 (387-1000, resumed at epoch 922)"
    four = three + [{"device": "H100", "first_epoch": 950}]
    assert P_.format_devices(four, 1000) == "H200 (epochs 1-386), H100 (387-1000, resumed at epochs 922, 950)"
    shutil.rmtree(out / "finetune")
    (out / "pretrain" / "done.json").unlink()
    with pytest.raises(ValueError, match="no finished pretraining and no fine-tuning evaluations yet"):
        summary(pre)


def test_stage_devices_line_from_the_stage_records(tmp_path):
    """The summary's device line: from devices.json (merged, with epoch ranges when a stage moved),
    from an old fine-tuning done.json's "device" where devices.json predates the folder."""

    out = tmp_path / "f"
    for stage in ("pretrain", "finetune"):
        (out / stage).mkdir(parents=True)
        (out / stage / "done.json").write_text("{}")
    (out / "config.json").write_text(json.dumps({"pretrain": {"epochs": 1000}, "finetune": {"epochs": 200}}))
    write = lambda stage, devs: (out / stage / "devices.json").write_text(json.dumps(  # noqa: E731
        [{"device": d, "first_epoch": e} for d, e in devs]))
    write("pretrain", [("H200", 1)])
    write("finetune", [("H200", 1)])
    assert results_folder.stage_devices(out) == "H200"
    write("pretrain", [("H200", 1), ("H200", 375)])
    write("finetune", [("H200", 1), ("H200", 152)])
    assert results_folder.stage_devices(out) == \
        "fine-tuning: H200 (resumed at epoch 152); pretraining: H200 (resumed at epoch 375)"
    write("finetune", [("H200", 1)])
    write("pretrain", [("H200", 1), ("H100", 387), ("H100", 922)])
    assert results_folder.stage_devices(out) == \
        "fine-tuning: H200; pretraining: H200 (epochs 1-386), H100 (387-1000, resumed at epoch 922)"
    (out / "finetune" / "devices.json").unlink()  # fine-tuned before devices.json existed
    (out / "finetune" / "done.json").write_text(json.dumps({"device": "H100"}))
    assert results_folder.stage_devices(out) == \
        "fine-tuning: H100; pretraining: H200 (epochs 1-386), H100 (387-1000, resumed at epoch 922)"
    (out / "finetune" / "done.json").write_text("{}")  # no record at all: pretraining alone is named
    assert results_folder.stage_devices(out) == \
        "pretraining: H200 (epochs 1-386), H100 (387-1000, resumed at epoch 922)"


def test_devices_json_records_the_device_and_commit_of_each_resuming_process(tmp_path):
    git = lambda *a: subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()  # noqa: E731
    head = git("rev-parse", "--short", "HEAD")
    assert source_commit() == head
    source_changed = git("status", "--porcelain", "--untracked-files=no", "--", ":/",
                         *(f":(top,exclude){p}" for p in RESULTS_PATHS))
    assert source_commit(mark_dirty=True) == head + ("+dirty" if source_changed else "")
    from upq_jax.bench import record_header

    assert record_header("x")["commit"] == source_commit(mark_dirty=True)  # benchmark records say it too

    class At:  # a checkpointer whose latest checkpoint is epoch `step`
        def __init__(self, step):
            self.step = step

        def latest_step(self):
            return self.step

    d = tmp_path / "pretrain"
    d.mkdir()
    results_folder.record_device(d, Checkpointer(tmp_path / "ckpt"))  # nothing saved yet: epoch 1
    results_folder.record_device(d, At(40))
    results_folder.record_device(d, At(20))  # the process that ran past epoch 20 is replaced
    rows = json.loads((d / "devices.json").read_text())
    assert [r["first_epoch"] for r in rows] == [1, 21]
    assert all(r == {"device": jax.devices()[0].device_kind, "first_epoch": r["first_epoch"],
                     "commit": source_commit(mark_dirty=True), "upq_jax": __version__} for r in rows)


def test_generated_datasets_of_other_settings_get_their_own_folders(tmp_path, monkeypatch, hopper_file):
    """--data.size / seed / backend pick a folder of their own, so a non-default dataset never
    shadows the default one (nor the other way round)."""
    from pathlib import Path

    from upq_jax import config as C
    from upq_jax import pipeline as P_
    from upq_jax.pipeline import datasets as generate

    monkeypatch.setenv("UPQ_JAX_DATA_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "no-d4rl"))
    made = []

    def fake_build(task, path, **kw):
        made.append((Path(path), kw["seed"], kw["backend"], kw["size"]))
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(hopper_file, path)

    monkeypatch.setattr(generate, "build_dataset", fake_build)
    for data, folder in [(C.DataConfig(), "cache"), (C.DataConfig(seed=1), "seed1"),
                         (C.DataConfig(size=3000, seed=2, backend="mjx"), "n3000-seed2-mjx"),
                         (C.DataConfig(size=3000), "n3000")]:
        st = P_.Stages("hopper-medium", "data", data, C.PretrainConfig(), C.FinetuneConfig(), tmp_path, progress=False)
        P_.resolve(st, log=lambda s: None)
        assert made[-1][0].parent.name == folder and made[-1][1:] == (data.seed, data.backend, data.size)
    st = P_.Stages("hopper-medium", "data", C.DataConfig(seed=1), C.PretrainConfig(), C.FinetuneConfig(), tmp_path,
                   progress=False)
    assert P_.resolve(st, log=lambda s: None)[1].source == "generated" and len(made) == 4  # found, not remade


def test_pretraining_stops_when_an_agents_q_leaves_the_reward_bound(tmp_path, hopper_file, monkeypatch, capsys):
    """The stage checks every epoch's per-agent Q on the data against `pretrain.q_bound` (here
    patched tiny, so a fresh critic's first epoch is past it) and stops with a one-line error."""
    bounds = []
    real = P.q_bound
    monkeypatch.setattr(P, "q_bound", lambda *a: bounds.append(real(*a)) or 1e-9)
    base = ["pretrain", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
            "--no-progress", "--out", str(tmp_path / "r")]
    rc, cap = run(base, capsys)
    assert rc == 2
    assert bounds == [pytest.approx(2.0 * max(1.0, float(np.abs(_rewards(hopper_file)).max())) / 0.01)]
    line = cap.err.strip().splitlines()[-1]
    assert re.fullmatch(r"error: pretrain: agent 0's mean Q on the data's actions reached \S+, past \+-1e-09 \(2 x "
                        r"max\(1, max\|r\|\) / \(1 - gamma\)\) in epoch 1 \(update steps 1-20\); last checkpoint: "
                        r"none; its critic diverges: another --pretrain.seed or --pretrain.min-q-weight may train "
                        r"\(--pretrain.q-limit 0: no limit\)", line), line


def _rewards(path):
    with h5py.File(path) as f:
        return np.asarray(f["rewards"])


def test_pretraining_trains_its_actors_with_the_log_std_floor_asked_for(tmp_path, hopper_file, capsys):
    base = ["pretrain", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
            "--no-progress", "--pretrain.log-std-min", "-5"]
    rc, cap = run(base + ["--out", str(tmp_path / "r")], capsys)
    assert rc == 0, cap.err
    _, _, meta = P.load_ensemble(tmp_path / "r" / "pretrain" / "ensemble.msgpack")
    assert meta["log_std_min"] == -5.0
    rc, cap = run(base[:-1] + ["2", "--out", str(tmp_path / "bad")], capsys)
    assert rc == 2
    assert cap.err.strip() == "error: --pretrain.log-std-min must be below 2 (the log std's ceiling), got 2.0"


def test_pretraining_with_normalised_observations_ships_its_constants_to_fine_tuning(tmp_path, hopper_file, capsys):
    """--pretrain.normalize-obs: the ensemble's metadata holds the dataset's observation mean and
    std (+ 1e-3), and the spec fine-tuning loads from it normalises with them."""
    import dataclasses

    from upq_jax import config as C
    from upq_jax.pipeline import Stages, compile_ahead
    from upq_jax.pipeline.datasets import stage_data

    base = ["pretrain", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(hopper_file),
            "--no-progress"]
    rc, cap = run(base + ["--pretrain.normalize-obs", "--out", str(tmp_path / "r")], capsys)
    assert rc == 0, cap.err
    spec, _, meta = P.load_ensemble(tmp_path / "r" / "pretrain" / "ensemble.msgpack")
    with h5py.File(hopper_file) as f:
        keep = ~np.asarray(f["timeouts"], bool)  # the rows the dataset keeps (time-outs dropped)
        obs = np.asarray(f["observations"], np.float64)[keep]
    np.testing.assert_allclose(meta["obs_mean"], obs.mean(axis=0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(meta["obs_std"], obs.std(axis=0) + 1e-3, rtol=1e-5)
    assert spec.obs_mean == tuple(meta["obs_mean"]) and spec.obs_std == tuple(meta["obs_std"])
    data, pre, fine = C.preset("test")
    st = Stages("hopper-medium", "test", dataclasses.replace(data, dataset=str(hopper_file)),
                dataclasses.replace(pre, normalize_obs=True), fine, tmp_path / "ahead", progress=False)
    st.out.mkdir()
    # the programs compiled beside the pretraining are for this very spec (else they go unused)
    assert compile_ahead.agent_spec(st, stage_data(st, log=lambda *a: None)[0]) == spec
    assert C.PretrainConfig().normalize_obs is False  # the references' CQL: none


def test_the_pretraining_stage_gives_cql_every_setting_of_its_section():
    """`stages.cql_config`: each CQL setting of --pretrain.* reaches the agents' config (the
    non-default value of each, so a dropped one shows)."""
    spec = AgentSpec(11, 3, (8, 8))
    cfg = dataclasses.replace(C.PretrainConfig(), num_random=3, with_lagrange=True, deterministic_backup=False,
                              next_actions_at="next_obs", bc_steps=7, net_init="rlkit")
    got = cql_config(cfg, spec)
    assert (got.spec, got.num_random, got.with_lagrange, got.deterministic_backup, got.next_actions_at,
            got.bc_steps, got.init_scheme) == (spec, 3, True, False, "next_obs", 7, "rlkit")
