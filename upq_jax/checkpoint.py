"""Resumable checkpoints (orbax) and small atomic files: the only disk I/O of the training floors.

orbax writes each step into a temporary folder and renames it when complete, so a crash
never leaves a checkpoint that restores as valid. A Ctrl-C (SIGINT) that arrives while a
checkpoint is being written is held until the write is complete, then raised, so an
interrupted run stops at a whole checkpoint rather than redoing it. A `Checkpointer` made
with ``background=True`` returns from `save` once orbax holds the state and writes the files in
a thread while training goes on; `wait` blocks until they are on disk (the runner calls it
before it returns, raises or stops). Small files go through a
temporary file and a rename (an interrupted write leaves the old file). Typed PRNG keys are
stored as their raw uint32 data and re-wrapped on restore.
"""

from __future__ import annotations

import contextlib
import gzip
import json
import lzma
import os
import signal
import tempfile
import threading
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization, traverse_util


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def keys_as_data(tree):
    """`tree` with its typed PRNG keys replaced by their raw key data (what a file can hold)."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _from_raw(raw, like):
    return jax.tree.map(lambda r, x: jax.random.wrap_key_data(r) if _is_key(x) else r, raw, like)


@contextlib.contextmanager
def sigint_held():
    """Hold a SIGINT that arrives inside the block; raise it as KeyboardInterrupt once the block
    completes. A no-op outside the main thread (the only one Python delivers signals to) and
    where a handler other than Python's default is installed (it is left to act)."""
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    held = []
    signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if held:
        raise KeyboardInterrupt


class Checkpointer:
    """Keeps the latest `max_to_keep` checkpoints of a pytree plus a JSON dict per step; with
    `background`, each is written in a thread (`wait` for it)."""

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 2, background: bool = False):
        self.directory = Path(directory).absolute()
        self.background = background
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, create=True, enable_async_checkpointing=background
            ),
        )

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def path(self, step: int) -> Path:
        return self.directory / str(step)

    def save(self, step: int, state, extra: dict[str, Any] | None = None) -> Path:
        """Write step `step` whole (a Ctrl-C meanwhile is raised once it is on disk); in the
        background, return once the write has started (after any earlier one has finished)."""
        with sigint_held():
            self._manager.save(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardSave(keys_as_data(state)),
                    extra=ocp.args.JsonSave(extra or {}),
                ),
                force=True,
            )
            if not self.background:
                self._manager.wait_until_finished()
        return self.path(step)

    def wait(self) -> None:
        """Block until the last save is on disk (a Ctrl-C meanwhile is raised afterwards)."""
        with sigint_held():
            self._manager.wait_until_finished()

    def restore(self, step: int, like) -> tuple[Any, dict[str, Any]]:
        """Restore step `step` into the structure (and dtypes/shapes) of `like`."""
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, keys_as_data(like))
        out = self._manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), extra=ocp.args.JsonRestore()
            ),
        )
        return _from_raw(out["state"], like), dict(out["extra"] or {})

    def close(self) -> None:
        self.wait()
        self._manager.close()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside `path`; when the block completes, the file written there is
    fsynced and renamed over `path` (with the permissions of a newly created file), and the
    folder fsynced; if the block fails, the temporary file is removed and `path` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    if os.name == "posix":
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_atomic(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write `data` to `path` through a temporary file in the same folder and a rename."""
    payload = data.encode() if isinstance(data, str) else data
    with atomic_path(path) as tmp:
        tmp.write_bytes(payload)
    return Path(path)


def _jsonable(x):
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_json(path: str | os.PathLike, obj) -> Path:
    return write_atomic(path, json.dumps(obj, indent=2, default=_jsonable) + "\n")


class MetricsFile:
    """A JSON-lines file of a growing list of rows, rewritten atomically on every `write`.

    Only the last `tail` rows are serialised again (an epoch loop appends a row and may merge
    an evaluation into the one before), and from row `since` on where an older one changed, so
    a write costs the same JSON work at row 1000 as at row 1.
    """

    def __init__(self, path: str | os.PathLike, tail: int = 3):
        self.path, self.tail, self._lines = Path(path), tail, []

    def write(self, rows: list[dict], since: int | None = None) -> Path:
        keep = min(len(self._lines), max(len(rows) - self.tail, 0), len(rows) if since is None else since)
        self._lines[keep:] = [json.dumps(r, default=_jsonable) + "\n" for r in rows[keep:]]
        return write_atomic(self.path, "".join(self._lines))


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The rows of a JSON-lines file, or of its gzipped copy ``<path>.gz`` where only that exists
    (a published results folder's: `upq_jax.pipeline.publish`); [] where neither does. A line that
    is not JSON is a one-line error naming the file and the line."""
    path = Path(path)
    packed = path.with_name(path.name + ".gz")
    if path.exists():
        text = path.read_text()
    elif packed.exists():
        text = gzip.decompress(packed.read_bytes()).decode()
    else:
        return []
    rows = []
    for i, line in enumerate(text.splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}, line {i}: not a JSON row ({e.msg}); mend or remove that line") from None
    return rows


def to_float16(params, where: str):
    """A parameter tree as float16 numpy arrays; a one-line error naming `where` if a value overflows."""
    half = jax.tree.map(lambda x: np.asarray(x, np.float32).astype(np.float16), params)
    if not all(np.isfinite(x).all() for x in jax.tree.leaves(half)):
        raise ValueError(f"{where}: parameters overflow float16")
    return half


def to_float32(params):
    """A parameter tree as float32 numpy arrays (float16 files are read back exactly)."""
    return jax.tree.map(lambda x: np.asarray(x, np.float32), params)


PACKED_MAGIC = b"upq_jax params, byte planes, xz\n"
"""The first bytes of a packed parameter file (`save_params` with ``packed=True``)."""


def _byte_planes(x: np.ndarray) -> np.ndarray:
    """[itemsize, size] uint8: row k holds byte k of every element. A float16 weight's high byte
    (sign, exponent, two mantissa bits) is far more regular than its low one, so grouping the
    bytes lets xz pack the file to about 87% where the interleaved bytes give 94%."""
    x = np.ascontiguousarray(x)
    return np.ascontiguousarray(x.reshape(-1).view(np.uint8).reshape(-1, x.dtype.itemsize).T)


def _from_byte_planes(planes: np.ndarray, dtype: str, shape: list[int]) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(planes, np.uint8).T).view(np.dtype(dtype)).reshape(shape)


