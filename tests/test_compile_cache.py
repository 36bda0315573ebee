"""`upq_jax.compile_cache`: the persistent cache goes where it is asked, with a size limit, so that
JAX locks the folder around each entry (processes sharing it never read a half-written entry);
UPQ_JAX_NO_CACHE=1 turns it off. In fresh processes: the suite's own cache is configured already.
And the suite's own use of it (tests/suite_cache.py)."""

import json
import os
import subprocess
import sys

import jax
import suite_cache

from upq_jax.compile_cache import default_cache_dir

CODE = """
import json, os, sys
import jax, jax.numpy as jnp
import upq_jax
from upq_jax.compile_cache import MAX_BYTES
where = upq_jax.enable_compilation_cache(sys.argv[1])
out = {"where": str(where), "dir": jax.config.jax_compilation_cache_dir,
       "max_size": jax.config.jax_compilation_cache_max_size, "limit": MAX_BYTES}
if where is not None:
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # this tiny program is cached too
    jax.jit(lambda x: jnp.sin(x) * 2)(jnp.ones(3)).block_until_ready()
    out["files"] = sorted(os.listdir(where))
print(json.dumps(out))
"""


def _run(folder, **env):
    run_env = {k: v for k, v in os.environ.items()  # without the suite's own cache settings
               if k not in ("UPQ_JAX_CACHE_DIR", "UPQ_JAX_NO_CACHE") and not k.startswith(("JAX_COMPILATION_CACHE",
                                                                                          "JAX_PERSISTENT_CACHE"))}
    res = subprocess.run([sys.executable, "-c", CODE, str(folder)], capture_output=True, text=True,
                         env={**run_env, "JAX_PLATFORMS": "cpu", **env}, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_the_cache_is_limited_so_that_jax_locks_its_folder(tmp_path):
    out = _run(tmp_path / "cache")
    assert out["where"] == out["dir"] == str(tmp_path / "cache")
    assert out["max_size"] == out["limit"] > 0
    assert ".lockfile" in out["files"]  # JAX's lock, taken around the entry it wrote
    assert any(f.endswith("-cache") for f in out["files"])


def test_upq_jax_no_cache_turns_it_off(tmp_path):
    out = _run(tmp_path / "cache", UPQ_JAX_NO_CACHE="1")
    assert out["where"] == "None" and not (tmp_path / "cache").exists()


def test_entries_written_without_the_limit_are_removed_so_new_ones_can_be_written(tmp_path):
    """An entry with no "-atime" beside it (written unlocked, by a run without the limit) would make
    JAX's eviction scan fail before every write; enabling the cache removes it and keeps the others."""
    folder = tmp_path / "cache"
    folder.mkdir()
    (folder / "jit_old-abc-cache").write_bytes(b"half-written")
    (folder / "jit_kept-def-cache").write_bytes(b"whole")
    (folder / "jit_kept-def-atime").write_bytes((1).to_bytes(8, "little"))
    out = _run(folder)
    assert "jit_old-abc-cache" not in out["files"] and "jit_kept-def-cache" in out["files"]
    new = [f for f in out["files"] if f.endswith("-cache") and not f.startswith(("jit_old", "jit_kept"))]
    assert new and all(f.removesuffix("-cache") + "-atime" in out["files"] for f in new)  # written, with atime


def test_the_suite_compiles_without_the_cache_and_its_subprocesses_share_a_fresh_one():
    """pytest processes load no cached executable; subprocesses get this invocation's folder, never
    the user's cache or one an earlier invocation left."""
    folder = suite_cache.invocation_dir()
    assert default_cache_dir() not in (folder, *folder.parents)
    if os.environ.get(suite_cache.IN_PROCESS_ENV) != "1":
        assert jax.config.jax_enable_compilation_cache is False
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(suite_cache.subprocess_dir()) == str(folder / "subprocesses")
    out = subprocess.run([sys.executable, "-c", "import jax; print(jax.config.jax_compilation_cache_dir, "
                          "jax.config.jax_enable_compilation_cache)"], capture_output=True, text=True, check=True)
    assert out.stdout.split() == [str(folder / "subprocesses"), "True"]
