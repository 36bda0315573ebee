"""The README: its API example runs as written, and the page stays short."""

import re
from pathlib import Path

import pytest


@pytest.mark.slow  # the example's 256-wide nets, one update and a 4-run sweep
def test_readme_api_example_runs(capsys):
    text = (Path(__file__).parents[1] / "README.md").read_text()
    section = text.split("## Using the jitted pieces from your own JAX code", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
    assert capsys.readouterr().out.strip() == "(4,)"


def test_readme_stays_a_short_page():
    size = len((Path(__file__).parents[1] / "README.md").read_bytes())
    assert size <= 12_000, f"README.md is {size} bytes; keep it under 12,000 (details belong in docs/)"
