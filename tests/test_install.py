"""The installation: mujoco and mujoco-mjx of one release, and a one-line error when they are not."""

import subprocess
import sys

import pytest

from upq_jax.envs.versions import installed_versions, version_mismatch


def test_installed_mujoco_and_mjx_agree():
    mujoco, mjx = installed_versions()
    problem = version_mismatch(mujoco, mjx)
    assert problem is None, problem


@pytest.mark.parametrize(("mujoco", "mjx", "ok"), [
    ("4.1.0", "4.1.0", True), ("4.1.2", "4.1.0", True), ("4.1.0", "3.17.0", False), ("4.2.0", "4.1.0", False),
])
def test_version_rule(mujoco, mjx, ok):
    problem = version_mismatch(mujoco, mjx)
    assert (problem is None) == ok
    if not ok:
        assert problem == (f"mujoco-mjx {mjx} does not match mujoco {mujoco} (they must share their major.minor "
                           f"version): pip install 'mujoco-mjx=={mujoco}', or install from requirements.lock")


def test_a_mismatched_pair_fails_make_env_in_one_line():
    """With mujoco-mjx 3.17 beside mujoco 4.1 (faked), the mjx backend refuses at import with the rule's line."""
    code = ("import importlib.metadata as m; real = m.version; "
            "m.version = lambda n: '3.17.0' if n == 'mujoco-mjx' else real(n); "
            "from upq_jax.envs import make_env\n"
            "try:\n    make_env('hopper', 'mjx')\nexcept ImportError as e:\n    print(e)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    line = out.stdout.strip()
    assert "\n" not in line and line.startswith("mujoco-mjx 3.17.0 does not match mujoco "), line
