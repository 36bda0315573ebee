"""experiments/benchmarks/eval_overlap_ab.py: the two codes' pretraining runs side by side, their
times read from the metrics, their evaluations compared; and what it refuses."""

import json
import subprocess
import sys

import pytest
from cli_runs import write_random_hopper
from scripts import ROOT, load_script

ab = load_script("experiments/benchmarks/eval_overlap_ab.py", "eval_overlap_ab")


def test_the_epochs_an_evaluation_ran_beside_are_told_apart(tmp_path):
    rows = [{"epoch": e, "wall_s": float(e) + (0.5 if e in (3, 5) else 0.0) + (0.5 if e > 5 else 0.0) + (
        0.5 if e > 3 else 0.0), **({"return_agents": [1.0], "return_ensemble": 2.0} if e in (2, 4, 6) else {})}
        for e in range(1, 7)]
    (tmp_path / "pretrain").mkdir()
    (tmp_path / "pretrain" / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    s = ab.summarise(tmp_path, eval_every=2)
    assert s["wall_s"] == rows[-1]["wall_s"] and s["after_first_s"] == rows[-1]["wall_s"] - rows[0]["wall_s"]
    assert s["median_epoch_s_with_evaluation"] == 1.5  # epochs 3 and 5: beside the evaluations after 2 and 4
    assert s["median_epoch_s_without"] == 1.0 and [e["epoch"] for e in s["evaluations"]] == [2, 4, 6]


@pytest.mark.slow  # two tiny pretraining runs through the CLI
def test_the_script_runs_both_codes_and_records_the_same_evaluations(tmp_path):
    data = write_random_hopper(tmp_path / "hopper_medium-v2.hdf5")
    out = tmp_path / "ab.json"
    cmd = [sys.executable, str(ROOT / "experiments/benchmarks/eval_overlap_ab.py"), str(out), "--baseline", str(ROOT),
           "--work", str(tmp_path / "work"), "--preset", "test", "--epochs", "4", "--eval-every", "2", "--",
           "--data.dataset", str(data)]
    subprocess.run(cmd, check=True, cwd=tmp_path)
    rec = json.loads(out.read_text())
    assert rec["same_evaluations"] and set(rec["runs"]) == {"current", "baseline"}
    assert [e["epoch"] for e in rec["runs"]["current"]["evaluations"]] == [2, 4]
    assert rec["speedup_after_first"] > 0


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    (tmp_path / "work" / "current").mkdir(parents=True)
    for bad, named in ((["--baseline", str(tmp_path)], "no upq_jax package in it"),
                       (["--baseline", str(ROOT), "--epochs", "3", "--eval-every", "2"], "--epochs 3 --eval-every 2"),
                       (["--baseline", str(ROOT), "--work", str(tmp_path / "work")], "exists; give a new --work")):
        with pytest.raises(SystemExit) as e:
            ab.main([str(tmp_path / "x.json"), *bad])
        assert e.value.code == 2 and named in capsys.readouterr().err.strip().splitlines()[-1]
    assert not (tmp_path / "x.json").exists()
