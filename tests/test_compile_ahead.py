"""The fine-tuning programs compiled beside the pretraining (`pipeline.compile_ahead`): the stage
calls the executables compiled from the arrays' shapes, and its rows are those of a run that
compiles at the first epoch."""

import collections
import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cli_runs import run, stand_in_epoch, write_random_hopper

from upq_jax import config as C
from upq_jax.pipeline import Stages, compile_ahead
from upq_jax.pipeline.sweep import run_grid
from upq_jax.training.sharding import default_mesh


def test_prefer_calls_the_executable_for_its_shapes_and_the_jitted_function_for_others():
    jitted = jax.jit(lambda x, n: x * n)
    compiled = jitted.lower(jax.ShapeDtypeStruct((3,), jnp.float32), 2).compile()
    calls = collections.Counter()

    def counted(*args):
        calls["compiled"] += 1
        return compiled(*args)

    def fallback(*args):
        calls["jitted"] += 1
        return jitted(*args)

    fn = compile_ahead.prefer(counted, fallback)
    np.testing.assert_array_equal(fn(jnp.ones(3), 4), [4, 4, 4])  # another value of n: the same shapes
    np.testing.assert_array_equal(fn(jnp.ones(5), 2), [2] * 5)  # another shape
    assert calls == {"compiled": 2, "jitted": 1}
    assert compile_ahead.prefer(None, fallback) is fallback


def test_compiling_ahead_is_for_unfinished_one_device_sequential_sweeps_beside_an_accelerator(tmp_path):
    data, pre, fine = C.preset("test")
    st = Stages("hopper-medium", "test", data, pre, fine, tmp_path)
    one_device = default_mesh(len(run_grid(fine))) is None  # the sweep runs unsplit
    assert compile_ahead.wanted(st) == (jax.default_backend() != "cpu" and one_device)
    st.compile_ahead = True
    assert compile_ahead.wanted(st) == one_device
    if one_device:
        (tmp_path / "finetune").mkdir()
        (tmp_path / "finetune" / "done.json").write_text("{}")
        assert compile_ahead.start(st, dataset=None) is None  # a finished sweep: nothing to compile
    st.compile_ahead = False
    assert not compile_ahead.wanted(st)
    st.compile_ahead, st.finetune.schedule = True, "staggered"
    assert not compile_ahead.wanted(st)  # its epochs are stagger's programs
    assert compile_ahead.start(st, dataset=None) is None


def test_a_failed_compile_is_logged_and_left_to_the_jitted_functions():
    from concurrent.futures import Future

    failed, lines = Future(), []
    failed.set_exception(RuntimeError("out of memory"))
    assert compile_ahead.result(failed, lines.append) == {}
    assert lines and "RuntimeError: out of memory" in lines[0] and "first epoch" in lines[0]
    assert compile_ahead.result(None) == {}


def test_the_stage_calls_the_programs_compiled_ahead(tmp_path, monkeypatch):
    """stage_finetune calls the executables `ahead` holds for every epoch and the final
    evaluation, and not the jitted functions, whose arrays have those shapes. The programs are
    stand-ins here, so nothing is compiled; the slow test below runs the real ones."""
    from concurrent.futures import Future

    from upq_jax.agents import cql
    from upq_jax.networks import AgentSpec
    from upq_jax.pipeline import stages
    from upq_jax.pipeline.datasets import stage_data
    from upq_jax.training import finetune as F
    from upq_jax.training import pretrain as P

    calls = collections.Counter()

    def eval_fn(n):
        return lambda actor, keys: np.zeros((len(keys), n))

    def counted(name, fn):
        def call(*args):
            calls[name] += 1
            return fn(*args)

        return call

    def fake_epoch_fn(env, loop, phase="epoch", mesh=None, evaluate=False):
        return counted("jitted " + ("train_eval_fn" if evaluate else "train_fn"), stand_in_epoch(loop, evaluate))

    def fake_eval_fn(env, spec, n, mesh=None):
        return counted("jitted eval_fn", eval_fn(n))

    monkeypatch.setattr(F, "make_epoch_fn", fake_epoch_fn)
    monkeypatch.setattr(F, "make_eval_fn", fake_eval_fn)
    data, pre, fine = C.preset("test")
    hopper = write_random_hopper(tmp_path / "hopper_medium-v2.hdf5")
    st = Stages("hopper-medium", "test", C.DataConfig(dataset=str(hopper)), pre, fine, tmp_path / "r", progress=False)
    st.out.mkdir()
    dataset, info = stage_data(st, log=lambda *a: None)
    agents = P.init_agents(jax.random.key(0), cql.CQLConfig(AgentSpec(11, 3, pre.hidden)), pre.n_agents)
    ens = P.save_ensemble(tmp_path / "ens.msgpack", agents, {"task": "hopper-medium"})
    loop = F.LoopConfig(fine.env_steps_per_epoch, eval_episodes=fine.eval_episodes)
    spec = dataclasses.replace(AgentSpec(11, 3, pre.hidden), precision=fine.precision)  # the sweep's

    def ahead_for(spec):
        ahead = Future()
        ahead.set_result(({"spec": spec,
                           "train_eval_fn": counted("ahead train_eval_fn", stand_in_epoch(loop, evaluate=True)),
                           "eval_fn": counted("ahead eval_fn", eval_fn(fine.final_eval_episodes))}, 12.5))
        return ahead

    calls.clear()
    lines = []
    stages.stage_finetune(st, dataset, info, ens, log=lines.append, ahead=ahead_for(spec))
    assert any(line.startswith("[finetune] programs compiled ahead in 12.5 s (waited 0.") for line in lines), lines
    assert calls["ahead train_eval_fn"] == fine.epochs and calls["ahead eval_fn"] == 1, calls
    # programs compiled for other agents (here: other observation constants, compiled into them) are not used
    other = dataclasses.replace(spec, obs_mean=(0.0,) * 11, obs_std=(2.0,) * 11)
    assert compile_ahead.result(ahead_for(other), lines.append, spec) == {}
    assert "for other agents than the ensemble's" in lines[-1]
    assert compile_ahead.result(ahead_for(spec), lines.append, spec)["spec"] == spec
    assert not any(name.startswith("jitted") for name in calls), calls


