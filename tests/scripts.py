"""The repository's scripts under experiments/ (not a package), imported as modules for tests."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).parents[1]


def load_script(relpath: str, name: str):
    """Import ``ROOT / relpath`` as module `name`."""
    spec = importlib.util.spec_from_file_location(name, ROOT / relpath)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
