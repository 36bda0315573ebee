"""mujoco and mujoco-mjx must come from the same release: MJX reads the MjModel fields of its
own version, so a mismatched pair fails at the first model (e.g. mjx 3.17 on mujoco 4.1:
"'MjModel' object has no attribute 'geom_solmix'"). This says so in one line instead."""

from __future__ import annotations

import importlib.metadata


class MjxVersionError(ImportError):
    """The installed mujoco-mjx does not match the installed mujoco."""


def version_mismatch(mujoco_version: str, mjx_version: str) -> str | None:
    """Why this mujoco / mujoco-mjx pair cannot work together (one line), or None when they share
    their major.minor version."""
    minor = lambda v: tuple(v.split(".")[:2])  # noqa: E731
    if minor(mujoco_version) == minor(mjx_version):
        return None
    return (f"mujoco-mjx {mjx_version} does not match mujoco {mujoco_version} (they must share their "
            f"major.minor version): pip install 'mujoco-mjx=={mujoco_version}', or install from requirements.lock")


def installed_versions() -> tuple[str, str]:
    """(mujoco, mujoco-mjx) as installed."""
    return importlib.metadata.version("mujoco"), importlib.metadata.version("mujoco-mjx")