@pytest.mark.slow  # two small runs of the whole pipeline
def test_the_stage_runs_the_programs_compiled_ahead_and_writes_the_same_rows(tmp_path, monkeypatch, capsys):
    real, used = compile_ahead.compile_programs, collections.Counter()

    def counting(st, dataset):
        def counted(name, executable):
            def call(*args):
                out = executable(*args)  # a TypeError (other shapes) before it counts
                used[name] += 1
                return out

            return call

        return {name: ex if name == "spec" else counted(name, ex) for name, ex in real(st, dataset).items()}

    monkeypatch.setattr(compile_ahead, "compile_programs", counting)
    data = write_random_hopper(tmp_path / "hopper_medium-v2.hdf5")
    base = ["run", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(data), "--no-progress"]
    rows = {}
    for how in ("yes", "no"):
        rc, cap = run(base + ["--out", str(tmp_path / how), "--compile-ahead", how], capsys)
        assert rc == 0, cap.err
        assert ("programs compiled ahead in" in cap.out) == (how == "yes"), cap.out
        lines = (tmp_path / how / "finetune" / "metrics.jsonl").read_text().splitlines()
        rows[how] = [{k: v for k, v in json.loads(x).items() if k != "wall_s"} for x in lines]
        if how == "yes":  # both epochs of the test preset evaluate; then the final policy's evaluation
            assert used == {"train_eval_fn": C.preset("test")[2].epochs, "eval_fn": 1}, used
    assert rows["yes"] == rows["no"]
    assert used["train_eval_fn"] == C.preset("test")[2].epochs  # the run without compiled nothing ahead


def test_a_run_stopped_during_the_compile_exits_as_it_would_have(tmp_path):
    """Ctrl-C in the pretraining while the fine-tuning programs compile: the process exits with
    status 130 and the one-line message once the compile has ended (a process that exits while
    XLA compiles in another thread aborts) and says that it waits."""
    data = write_random_hopper(tmp_path / "hopper_medium-v2.hdf5")
    args = ["run", "--task", "hopper-medium", "--preset", "test", "--data.dataset", str(data), "--no-progress",
            "--out", str(tmp_path / "r"), "--compile-ahead", "yes"]
    script = f"""
import sys, threading, time
import jax, jax.numpy as jnp
from upq_jax import cli
from upq_jax.pipeline import compile_ahead, stages
from upq_jax.training.runner import Interrupted

compiling = threading.Event()
real = compile_ahead.compile_programs

def long_compile(st, dataset):  # XLA compiles for some seconds first, so Ctrl-C lands inside it
    def big(x):
        for i in range(300):
            x = jnp.sin(x @ x.T) + i
        return x
    compiling.set()
    jax.jit(big).lower(jax.ShapeDtypeStruct((64, 64), jnp.float32)).compile()
    return real(st, dataset)

def interrupted(*args, **kwargs):
    compiling.wait(60)
    time.sleep(0.5)
    raise Interrupted("pretrain: interrupted after 0 of 2 epochs; last checkpoint: none")

compile_ahead.compile_programs = long_compile
stages.stage_pretrain = interrupted
sys.exit(cli.main({args!r}))
"""
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert res.returncode == 130, res.stderr[-2000:]
    assert "waiting for the fine-tuning programs' compile to end" in res.stdout, res.stdout
    assert "interrupted after 0 of 2 epochs" in res.stderr and "terminate called" not in res.stderr, res.stderr
