"""The package's layers: no import cycle, and each module imports only from its own floor or below.

Floors (docs/implementation.md, "Package layout"):
0 primitives (types, pytree, networks, distributions, optim, checkpoint, paper, version, cache)
1 envs · 2 data · 3 ensemble, replay · 4 algorithms (upq, sac, cql) · 5 training ·
6 the product (pipeline, bench, logging, cli, config, the package's own __init__).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1] / "upq_jax"

FLOORS = [  # (module prefix, floor); the longest matching prefix wins
    ("upq_jax.types", 0), ("upq_jax.pytree", 0), ("upq_jax.networks", 0), ("upq_jax.distributions", 0),
    ("upq_jax.optim", 0), ("upq_jax.checkpoint", 0), ("upq_jax.paper", 0), ("upq_jax.version", 0),
    ("upq_jax.compile_cache", 0),
    ("upq_jax.envs", 1),
    ("upq_jax.data", 2),
    ("upq_jax.agents.ensemble", 3), ("upq_jax.agents.checks", 3), ("upq_jax.replay", 3),
    ("upq_jax.agents", 4),
    ("upq_jax.training", 5),
    ("upq_jax.pipeline", 6), ("upq_jax.bench", 6), ("upq_jax.logging", 6), ("upq_jax.tracking", 6), ("upq_jax.cli", 6),
    ("upq_jax.config", 6), ("upq_jax.__main__", 6), ("upq_jax", 6),
]


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in ROOT.rglob("*.py")}


def floor(module: str) -> int:
    return max(((len(prefix), f) for prefix, f in FLOORS if module == prefix or module.startswith(prefix + ".")),
               default=(0, 6))[1]


def imports(module: str) -> set[str]:
    """Every upq_jax module `module` imports (at any depth of its code), resolved to modules."""
    out = set()
    for node in ast.walk(ast.parse(MODULES[module].read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("upq_jax")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("upq_jax"):
            for a in node.names:  # `from pkg import submodule` is an edge to the submodule
                sub = f"{node.module}.{a.name}"
                out.add(sub if sub in MODULES else node.module)
    return {m for m in out if m in MODULES and m != module}


GRAPH = {m: imports(m) for m in MODULES}


def test_every_module_has_a_floor():
    assert "upq_jax.agents.upq" in MODULES and floor("upq_jax.agents.upq") == 4
    assert floor("upq_jax.agents.ensemble") == 3 and floor("upq_jax.data.generate.rollout") == 2


def test_imports_go_down_the_floors():
    upward = sorted(f"{m} (floor {floor(m)}) imports {d} (floor {floor(d)})"
                    for m, deps in GRAPH.items() for d in deps
                    if floor(d) > floor(m) and m != "upq_jax")
    assert not upward, "\n".join(upward)


def test_no_import_cycle():
    seen, on_path, cycles = set(), [], []

    def visit(m):
        if m in on_path:
            cycles.append(" -> ".join(on_path[on_path.index(m):] + [m]))
            return
        if m in seen:
            return
        seen.add(m)
        on_path.append(m)
        for d in sorted(GRAPH[m]):
            if d != "upq_jax":  # every module is inside the package; its __init__ is the product floor
                visit(d)
        on_path.pop()

    for m in sorted(GRAPH):
        visit(m)
    assert not cycles, "\n".join(cycles)


def test_the_checks_see_a_cycle_and_an_upward_import(monkeypatch):
    """The two checks above fail when the graph has what they look for."""
    fake = {"upq_jax.envs.core": {"upq_jax.agents.upq"}, "upq_jax.agents.upq": {"upq_jax.envs.core"}}
    monkeypatch.setattr(sys.modules[__name__], "GRAPH", fake)
    try:
        test_no_import_cycle()
    except AssertionError as e:
        assert "upq_jax.agents.upq -> upq_jax.envs.core -> upq_jax.agents.upq" in str(e)
    else:
        raise AssertionError("a cycle went unseen")
    try:
        test_imports_go_down_the_floors()
    except AssertionError as e:
        assert "upq_jax.envs.core (floor 1) imports upq_jax.agents.upq (floor 4)" in str(e)
    else:
        raise AssertionError("an upward import went unseen")


def test_import_changes_no_jax_setting():
    """`import upq_jax` leaves JAX's configuration alone (the compilation cache among it)."""
    code = ("import jax; keys = ('jax_compilation_cache_dir', 'jax_persistent_cache_min_compile_time_secs', "
            "'jax_persistent_cache_min_entry_size_bytes'); before = {k: getattr(jax.config, k) for k in keys}; "
            "import upq_jax; after = {k: getattr(jax.config, k) for k in keys}; "
            "assert before == after, (before, after); print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT.parent)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


TREE_LIMIT = 40 * 2**20
"""the tracked tree's ceiling in bytes (the 12 Table 1 rows fill most of it: experiments/results/README.md)"""


def tracked_bytes(repo: Path) -> int | None:
    """The summed size of the files git tracks in `repo` (None where it is not a git checkout)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], capture_output=True, cwd=repo, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    return sum((repo / name).stat().st_size for name in out.decode().split("\0") if name and (repo / name).is_file())


def test_the_tracked_tree_stays_under_its_ceiling():
    size = tracked_bytes(ROOT.parent)
    if size is None:
        pytest.skip("not a git checkout")
    assert size < TREE_LIMIT, f"the tracked tree is {size / 2**20:.1f} MB, over its {TREE_LIMIT / 2**20:.0f} MB ceiling"