def save_params(path: str | os.PathLike, params, meta: dict[str, Any], packed: bool = False) -> Path:
    """One self-describing file: parameters (a nested dict of arrays) and JSON metadata, as
    msgpack. packed: each array's bytes grouped by position in its element, the whole
    xz-compressed behind `PACKED_MAGIC` (the shipped ensembles' form: 13% smaller for float16
    weights; the arrays read back bit for bit). `load_params` reads either."""
    meta_text = json.dumps(meta, default=_jsonable)
    params = jax.tree.map(np.asarray, params)
    if not packed:
        return write_atomic(path, serialization.msgpack_serialize({"meta": meta_text, "params": params}))
    flat = traverse_util.flatten_dict(params, sep="/")
    tree = {"meta": meta_text, "layout": json.dumps({k: [v.dtype.str, list(v.shape)] for k, v in flat.items()}),
            "planes": {k: _byte_planes(v) for k, v in flat.items()}}
    blob = lzma.compress(serialization.msgpack_serialize(tree), preset=9 | lzma.PRESET_EXTREME)
    return write_atomic(path, PACKED_MAGIC + blob)


def load_params(path: str | os.PathLike) -> tuple[dict, dict[str, Any]]:
    """Inverse of `save_params` (either form): (params as numpy arrays, metadata). One-line error if unreadable."""
    path = Path(path)
    try:
        data = path.read_bytes()
        if data.startswith(PACKED_MAGIC):
            tree = serialization.msgpack_restore(lzma.decompress(data[len(PACKED_MAGIC):]))
            layout = json.loads(tree["layout"])
            flat = {k: _from_byte_planes(tree["planes"][k], *layout[k]) for k in layout}
            return traverse_util.unflatten_dict(flat, sep="/"), json.loads(tree["meta"])
        tree = serialization.msgpack_restore(data)
        return tree["params"], json.loads(tree["meta"])
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such parameter file") from None
    except Exception as e:  # msgpack/unicode/key errors all mean the same to a user
        raise ValueError(f"{path}: not a valid upq_jax parameter file ({type(e).__name__}: {e})") from None
