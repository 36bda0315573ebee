"""`upq_jax.pipeline.publish`: a finished results folder without its checkpoints, the metrics
gzipped (float32 values unchanged), the ensemble in float16 by task name; unfinished or taken
folders refused. The end-to-end test fine-tunes from the shipped ensemble by name."""

import gzip
import json

import jax
import numpy as np
import pytest
from cli_runs import published_run, run
from scripts import load_script

from upq_jax.checkpoint import PACKED_MAGIC, load_params, read_jsonl, save_params
from upq_jax.pipeline.ensembles import ENV_VAR
from upq_jax.pipeline.publish import PublishError, packed_metrics, publish
from upq_jax.tracking import stage_rows
from upq_jax.training import pretrain

table1 = load_script("experiments/table1.py", "table1")


def _f32(x):
    """Every float (in lists and dicts too) as its float32 value: what a published row keeps."""
    if isinstance(x, float):
        return np.float32(x)
    if isinstance(x, list):
        return [_f32(v) for v in x]
    return {k: _f32(v) for k, v in x.items()} if isinstance(x, dict) else x


def _folder(root, finetune_done=True):
    """A results folder as the pipeline leaves it (metrics with float32 values, a checkpoint)."""
    rng = np.random.default_rng(0)
    f32 = lambda n: [float(x) for x in rng.normal(size=n).astype(np.float32)]  # noqa: E731
    (root / "pretrain" / "ckpt" / "3").mkdir(parents=True)
    (root / "finetune").mkdir()
    (root / "config.json").write_text(json.dumps({"task": "hopper-medium", "preset": "paper"}))
    (root / "dataset.json").write_text(json.dumps({"task": "hopper-medium", "source": "d4rl"}))
    (root / "metrics.csv").write_text("stage,epoch\n")
    (root / "pretrain" / "done.json").write_text(json.dumps({"final_eval": {"return_agents": [1.0, 2.0]}}))
    (root / "pretrain" / "metrics.jsonl").write_text(
        "".join(json.dumps({"epoch": e, "critic_loss": f32(2), "wall_s": 0.1 * e}) + "\n" for e in range(1, 4)))
    runs = [{"beta": 0.01, "seed": 0}, {"beta": 0.0, "seed": 0}]
    (root / "finetune" / "stage.json").write_text(json.dumps({"runs": runs}))
    if finetune_done:
        (root / "finetune" / "done.json").write_text(json.dumps({"runs": runs}))
    (root / "finetune" / "metrics.jsonl").write_text("".join(
        json.dumps({"epoch": e, "return": f32(2), "eval_env_steps": [1000 * e] * 2, "nested": {"x": f32(1)[0]}})
        + "\n" for e in range(3)))
    return root


def test_the_published_folder_reads_as_the_source(tmp_path):
    src = _folder(tmp_path / "run")
    written = publish(src, tmp_path / "pub" / "hopper-medium")
    dest = tmp_path / "pub" / "hopper-medium"
    assert sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file()) == sorted(
        ["config.json", "dataset.json", "pretrain/done.json", "pretrain/metrics.jsonl.gz", "finetune/stage.json",
         "finetune/done.json", "finetune/metrics.jsonl.gz"])
    assert set(written) == {p for p in dest.rglob("*") if p.is_file()}
    for stage in ("pretrain", "finetune"):
        assert _f32(read_jsonl(dest / stage / "metrics.jsonl")) == _f32(read_jsonl(src / stage / "metrics.jsonl"))
        assert _f32(stage_rows(dest, stage, "hopper-medium")) == _f32(stage_rows(src, stage, "hopper-medium"))
    text = gzip.decompress((dest / "finetune" / "metrics.jsonl.gz").read_bytes()).decode()
    assert len(text) < 0.85 * len((src / "finetune" / "metrics.jsonl").read_text())  # float32-shortest numbers
    (src / "metrics.csv").unlink()  # table1 reads the source's jsonl, the copy's gz: the same evaluations
    assert _f32(table1.read_evaluations(dest)) == _f32(table1.read_evaluations(src)) != []


def test_packed_metrics_are_deterministic_and_keep_float32_values():
    rows = [{"epoch": 1, "a": [float(np.float32(1 / 3)), float("nan")], "b": 0.1}]
    packed = packed_metrics(rows)
    assert packed == packed_metrics(rows)
    back = json.loads(gzip.decompress(packed))
    assert np.float32(back["a"][0]) == np.float32(1 / 3) and np.isnan(back["a"][1])  # the same float32
    assert json.dumps(back["a"][0]) == "0.33333334"  # written as the shortest decimal of the float32
    assert np.float32(back["b"]) == np.float32(0.1)  # any other float as the float32 nearest to it


