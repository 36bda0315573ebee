"""`upq_jax.pipeline.restore`: a published pretraining written back as a finished stage (its records,
its shipped ensemble, a fingerprint of this run's settings and data), refused with a one-line
error when its settings, data or ensemble are not this run's; end to end, `run --pretrained-from`
fine-tunes from the shipped ensemble without pretraining, and publishing the result keeps the file."""

import json
import types

import pytest
from cli_runs import published_run, run

from upq_jax import config as C
from upq_jax.checkpoint import read_jsonl
from upq_jax.data.policies import file_sha256
from upq_jax.pipeline import Stages
from upq_jax.pipeline.datasets import data_fingerprint
from upq_jax.pipeline.folder import pretrain_fingerprints
from upq_jax.pipeline.publish import packed_metrics, publish
from upq_jax.pipeline.restore import RestoreError, pretraining_differences, restore_pretraining

INFO = types.SimpleNamespace(source="generated", path="/there/hopper_medium-v2.hdf5", n_transitions=4000,
                             return_mean=123.25)


def _stages(out, **pretrain):
    data, pre, fine = C.preset("test")
    return Stages("hopper-medium", "test", data, C.PretrainConfig(**{**C.to_dict(pre), **pretrain}), fine, out)


def _published(root, ens_dir):
    """A published hopper-medium folder (test preset) made on INFO's data at another path."""
    _, pre, _ = C.preset("test")
    (root / "pretrain").mkdir(parents=True)
    ens_dir.mkdir()
    (ens_dir / "hopper-medium.msgpack").write_bytes(b"float16 ensemble")
    theirs = {**data_fingerprint(INFO), "path": "/elsewhere/hopper_medium-v2.hdf5"}
    files = {"config.json": {"task": "hopper-medium", "preset": "test", "pretrain": C.to_dict(pre)},
             "pretrain/stage.json": {"fingerprint": "theirs", "data": theirs},
             "pretrain/done.json": {"fingerprint": "theirs", "final_eval": {"return_agents": [10.0, 12.0]}},
             "pretrain/devices.json": [{"device": "GPU-X", "first_epoch": 1}],
             "pretrain/ensemble.json": {"file": "hopper-medium.msgpack",
                                        "sha256": file_sha256(ens_dir / "hopper-medium.msgpack")}}
    for name, obj in files.items():
        (root / name).write_text(json.dumps(obj))
    rows = [{"epoch": 1, "critic_loss": [1.5, 2.5]}, {"epoch": 2, "critic_loss": [1.25, 2.0]}]
    (root / "pretrain" / "metrics.jsonl.gz").write_bytes(packed_metrics(rows))
    return root, rows


def test_restores_the_records_and_the_ensemble_under_this_runs_fingerprint(tmp_path):
    pub, rows = _published(tmp_path / "pub", tmp_path / "ens")
    st = _stages(tmp_path / "run")
    logged = []
    d = restore_pretraining(st, INFO, pub, tmp_path / "ens", log=logged.append)
    fp = pretrain_fingerprints(st.pretrain, data_fingerprint(INFO))[0]  # what stage_pretrain computes here
    assert json.loads((d / "done.json").read_text()) == {"fingerprint": fp,
                                                         "final_eval": {"return_agents": [10.0, 12.0]}}
    assert json.loads((d / "stage.json").read_text()) == {"fingerprint": fp, "data": data_fingerprint(INFO)}
    assert read_jsonl(d / "metrics.jsonl") == rows
    assert (d / "ensemble.msgpack").read_bytes() == b"float16 ensemble"
    assert json.loads((d / "devices.json").read_text())[0]["device"] == "GPU-X"
    assert json.loads((d / "restored.json").read_text())["from"] == str(pub)
    assert logged and "restored from" in logged[0]
    assert sorted(p.name for p in tmp_path.joinpath("run").iterdir()) == ["pretrain"]  # nothing half-written
    (d / "ensemble.msgpack").write_bytes(b"left alone")
    assert restore_pretraining(st, INFO, pub, tmp_path / "ens") == d  # a finished stage: the pipeline checks it
    assert (d / "ensemble.msgpack").read_bytes() == b"left alone"


