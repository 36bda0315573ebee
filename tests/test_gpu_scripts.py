"""The device-side shell scripts: table1.sh's carry handling (a finished pretraining stage that
travelled without its ensemble gets it back from the checkout's record, with done.json's
mtime; a fresh clone's missing folder is rebuilt from the record), detach.sh (a job that
outlives the call that started it) and warp_install.sh (pieces joined only when all came)."""

import os
import shutil
import subprocess
import tarfile

import pytest
from scripts import ROOT

pytestmark = pytest.mark.skipif(not all(shutil.which(t) for t in ("bash", "flock", "timeout", "tar", "setsid")),
                                reason="the scripts need bash, flock, timeout, tar and setsid")


def _run_table1(tmp_path, tasks, records: dict[str, bytes]):
    """A checkout-like folder with `records` (task -> ensemble bytes) under experiments/results,
    a carried runs.tgz whose tasks have finished pretraining stages without ensembles, and a
    python3 that does nothing; returns (runs folder, the script's stderr)."""
    work, stage = tmp_path / "checkout", tmp_path / "stage"
    for task, blob in records.items():
        rec = work / "experiments" / "results" / "lease-x" / task
        rec.mkdir(parents=True)
        (rec / "ensemble.msgpack").write_bytes(blob)
    for task in tasks:
        pre = stage / task / "paper" / "pretrain"
        pre.mkdir(parents=True)
        (pre / "stage.json").write_text('{"fingerprint": "f"}')
        (pre / "done.json").write_text('{"fingerprint": "f"}')
        os.utime(pre / "done.json", (1_700_000_000, 1_700_000_000))
    (work / ".runs").mkdir(parents=True)
    with tarfile.open(work / ".runs" / "runs.tgz", "w:gz") as tar:
        for task in tasks:
            tar.add(stage / task, arcname=task)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").write_text("#!/bin/sh\nexit 0\n")
    (bin_dir / "python3").chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "UPQ_JAX_RUNS": str(tmp_path / "runs"),
           "UPQ_JAX_CARRY": ".runs"}
    proc = subprocess.run(["bash", str(ROOT / "experiments" / "gpu" / "table1.sh"), str(tmp_path / "out"), "5",
                           *tasks], cwd=work, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return tmp_path / "runs", proc.stderr


def test_a_finished_stage_gets_its_ensemble_back_from_the_record(tmp_path):
    runs, _ = _run_table1(tmp_path, ["hopper-medium"], {"hopper-medium": b"ENSEMBLE", "walker2d-medium": b"OTHER"})
    pre = runs / "hopper-medium" / "paper" / "pretrain"
    assert (pre / "ensemble.msgpack").read_bytes() == b"ENSEMBLE"
    # the fine-tuning fingerprint includes the file's mtime: the same in every lease
    assert os.stat(pre / "ensemble.msgpack").st_mtime == os.stat(pre / "done.json").st_mtime == 1_700_000_000


def test_a_fresh_clone_rebuilds_a_finished_stage_from_its_record(tmp_path):
    """No .runs/ at all: the task's folder is rebuilt from the record (config, dataset, the
    pretraining's done.json with the stage fingerprint it carries, the ensemble)."""
    import json

    work, runs = tmp_path / "checkout", tmp_path / "runs"
    rec = work / "experiments" / "results" / "lease-x" / "hopper-medium"
    rec.mkdir(parents=True)
    (rec / "ensemble.msgpack").write_bytes(b"ENSEMBLE")
    (rec / "config.json").write_text('{"task": "hopper-medium", "preset": "paper"}')
    (rec / "dataset.json").write_text('{"return_mean": 1.5}')
    (rec / "pretrain_done.json").write_text(json.dumps({"fingerprint": "8c828dbf41ece2fa", "final_eval": {}}, indent=2))
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").write_text("#!/bin/sh\nexit 0\n")
    (bin_dir / "python3").chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "UPQ_JAX_RUNS": str(runs), "UPQ_JAX_CARRY": ".runs"}
    proc = subprocess.run(["bash", str(ROOT / "experiments" / "gpu" / "table1.sh"), str(tmp_path / "out"), "5",
                           "hopper-medium", "walker2d-medium"], cwd=work, env=env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    f = runs / "hopper-medium" / "paper"
    assert json.loads((f / "pretrain" / "stage.json").read_text()) == {"fingerprint": "8c828dbf41ece2fa"}
    assert (f / "pretrain" / "done.json").read_text() == (rec / "pretrain_done.json").read_text()
    assert (f / "config.json").read_text() == (rec / "config.json").read_text() and (f / "dataset.json").exists()
    assert (f / "pretrain" / "ensemble.msgpack").read_bytes() == b"ENSEMBLE"
    assert os.stat(f / "pretrain" / "ensemble.msgpack").st_mtime == os.stat(f / "pretrain" / "done.json").st_mtime
    assert "hopper-medium: finished pretraining rebuilt from" in proc.stdout
    assert not (runs / "walker2d-medium").exists()  # no record: nothing made up


def test_a_finished_stage_without_any_record_is_reported(tmp_path):
    runs, err = _run_table1(tmp_path, ["hopper-medium"], {"walker2d-medium": b"OTHER"})
    assert not (runs / "hopper-medium" / "paper" / "pretrain" / "ensemble.msgpack").exists()
    assert "hopper-medium: pretraining is done but its ensemble.msgpack is missing" in err


def _detach(tmp_path, *args, timeout=60):
    return subprocess.run(["bash", str(ROOT / "experiments" / "gpu" / "detach.sh"), *args], capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "UPQ_JAX_DETACH_DIR": str(tmp_path)})


