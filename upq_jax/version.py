"""The package version (pyproject.toml's, checked by a test) and the commit of the code running."""

from __future__ import annotations

import os
import subprocess

__version__ = "0.1.0"

# Tracked paths that runs write (published results and pretrained ensembles), not source.
RESULTS_PATHS = ("experiments/results", "upq_jax/assets/ensembles")


def source_commit(mark_dirty: bool = False) -> str | None:
    """The short commit of the git checkout this package runs from (None outside one, e.g.
    installed into site-packages, even inside another repository, or where git is missing);
    `mark_dirty` appends "+dirty" when tracked files differ from it, the published results and
    ensembles aside (`RESULTS_PATHS`: a run that publishes into its own checkout changes them, not
    the code that ran)."""
    here = os.path.dirname(os.path.abspath(__file__))

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    if top is None or os.path.realpath(top) != os.path.realpath(os.path.dirname(here)):
        return None  # not the checkout whose root holds this package
    commit = git("rev-parse", "--short", "HEAD")
    if commit and mark_dirty and git("status", "--porcelain", "--untracked-files=no", "--", ":/",
                                  *(f":(top,exclude){p}" for p in RESULTS_PATHS)):
        commit += "+dirty"
    return commit or None