@pytest.mark.parametrize("change, message", [
    ("settings", r"differs from this run's in epochs \(2 there, 3 here\); pass the same --pretrain options"),
    ("data", r"made on other data \(source 'generated', n 4000, return_mean 123.25; here source 'generated', "
             r"n 4000, return_mean 124.0\)"),
    ("ensemble", r"hopper-medium.msgpack is not the ensemble published with it \(sha256 "),
    ("record", r"no pretrain/ensemble.json naming its shipped ensemble \(publish the run again"),
    ("unfinished", r"no finished pretraining there \(no pretrain/done.json\)"),
    ("task", r"a walker2d-medium folder, not hopper-medium"),
    ("half-made", r"run/pretrain holds an unfinished pretraining; remove it or choose another --out"),
])
def test_refuses_what_is_not_this_runs_pretraining(tmp_path, change, message):
    pub, _ = _published(tmp_path / "pub", tmp_path / "ens")
    st, info = _stages(tmp_path / "run"), INFO
    if change == "settings":
        st = _stages(tmp_path / "run", epochs=3)
    elif change == "data":
        info = types.SimpleNamespace(**{**vars(INFO), "return_mean": 124.0})
    elif change == "ensemble":
        (tmp_path / "ens" / "hopper-medium.msgpack").write_bytes(b"another ensemble")
    elif change == "record":
        (pub / "pretrain" / "ensemble.json").unlink()
    elif change == "unfinished":
        (pub / "pretrain" / "done.json").unlink()
    elif change == "task":
        cfg = json.loads((pub / "config.json").read_text())
        (pub / "config.json").write_text(json.dumps({**cfg, "task": "walker2d-medium"}))
    elif change == "half-made":
        (tmp_path / "run" / "pretrain").mkdir(parents=True)
    with pytest.raises(RestoreError, match=message):
        restore_pretraining(st, info, pub, tmp_path / "ens")
    assert not (tmp_path / "run" / "pretrain" / "done.json").exists()


def test_the_cli_takes_one_way_of_skipping_pretraining(tmp_path, capsys):
    base = ["--task", "hopper-medium", "--preset", "test", "--out", str(tmp_path / "run")]
    rc, cap = run(["pretrain", *base, "--pretrained-from", str(tmp_path)], capsys)
    assert rc == 2 and "--pretrained-from applies to finetune and run" in cap.err
    rc, cap = run(["run", *base, "--pretrained-from", str(tmp_path), "--ensemble", "hopper-medium"], capsys)
    assert rc == 2 and "--ensemble and --pretrained-from both replace pretraining; give one of them" in cap.err


@pytest.mark.slow  # a whole (small) run, published, then fine-tuned again from its published pretraining
def test_run_pretrained_from_a_published_folder_fine_tunes_from_its_shipped_ensemble(tmp_path, monkeypatch, capsys):
    from upq_jax.pipeline import stages

    base = published_run(tmp_path, "--finetune.betas", "0")
    ens = tmp_path / "ens"
    shipped = ens / "hopper-medium.msgpack"
    sha = file_sha256(shipped)
    assert json.loads((tmp_path / "pub" / "pretrain" / "ensemble.json").read_text()) == {
        "file": "hopper-medium.msgpack", "sha256": sha}

    def no_pretraining(*a, **k):
        raise AssertionError("pretrained again")

    monkeypatch.setattr(stages.pretrain, "make_epoch_fn", no_pretraining)
    monkeypatch.setenv("UPQ_JAX_ENSEMBLE_DIR", str(ens))
    again = tmp_path / "again"
    rc, cap = run(["run", *base, "--out", str(again), "--pretrained-from", str(tmp_path / "pub")], capsys)
    assert rc == 0, cap.err
    assert "[pretrain] restored from" in cap.out
    assert (again / "pretrain" / "ensemble.msgpack").read_bytes() == shipped.read_bytes()
    assert json.loads((again / "summary.json").read_text())["table"][0] == json.loads(
        (tmp_path / "run" / "summary.json").read_text())["table"][0]  # the CQL row, from the same records
    assert read_jsonl(again / "finetune" / "metrics.jsonl")
    publish(again, tmp_path / "pub", ensembles=ens, force=True)  # the shipped file is kept byte for byte
    assert file_sha256(shipped) == sha
    assert json.loads((tmp_path / "pub" / "pretrain" / "restored.json").read_text())["sha256"] == sha
    rc, cap = run(["run", *base, "--out", str(tmp_path / "third"), "--pretrain.epochs", "3",
                   "--pretrained-from", str(tmp_path / "pub")], capsys)
    assert rc == 2 and "its pretraining differs from this run's in epochs (2 there, 3 here)" in cap.err


def test_pretraining_differences_leave_out_the_fields_that_change_no_result():
    theirs = C.to_dict(C.PretrainConfig(epochs=2, ckpt_every=7, eval_on="device"))
    del theirs["q_limit"], theirs["log_std_min"]  # a folder published before the fields existed
    assert pretraining_differences({"pretrain": theirs}, C.PretrainConfig(epochs=3)) == {"epochs": (2, 3)}
    assert pretraining_differences({"pretrain": theirs}, C.PretrainConfig(epochs=2, log_std_min=-5.0)) == {
        "log_std_min": (-20.0, -5.0)}  # the value it had before the field existed
    assert set(C.UNHASHED) >= {"ckpt_every", "eval_on", "q_limit"}
