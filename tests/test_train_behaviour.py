"""experiments/train_behaviour.py, tiny settings on the CPU: the medium selection writes the medium
policy and the replay record (which re-simulates to the run's buffer); --expert writes the expert."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scripts import ROOT

from upq_jax.data import episode_returns_from_rows
from upq_jax.data.policies import load_policy
from upq_jax.data.replay_record import load_record, resimulate

TINY = ["--env", "hopper", "--steps", "90", "--epoch-steps", "30", "--seeds", "2", "--batch", "16",
        "--hidden", "8", "8", "--snapshot-every", "1", "--eval-every", "1", "--eval-episodes", "1",
        "--medium-episodes", "2", "--final-episodes", "2", "--expert-candidates", "2", "--seed", "3"]
SEED_BASE = 3


def _train(out, *extra):
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "train_behaviour.py"), *TINY, "--out", str(out),
                           "--log", str(out / "log.jsonl"), *extra], capture_output=True, text=True, timeout=900,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_medium_selection_and_expert(tmp_path):
    log = _train(tmp_path / "m")
    summary = log[-1]["summary"]
    assert [r["env_steps"] for r in log[:-1]] == [30, 60, 90] and "eta_s" in log[0]
    # the seed whose buffer return is closest to D4RL's 467.30; the medium candidate closest to 1422.06
    means = summary["buffer_return_means"]
    assert summary["seed"] == int(np.argmin([abs(m - 467.30) for m in means]))
    cands = summary["candidates"]
    assert [c["env_steps"] for c in cands] == [60, 90]  # snapshots at steps in [N/2, N]
    best = min(cands, key=lambda c: abs(c["sampled_return"] - 1422.06))
    assert summary["medium_steps"] == best["env_steps"]
    _, _, meta = load_policy("hopper", "medium", tmp_path / "m")
    assert meta["env_steps"] == best["env_steps"] and meta["seed"] == summary["seed"]
    assert meta["seed_base"] == summary["seed_base"] == SEED_BASE
    rec = load_record(tmp_path / "m" / "hopper-replay.npz")
    assert rec.steps == 90 and rec.meta["seed"] == summary["seed"]
    rows = resimulate(rec)  # checks the record's sha256 of the run's own buffer
    got = episode_returns_from_rows(rows["rewards"], rows["terminals"], rows["timeouts"]).mean()
    np.testing.assert_allclose(got, means[summary["seed"]], rtol=1e-6)

    log = _train(tmp_path / "x", "--expert")
    assert sorted(p.name for p in (tmp_path / "x").glob("*.msgpack")) == ["hopper-expert.msgpack"]
    _, _, meta = load_policy("hopper", "expert", tmp_path / "x")
    assert meta["env_steps"] in (30, 60, 90) and meta["eval_return"] == log[-1]["summary"]["expert_return"]


def test_bad_arguments_exit_with_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "train_behaviour.py"), "--env", "hopper",
                           "--expert"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode == 2 and last.endswith("--expert needs --steps (e.g. 1000000)"), proc.stderr
