"""The fine-tuning sweep's programs compiled beside the pretraining.

XLA takes about 15-40 s to compile a 16-run sweep's epoch for a GPU (its first epoch less the
updates in it: docs/performance.md); compiled when the first epoch is called, after the
pretraining, that is time the accelerator waits. A run of both stages in one process
(`run_all`) compiles them in a worker thread from the arrays' shapes alone (an ensemble of the
pretraining's shape: its parameters are not needed to compile) while the pretraining trains,
and `stage_finetune` calls the compiled executables (`prefer`). Where its arrays differ from
those shapes the jitted function compiles its own, as it would have without.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path

import jax

from upq_jax.data import Dataset
from upq_jax.envs import env_dims
from upq_jax.networks import AgentSpec
from upq_jax.pipeline.folder import Log
from upq_jax.pipeline.settings import Stages
from upq_jax.pipeline.sweep import make_sweep, run_grid, sweep_arrays
from upq_jax.training import pretrain
from upq_jax.training.sharding import default_mesh


def wanted(st: Stages) -> bool:
    """Whether to compile ahead: `st.compile_ahead`, or when None ("auto") beside an accelerator
    (on a CPU-only machine the compile would share the cores the pretraining computes on), for
    a sweep on one device (the sweep's own choice, `default_mesh`: its arrays are then not split
    over a mesh) whose epochs are the plain ones (not the staggered schedule's)."""
    want = st.compile_ahead if st.compile_ahead is not None else jax.default_backend() != "cpu"
    one_device = default_mesh(len(run_grid(st.finetune))) is None
    return bool(want) and st.finetune.schedule == "sequential" and one_device


def start(st: Stages, dataset: Dataset) -> Future | None:
    """Compile the sweep's programs in a worker thread (None where `wanted` says no, or where the
    results folder holds a finished fine-tuning stage); the future's result is
    (`compile_programs`' dict, the seconds it took). A process that stops while XLA compiles in
    another thread aborts, so the thread is not a daemon: a run that stops early (Ctrl-C, an
    error) exits once the compile has ended (`stopping` says so in the log)."""
    if not wanted(st) or (Path(st.out) / "finetune" / "done.json").exists():
        return None
    future: Future = Future()

    def work():
        if future.set_running_or_notify_cancel():
            t0 = time.perf_counter()
            try:
                future.set_result((compile_programs(st, dataset), time.perf_counter() - t0))
            except BaseException as e:  # noqa: BLE001 - handed to whoever waits for it
                future.set_exception(e)

    threading.Thread(target=work, name="compile-ahead").start()
    return future


def compile_programs(st: Stages, dataset: Dataset) -> dict:
    """{"train_fn" | "train_eval_fn" | "eval_fn": the compiled executable} of the programs the
    sweep will call (`sweep.make_sweep`), for an ensemble of `st.pretrain`'s shape, and "spec":
    the agents' spec they compute with."""
    pre, cfg = st.pretrain, st.finetune
    spec = agent_spec(st, dataset)
    sw = make_sweep(st, spec, pre.n_agents)
    offline = dataset.transitions
    states, hps = jax.eval_shape(lambda p: sweep_arrays(sw, p, offline), ensemble_shapes(spec, pre.n_agents))
    runs = len(sw.runs)
    keys = jax.ShapeDtypeStruct((runs,), jax.random.key(0).dtype)
    out = {"spec": sw.spec, "eval_fn": sw.eval_fn.lower(states.agent.actor, keys).compile()}
    if sw.eval_on == "host" or cfg.eval_every > 1:
        out["train_fn"] = sw.train_fn.lower(states, hps, offline, cfg.first_epoch_multiplier).compile()
    if sw.eval_on != "host":
        out["train_eval_fn"] = sw.train_eval_fn.lower(states, hps, offline, cfg.first_epoch_multiplier,
                                                      keys).compile()
    return out


def agent_spec(st: Stages, dataset: Dataset) -> AgentSpec:
    """The spec `pretrain.load_ensemble` will give the ensemble `st.pretrain` makes of `dataset`."""
    obs_dim, action_dim = env_dims(st.task)
    spec = AgentSpec(obs_dim, action_dim, tuple(st.pretrain.hidden))
    return pretrain.obs_normalization(dataset, spec) if st.pretrain.normalize_obs else spec


def ensemble_shapes(spec: AgentSpec, n_members: int) -> dict:
    """The shapes of `pretrain.load_ensemble`'s parameters {actor, critic} for n members."""
    keys = jax.random.split(jax.random.key(0), n_members)
    return jax.eval_shape(lambda k: {"actor": jax.vmap(spec.init_actor)(k), "critic": jax.vmap(spec.init_critic)(k)},
                          keys)


def result(ahead: Future | None, log: Log = print, spec: AgentSpec | None = None) -> dict:
    """The compiled programs of `start`, the compile's time and the wait for it logged ({}
    without; a compile that failed, or one for other agents than `spec`, is logged and left to
    the jitted functions: a spec's constants are compiled into its programs)."""
    if ahead is None:
        return {}
    try:
        t0 = time.perf_counter()
        programs, seconds = ahead.result()
        log(f"[finetune] programs compiled ahead in {seconds:.1f} s (waited {time.perf_counter() - t0:.1f} s "
            "for them here)")
        if spec is not None and programs.get("spec") != spec:
            log("[finetune] the programs compiled ahead are for other agents than the ensemble's; compiling "
                "at the first epoch")
            return {}
        return programs
    except Exception as e:  # noqa: BLE001 - the jitted functions compile as they would have
        log(f"[finetune] compiling ahead failed ({type(e).__name__}: {e}); compiling at the first epoch")
        return {}


def stopping(ahead: Future | None, log: Log = print) -> None:
    """A run stops before its sweep: say so where the compile is still running (the process
    exits once it has ended)."""
    if ahead is not None and not ahead.done():
        log("[finetune] the run stops: waiting for the fine-tuning programs' compile to end first")


def prefer(compiled, jitted: Callable) -> Callable:
    """`compiled` (an executable of `jitted` for some argument shapes) where the arguments have
    those shapes, else `jitted`."""
    if compiled is None:
        return jitted

    @functools.wraps(jitted)
    def call(*args):
        try:
            return compiled(*args)
        except TypeError:  # other shapes or dtypes than it was compiled for: checked before it runs
            return jitted(*args)

    call.compiled = compiled
    return call

