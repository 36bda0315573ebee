"""experiments/cql_settings.py: pretraining variants side by side, summarised per agent; and what
it refuses."""

import json

import h5py
import numpy as np
import pytest
from cli_runs import run, write_random_hopper
from scripts import load_script

from upq_jax.checkpoint import read_jsonl
from upq_jax.training.pretrain import q_bound

settings = load_script("experiments/cql_settings.py", "cql_settings")


def test_existing_folders_are_summarised_per_agent_with_the_bound_of_their_data(tmp_path, capsys):
    data = write_random_hopper(tmp_path / "hopper_medium-v2.hdf5")
    folder = tmp_path / "r"
    rc, cap = run(["pretrain", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(data),
                   "--no-progress", "--out", str(folder)], capsys)
    assert rc == 0, cap.err
    out = tmp_path / "rec.json"
    assert settings.main([str(out), "--task", "hopper-medium", "--from", f"a={folder}", "--ran-on", "here"]) == 0
    rec = json.loads(out.read_text())
    assert rec["bench"] == "cql_settings" and rec["summarised_from_folders"] and rec["ran_on"] == "here"
    v, rows = rec["variants"]["a"], read_jsonl(folder / "pretrain" / "metrics.jsonl")
    assert v["epochs_done"] == rows[-1]["epoch"] == 2
    assert v["epoch_s_median"] == rows[1]["wall_s"] - rows[0]["wall_s"]  # epoch 2's (epoch 1 compiles)
    q = np.array([r["q_data"] for r in rows])
    np.testing.assert_allclose(v["q_data_absmax"], np.abs(q).max(axis=0))
    assert v["q_data_every10"] == {"2": rows[-1]["q_data"]}  # the last epoch's, as no 10th came
    assert set(v["returns"]) == {str(r["epoch"]) for r in rows if "return_ensemble" in r} != set()
    with h5py.File(data) as f:
        assert v["q_bound"] == pytest.approx(q_bound(np.asarray(f["rewards"]), 0.99, 2.0))
    assert v["first_epoch_past_bound"] is None and v["devices"][0]["first_epoch"] == 1


@pytest.mark.slow  # two tiny pretrainings (test preset) at once, each in its own process
def test_variants_run_side_by_side_and_a_stopped_one_is_recorded(tmp_path):
    data = write_random_hopper(tmp_path / "hopper_medium-v2.hdf5")
    out, work = tmp_path / "rec.json", tmp_path / "work"
    common = f"--data.dataset {data}"
    assert settings.main([str(out), "--task", "hopper-medium", "--preset", "test", "--epochs", "3", "--work",
                          str(work), "--variant", f"plain={common}",
                          "--variant", f"bad={common} --pretrain.num-random 0"]) == 0
    rec = json.loads(out.read_text())["variants"]
    assert rec["plain"]["returncode"] == 0 and rec["plain"]["epochs_done"] == 3
    assert rec["bad"]["returncode"] == 2 and rec["bad"]["epochs_done"] == 0
    assert rec["bad"]["last_line"] == "error: --pretrain.num-random must be >= 1, got 0"
    assert rec["plain"]["pretrain"]["epochs"] == 3 and len(rec["plain"]["q_data_absmax"]) == 2


def test_it_asks_for_variants_or_folders_and_refuses_a_taken_work_folder(tmp_path, capsys):
    with pytest.raises(SystemExit):
        settings.main([str(tmp_path / "r.json")])
    assert "give --variant NAME=OPTIONS" in capsys.readouterr().err
    (tmp_path / "w" / "a").mkdir(parents=True)
    with pytest.raises(SystemExit, match="exists; give a new --work folder"):
        settings.main([str(tmp_path / "r.json"), "--work", str(tmp_path / "w"), "--variant", "a="])


def test_the_dataset_is_made_once_before_the_variants_unless_each_names_its_own(tmp_path, monkeypatch):
    calls, started = [], []

    class Proc:
        def __init__(self, cmd, stdout, **kw):
            started.append(cmd)
            stdout.write("done\n" if not cmd[cmd.index("--out") + 1].endswith("a") else  # a stopped run's line
                         "error: pretrain: agent 2's mean Q ... in epoch 87 (update steps 86001-87000); last ...\n")

        def wait(self):
            return 0

    monkeypatch.setattr(settings.subprocess, "run", lambda cmd, check: calls.append(cmd))
    monkeypatch.setattr(settings.subprocess, "Popen", Proc)
    ended = settings.run_variants("hopper-medium", "test", 2, {"a": [], "b": ["--pretrain.seed", "1"]}, tmp_path)
    assert [c[1:] for c in calls] == [["-m", "upq_jax", "data", "hopper-medium"]] and len(started) == 2
    assert ended["b"]["returncode"] == 0 and ended["b"]["last_line"] == "done"
    assert ended["a"]["stopped_in_epoch"] == 87 and ended["b"]["stopped_in_epoch"] is None
    assert ended["b"]["command"][-2:] == ["--pretrain.seed", "1"]
    calls.clear()
    settings.run_variants("hopper-medium", "test", 2, {"c": ["--data.dataset", "x.hdf5"]}, tmp_path)
    assert calls == []


def test_an_epochs_wall_time_leaves_out_the_first_compiling_one(tmp_path):
    rows = [{"epoch": e, "q_data": [1.0, 2.0], "wall_s": w} for e, w in ((1, 30.0), (2, 31.0), (3, 31.5), (4, 32.5))]
    (tmp_path / "pretrain").mkdir()
    (tmp_path / "pretrain" / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert settings.summarise(tmp_path)["epoch_s_median"] == 1.0  # epochs 2-4: 1.0, 0.5, 1.0
