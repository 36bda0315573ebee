"""experiments/train_behaviour.py, tiny settings on the CPU: the full selection writes medium,
expert and replay policies; --expert-only writes the expert alone (and its running best)."""

import subprocess
import sys

import pytest
from scripts import ROOT

from upq_jax.data.policies import load_policy

TINY = ["--env", "hopper", "--minutes", "5", "--max-env-steps", "240", "--seeds", "2", "--num-envs", "2",
        "--env-steps", "20", "--updates", "5", "--batch", "16", "--hidden", "8", "8", "--capacity", "500",
        "--nthread", "1", "--eval-every", "1", "--snapshot-every", "1", "--eval-episodes", "1",
        "--final-episodes", "1", "--expert-candidates", "2", "--medium-score", "1e9"]


def _train(out, *extra):
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "train_behaviour.py"), *TINY, "--out", str(out),
                           *extra], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@pytest.mark.slow
def test_full_selection_and_expert_only(tmp_path):
    _train(tmp_path / "full")
    assert sorted(p.name for p in (tmp_path / "full").glob("*.msgpack")) == [
        "hopper-expert.msgpack", "hopper-medium.msgpack", "hopper-replay.msgpack"]
    _, _, meta = load_policy("hopper", "replay", tmp_path / "full")
    assert meta["snapshot_steps"][0] == 0 and meta["final_steps"] <= 240  # 6 epochs of 2 x 20 steps

    _train(tmp_path / "expert", "--expert-only")
    assert [p.name for p in (tmp_path / "expert").glob("*.msgpack")] == ["hopper-expert.msgpack"]
    _, _, meta = load_policy("hopper", "expert", tmp_path / "expert")
    assert 0 < meta["env_steps"] <= 240 and meta["seed"] in (0, 1)
    _, _, running = load_policy("hopper", "expert", tmp_path / "expert" / "running")
    assert "not re-evaluated" in running["note"] and running["env_steps"] <= 240