def test_detached_job_outlives_its_starter_and_reports_its_status(tmp_path):
    flag = tmp_path / "flag"
    job = f"echo working; while [ ! -e {flag} ]; do sleep 0.1; done; exit 7"
    start = _detach(tmp_path, "start", "job", "bash", "-c", job)
    assert start.returncode == 0 and "job started" in start.stdout  # the starter has returned
    assert _detach(tmp_path, "start", "job", "true").returncode == 2  # one job of a name at a time
    running = _detach(tmp_path, "wait", "job", "1")
    assert running.returncode == 3 and "working" in running.stdout and "still running" in running.stdout
    flag.touch()
    done = _detach(tmp_path, "wait", "job", "30")
    assert done.returncode == 0 and "ended with status 7" in done.stdout
    assert (tmp_path / "job" / "status").read_text().strip() == "7"
    assert _detach(tmp_path, "wait", "nothing", "1").returncode == 2


def test_warp_pieces_are_joined_only_when_all_came(tmp_path):
    """warp_install.sh refuses a partial set of pieces, then joins the set and unpacks it."""
    if not shutil.which("xz"):
        pytest.skip("needs xz")
    pkg = tmp_path / "src" / "warp"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("__version__ = '0.0-test'\n")
    parts = tmp_path / "parts"
    parts.mkdir()
    subprocess.run(f"tar -C {tmp_path / 'src'} -cf - warp | xz | split -b 60 -d -a 2 - "
                   f"{parts}/warp-gpu.tar.xz.part-", shell=True, check=True)
    pieces = sorted(parts.iterdir())
    assert len(pieces) >= 2
    env = {**os.environ, "UPQ_JAX_WARP_PARTS": str(parts), "UPQ_JAX_SITE": str(tmp_path / "site"),
           "PYTHONPATH": str(tmp_path / "site")}
    run = lambda n: subprocess.run(["bash", str(ROOT / "experiments" / "gpu" / "warp_install.sh"), str(n)],  # noqa: E731
                                   capture_output=True, text=True, env=env)
    proc = run(len(pieces) + 1)
    assert proc.returncode == 2 and f"{len(pieces)} of {len(pieces) + 1} pieces" in proc.stderr
    proc = run(len(pieces))
    assert proc.returncode == 0, proc.stderr
    assert "warp 0.0-test" in proc.stdout
