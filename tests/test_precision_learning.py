"""experiments/benchmarks/precision_learning.py: the seed-spread test of two precisions' runs, against
numpy written out, and the whole script on two tiny pretraining runs."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scripts import ROOT, load_script

pl = load_script("experiments/benchmarks/precision_learning.py", "precision_learning")


def test_within_spread_is_the_welch_two_standard_error_test():
    a, b = [10.0, 12.0, 11.0, 13.0], [11.5, 12.5, 14.0, 13.0]
    t = pl.within_spread(a, b)
    se = np.sqrt(np.var(a, ddof=1) / 4 + np.var(b, ddof=1) / 4)
    assert t["diff"] == pytest.approx(np.mean(b) - np.mean(a)) and t["se"] == pytest.approx(se)
    assert t["within"] == (abs(np.mean(b) - np.mean(a)) <= 2 * se)
    assert t["within"]
    assert not pl.within_spread(a, [x + 10 for x in b])["within"]  # far outside the seeds' spread


def _run(precision, wall, returns, q_shift):
    epochs = [10, 20, 30]
    return {"precision": precision, "wall_s": wall, "return_agents": returns,
            "curves": {"epoch": epochs, **{k: [[e + q_shift + s for s in (0.0, 1.0, 2.0, 3.0)] for e in epochs]
                                            for k in pl.CURVES}}}


def test_compare_reports_the_speedup_and_which_epochs_part():
    base = _run("default", 600.0, [100.0, 110.0, 105.0, 95.0], 0.0)
    same = pl.compare(base, _run("bfloat16", 400.0, [101.0, 108.0, 104.0, 99.0], 0.1))
    assert same["speedup"] == pytest.approx(1.5) and same["final_return"]["within"]
    assert all(same[k]["epochs_compared"] == 3 and same[k]["within_fraction"] == 1.0 for k in pl.CURVES)
    apart = pl.compare(base, _run("bfloat16", 400.0, [10.0, 12.0, 11.0, 9.0], 50.0))
    assert not apart["final_return"]["within"]
    assert all(apart[k]["within_fraction"] == 0.0 and apart[k]["last"]["diff"] == 50.0 for k in pl.CURVES)


@pytest.mark.slow
def test_the_script_runs_both_precisions_and_records_them(tmp_path):
    out = tmp_path / "pl.json"
    cmd = [sys.executable, str(ROOT / "experiments/benchmarks/precision_learning.py"), str(out),
           "--task", "hopper-medium", "--work", str(tmp_path / "work"), "--preset", "test", "--every", "1"]
    subprocess.run(cmd, check=True, cwd=tmp_path)
    rec = json.loads(out.read_text())
    assert [r["precision"] for r in rec["runs"]] == ["default", "bfloat16"]
    assert all(len(r["return_agents"]) == r["agents"] and r["wall_s"] > 0 for r in rec["runs"])
    (c,) = rec["comparisons"]
    assert c["baseline"] == "default" and c["precision"] == "bfloat16"
    assert all(c[k]["epochs_compared"] == len(rec["runs"][0]["curves"]["epoch"]) for k in pl.CURVES)
    # a second call reuses the finished folders (the pipeline skips their stage) and writes the same runs
    subprocess.run(cmd, check=True, cwd=tmp_path)
    again = json.loads(out.read_text())
    assert [r["wall_s"] for r in again["runs"]] == [r["wall_s"] for r in rec["runs"]]


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    for bad, named in ((["--precisions", "default"], "--precisions default: give two or more distinct"),
                       (["--precisions", "default", "fp8"], "--precisions default fp8"),
                       (["--precisions", "bfloat16", "bfloat16"], "--precisions bfloat16 bfloat16"),
                       (["--every", "0"], "--every 0: must be at least 1")):
        with pytest.raises(SystemExit) as e:
            pl.main([str(tmp_path / "x.json"), *bad])
        assert e.value.code == 2 and named in capsys.readouterr().err.strip().splitlines()[-1]
    assert not (tmp_path / "x.json").exists()
