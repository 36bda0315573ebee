"""experiments/benchmarks/ckpt_background_ab.py: both checkpoint writes timed beside an epoch, the
background one restored and compared, the record written; and the arguments it refuses."""

import json

import pytest
from scripts import load_script

ab = load_script("experiments/benchmarks/ckpt_background_ab.py", "ckpt_background_ab")


@pytest.mark.slow  # compiles a small sweep's epoch
def test_the_script_times_both_writes_and_records_them(tmp_path):
    out = tmp_path / "ab.json"
    assert ab.main([str(out), "--runs", "2", "--steps", "20", "--rounds", "2", "--small"]) == 0
    r = json.loads(out.read_text())
    assert r["bench"] == "ckpt_background_ab" and r["runs"] == 2 and r["small"] is True and r["state_mib"] > 0
    assert set(r["all_s"]) == {"alone", "sync_save", "sync_epoch", "background_save", "background_epoch",
                               "background_wait"} and all(len(v) == 2 for v in r["all_s"].values())
    assert r["before_s"] == pytest.approx(r["median_s"]["sync_save"] + r["median_s"]["sync_epoch"])


@pytest.mark.parametrize("bad", [["--runs", "0"], ["--steps", "7"], ["--rounds", "0"]])
def test_bad_arguments_are_refused_in_one_line(tmp_path, bad, capsys):
    with pytest.raises(SystemExit) as e:
        ab.main([str(tmp_path / "ab.json"), *bad])
    assert e.value.code == 2 and "must be positive" in capsys.readouterr().err
