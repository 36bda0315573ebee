"""upq_jax.bench.common's environment for processes side by side on one accelerator."""

from upq_jax.bench import share_accelerator
from upq_jax.bench.common import MEMORY_FRACTION


def test_processes_side_by_side_split_the_memory_share_unless_the_environment_sets_it(monkeypatch):
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    monkeypatch.setenv("UPQ_JAX_SOMETHING", "kept")
    env = share_accelerator(4)
    assert float(env["XLA_PYTHON_CLIENT_MEM_FRACTION"]) == MEMORY_FRACTION / 4 and env["UPQ_JAX_SOMETHING"] == "kept"
    assert share_accelerator(3, {"PATH": "/bin"}) == {"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.300", "PATH": "/bin"}
    monkeypatch.setenv("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.2")
    assert share_accelerator(2)["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.2"