def test_refuses_unfinished_or_taken_folders(tmp_path):
    src = _folder(tmp_path / "run", finetune_done=False)
    with pytest.raises(PublishError, match=r"run/finetune: this stage has not finished \(no done.json\)"):
        publish(src, tmp_path / "pub")
    (src / "finetune" / "done.json").write_text(json.dumps({"runs": []}))
    with pytest.raises(PublishError, match="no pretrain/ensemble.msgpack to ship"):
        publish(src, tmp_path / "pub", ensembles=tmp_path / "ens")
    with pytest.raises(PublishError, match="the destination is the source folder"):
        publish(src, src)
    publish(src, tmp_path / "pub")
    (tmp_path / "pub" / "mine.txt").write_text("x")
    with pytest.raises(PublishError, match="pub exists already; pass force to replace it"):
        publish(src, tmp_path / "pub")
    assert (tmp_path / "pub" / "mine.txt").exists()
    publish(src, tmp_path / "pub", force=True)
    assert not (tmp_path / "pub" / "mine.txt").exists() and not list(tmp_path.glob("pub.*"))
    (src / "pretrain" / "done.json").unlink()
    with pytest.raises(PublishError, match="pretraining has not finished"):
        publish(src, tmp_path / "other")
    with pytest.raises(PublishError, match="not a results folder"):
        publish(tmp_path / "nothing", tmp_path / "other")


def test_a_publish_that_fails_leaves_the_published_folder_and_ensemble_as_they_were(tmp_path):
    src, pub, ens = _folder(tmp_path / "run"), tmp_path / "pub", tmp_path / "ens"
    params = {"actor": {"w": np.full((2, 3), 0.5, np.float32)}, "critic": {"w": np.ones(3, np.float32)},
              "target_critic": {"w": np.ones(3, np.float32)}}
    save_params(src / "pretrain" / "ensemble.msgpack", params, {"task": "hopper-medium"})
    written = publish(src, pub, ensembles=ens)
    shipped, meta = load_params(ens / "hopper-medium.msgpack")
    assert ens / "hopper-medium.msgpack" in written and "target_critic" not in shipped
    assert shipped["actor"]["w"].dtype == np.float16 and meta["dtype"] == "float16"
    assert (ens / "hopper-medium.msgpack").read_bytes().startswith(PACKED_MAGIC)  # the shipped form
    before = {p: p.read_bytes() for p in [*pub.rglob("*"), *ens.rglob("*")] if p.is_file()}
    params["critic"]["w"][0] = 1e6  # beyond float16
    save_params(src / "pretrain" / "ensemble.msgpack", params, {"task": "hopper-medium"})
    (src / "config.json").write_text(json.dumps({"task": "hopper-medium", "preset": "changed"}))
    with pytest.raises(PublishError, match="parameters overflow float16"):
        publish(src, pub, ensembles=ens, force=True)
    assert {p: p.read_bytes() for p in [*pub.rglob("*"), *ens.rglob("*")] if p.is_file()} == before
    params["critic"]["w"][0] = 2.0  # an ensemble that ships, beside metrics that cannot be read
    save_params(src / "pretrain" / "ensemble.msgpack", params, {"task": "hopper-medium"})
    with open(src / "finetune" / "metrics.jsonl", "a") as f:
        f.write('{"epoch": 3, "ret\n')
    with pytest.raises(PublishError, match=r"finetune/metrics.jsonl, line 4: not a JSON row \(Unterminated string"):
        publish(src, pub, ensembles=ens, force=True)
    assert {p: p.read_bytes() for p in [*pub.rglob("*"), *ens.rglob("*")] if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ens", "pub", "run"]  # nothing left half-written


@pytest.mark.slow  # a whole (small) run through the CLI, then fine-tuning from its shipped ensemble
def test_ships_the_ensemble_by_task_name_and_fine_tunes_from_it(tmp_path, monkeypatch, capsys):
    base = published_run(tmp_path, "--finetune.betas", "0")
    ens = tmp_path / "ens"
    shipped, full = ens / "hopper-medium.msgpack", tmp_path / "run" / "pretrain" / "ensemble.msgpack"
    assert shipped.stat().st_size < 0.35 * full.stat().st_size  # no target critics, half the bytes per value
    _, p16, meta = pretrain.load_ensemble(shipped)
    _, p32, _ = pretrain.load_ensemble(full)
    assert meta["dtype"] == "float16" and meta["task"] == "hopper-medium" and len(meta["source_sha256"]) == 64
    for a, b in zip(jax.tree.leaves({k: p32[k] for k in ("actor", "critic", "log_alpha")}),
                    jax.tree.leaves({k: p16[k] for k in ("actor", "critic", "log_alpha")}), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert b.dtype == np.float32
        np.testing.assert_allclose(b, a, rtol=2.0**-11, atol=2.0**-25)
    monkeypatch.setenv(ENV_VAR, str(ens))
    rc, cap = run(["finetune", *base, "--ensemble", "hopper-medium", "--out", str(tmp_path / "again")], capsys)
    assert rc == 0, cap.err
    rows = read_jsonl(tmp_path / "again" / "finetune" / "metrics.jsonl")
    assert rows and all(np.isfinite(r["return"]).all() for r in rows if "return" in r)
