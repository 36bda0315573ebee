"""experiments/benchmarks/row.py: a whole row timed in a fresh process, its stages' times and
precisions read from the results folder, published on request; and what it refuses."""

import json
import subprocess
import sys

import pytest
from cli_runs import write_random_hopper
from scripts import ROOT, load_script

row = load_script("experiments/benchmarks/row.py", "row_bench")


@pytest.mark.slow  # one tiny row (test preset) through the CLI in a subprocess
def test_a_tiny_row_is_timed_recorded_and_published(tmp_path):
    data = write_random_hopper(tmp_path / "hopper_medium-v2.hdf5")
    out, results = tmp_path / "row.json", tmp_path / "res" / "hopper-medium"
    pub, ens = tmp_path / "pub", tmp_path / "ens"
    cmd = [sys.executable, str(ROOT / "experiments/benchmarks/row.py"), str(out), "--preset", "test",
           "--results", str(results), "--publish", str(pub), "--ensembles", str(ens), "--",
           "--data.dataset", str(data)]
    subprocess.run(cmd, check=True, cwd=tmp_path)
    rec = json.loads(out.read_text())
    config = json.loads((results / "config.json").read_text())
    assert rec["bench"] == "row" and rec["task"] == "hopper-medium" and rec["preset"] == "test"
    assert rec["pretrain_precision"] == config["pretrain"]["precision"]
    assert rec["finetune_precision"] == config["finetune"]["precision"]
    metrics = [json.loads(x) for x in (results / "pretrain" / "metrics.jsonl").read_text().splitlines()]
    done = json.loads((results / "finetune" / "done.json").read_text())
    assert rec["pretrain_s"] == metrics[-1]["wall_s"] and rec["finetune_s"] == done["wall_s"]
    assert rec["wall_s"] > rec["pretrain_s"] + rec["finetune_s"] > 0  # the whole command holds both stages
    assert rec["published"] == str(pub) and (pub / "finetune" / "done.json").is_file()
    assert (ens / "hopper-medium.msgpack").is_file() and (pub / "summary.json").is_file()


def test_an_existing_results_folder_is_refused(tmp_path, capsys):
    (tmp_path / "taken").mkdir()
    with pytest.raises(SystemExit) as e:
        row.main([str(tmp_path / "row.json"), "--results", str(tmp_path / "taken")])
    assert e.value.code == 2
    assert "--results " + str(tmp_path / "taken") + " exists" in capsys.readouterr().err.strip().splitlines()[-1]
    assert not (tmp_path / "row.json").exists()


def test_a_failed_run_writes_no_record(tmp_path, capsys):
    rc = row.main([str(tmp_path / "row.json"), "--results", str(tmp_path / "r"), "--preset", "no-such-preset"])
    assert rc != 0 and not (tmp_path / "row.json").exists()
    assert "exited with" in capsys.readouterr().err
