"""Fine-tuning loop: a sweep equals separate runs; resume equals an uninterrupted run."""

from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from npref import arrays

from upq_jax import pytree
from upq_jax.agents import upq
from upq_jax.checkpoint import Checkpointer
from upq_jax.envs import make_env
from upq_jax.envs.mujoco_backend import rows_to_f64
from upq_jax.networks import AgentSpec
from upq_jax.replay import density
from upq_jax.training import finetune as F
from upq_jax.training import runner
from upq_jax.types import Transition

ENV = make_env("hopper", "mujoco")
SPEC = AgentSpec(ENV.obs_dim, ENV.action_dim, (32, 32))
LOOP = F.LoopConfig(env_steps=40, updates=15, batch_size=32, density_batch_size=32)


def offline_data(m=600):
    rng = np.random.default_rng(0)
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
    return Transition(f(m, 11), jnp.asarray(rng.uniform(-1, 1, (m, 3)), jnp.float32), f(m), f(m, 11),
                      jnp.asarray(rng.uniform(size=m) < 0.05), jnp.zeros(m, bool))


AGENT = upq.init(jax.random.key(0), upq.UPQConfig(SPEC, 3))
OFF = offline_data()


def hp(beta):
    return F.FinetuneHParams(upq.UPQHParams.create(3, beta=beta), density.DensityHParams.create())


def test_sweep_equals_separate_runs():
    betas = [0.1, 0.0]
    keys = jax.random.split(jax.random.key(1), 2)
    epoch = F.make_epoch_fn(ENV, LOOP)
    together = F.init_runs(keys, AGENT, OFF, ENV, LOOP, capacity=200, density_hidden=(32, 32))
    hps = pytree.stack([hp(b) for b in betas])
    for n_chunks in (2, 1):
        together, m = epoch(together, hps, OFF, n_chunks)
    for r in range(2):
        alone = F.init_runs(keys[r : r + 1], AGENT, OFF, ENV, LOOP, capacity=200, density_hidden=(32, 32))
        for n_chunks in (2, 1):
            alone, ma = epoch(alone, pytree.stack([hp(betas[r])]), OFF, n_chunks)
        mine, ref = pytree.index(together, r), pytree.index(alone, 0)
        for a, b in zip(arrays(mine.replace(env=None)), arrays(ref.replace(env=None)), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        # C MuJoCo's float64 state travels as raw bits: compare it as float64
        np.testing.assert_allclose(rows_to_f64(mine.env.physics.rows), rows_to_f64(ref.env.physics.rows),
                                   rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(m["critic_loss"][r], ma["critic_loss"][0], rtol=1e-4)
    assert int(together.replay.count[0]) == 2 * LOOP.env_steps
    assert np.all(np.asarray(m["online_fraction"]) > 0)


@pytest.mark.parametrize("sampling", ["uniform", "symmetric"])
def test_other_sampling_modes_run(sampling):
    loop = F.LoopConfig(env_steps=20, updates=5, batch_size=16, density_batch_size=16, sampling=sampling)
    st = F.init_runs(jax.random.split(jax.random.key(2), 1), AGENT, OFF, ENV, loop, capacity=100)
    st, m = F.make_epoch_fn(ENV, loop)(st, pytree.stack([hp(0.01)]), OFF, 1)
    assert "density_loss" not in m and np.isfinite(float(m["critic_loss"][0]))
    if sampling == "symmetric":
        assert float(m["online_fraction"][0]) == pytest.approx(0.5)


@pytest.mark.parametrize("max_steps", [30, 60])
def test_eval_during_collection_equals_separate_eval(max_steps):
    """Evaluation played beside collection (episodes longer or shorter than the collection):
    same returns as the standalone evaluation, and the run itself is unchanged."""
    env = make_env("hopper", "mujoco", max_episode_steps=max_steps)
    loop = F.LoopConfig(env_steps=40, updates=5, batch_size=32, density_batch_size=32, eval_episodes=2)
    st = F.init_runs(jax.random.split(jax.random.key(5), 2), AGENT, OFF, env, loop, capacity=100,
                     density_hidden=(32, 32))
    hps, ek = pytree.stack([hp(0.1), hp(0.0)]), jax.random.split(jax.random.key(6), 2)
    fused, m = F.make_epoch_fn(env, loop, evaluate=True)(st, hps, OFF, 1, ek)
    plain, mp = F.make_epoch_fn(env, loop)(st, hps, OFF, 1)
    np.testing.assert_allclose(m["eval_return"], F.make_eval_fn(env, SPEC, 2)(st.agent.actor, ek), rtol=1e-5)
    for a, b in zip(arrays(fused.replace(env=None)), arrays(plain.replace(env=None)), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fused.env.physics.rows, plain.env.physics.rows)
    np.testing.assert_array_equal(m["train_return_sum"], mp["train_return_sum"])


@pytest.mark.parametrize("max_steps, n_chunks", [(12, 2), (30, 1)])
def test_eval_during_training_equals_separate_eval(max_steps, n_chunks):
    """eval_in="train": the episodes step beside the updates (fewer steps than updates, then
    more, which finish after the training): the standalone evaluation's returns and the same
    run as without evaluation, bit for bit."""
    env = make_env("hopper", "mujoco", max_episode_steps=max_steps)
    loop = F.LoopConfig(env_steps=20, updates=20, batch_size=32, density_batch_size=32, eval_episodes=2,
                        eval_in="train")
    st = F.init_runs(jax.random.split(jax.random.key(5), 2), AGENT, OFF, env, loop, capacity=100,
                     density_hidden=(32, 32))
    hps, ek = pytree.stack([hp(0.1), hp(0.0)]), jax.random.split(jax.random.key(6), 2)
    fused, m = F.make_epoch_fn(env, loop, evaluate=True)(st, hps, OFF, n_chunks, ek)
    plain, mp = F.make_epoch_fn(env, loop)(st, hps, OFF, n_chunks)
    np.testing.assert_array_equal(m["eval_return"], F.make_eval_fn(env, SPEC, 2)(st.agent.actor, ek))
    for a, b in zip(arrays(fused), arrays(plain), strict=True):
        np.testing.assert_array_equal(a, b)
    assert set(m) == set(mp) | {"eval_return"}
    for k in mp:  # epoch means: a chunk split around the episodes' end may sum in another order
        np.testing.assert_allclose(m[k], mp[k], rtol=1e-6)
    with pytest.raises(ValueError, match="eval_in 'train' needs phase 'epoch' or 'train'"):
        F.make_epoch_fn(env, loop, "collect", evaluate=True)


def test_host_eval_in_a_worker_thread_equals_device_eval():
    """eval_on="host": the evaluation runs in a worker thread while an epoch trains; both results
    are those of running each alone."""
    env = make_env("hopper", "mujoco", max_episode_steps=30)
    loop = F.LoopConfig(env_steps=20, updates=5, batch_size=32, density_batch_size=32, eval_episodes=2)
    st = F.init_runs(jax.random.split(jax.random.key(5), 2), AGENT, OFF, env, loop, capacity=100,
                     density_hidden=(32, 32))
    hps, ek = pytree.stack([hp(0.1), hp(0.0)]), jax.random.split(jax.random.key(6), 2)
    epoch = F.make_epoch_fn(env, loop)
    with ThreadPoolExecutor(1) as worker:
        pending = worker.submit(lambda: np.asarray(F.host_eval(env, SPEC, 2, st.agent.actor, ek)))
        beside, _ = epoch(st, hps, OFF, 1)
        host = pending.result()
    np.testing.assert_array_equal(host, F.make_eval_fn(env, SPEC, 2)(st.agent.actor, ek))
    alone, _ = epoch(st, hps, OFF, 1)
    for a, b in zip(arrays(beside), arrays(alone), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("deferred", [False, True])
def test_resume_equals_uninterrupted(tmp_path, deferred):
    """Same parameters and metrics rows, with evaluations after each epoch or deferred into the
    next epoch's collection (a resumed run fills in the row of its checkpoint)."""
    env = make_env("hopper", "mujoco", max_episode_steps=50)
    keys = jax.random.split(jax.random.key(3), 2)
    hps = pytree.stack([hp(0.1), hp(0.0)])
    epoch_jit = F.make_epoch_fn(env, LOOP, evaluate=deferred)
    evaluate = F.make_eval_fn(env, SPEC, LOOP.eval_episodes)
    eval_keys = lambda e: jax.random.split(jax.random.key(e), 2)  # noqa: E731

    def loop(folder, n):
        def epoch(st, e):
            args = (eval_keys(e),) if deferred else ()
            st, m = epoch_jit(st, hps, OFF, 2 if e == 0 else 1, *args)
            m = {k: np.asarray(v) for k, v in m.items()}
            if deferred:
                m["prior_eval"] = {"return": m.pop("eval_return").mean(1)}
            return st, m

        def ev(st, e):
            return {"return": np.asarray(evaluate(st.agent.actor, eval_keys(e))).mean(1)}

        return runner.EpochLoop("ft", n, LOOP.updates, epoch, ev, eval_every=1, eval_initial=True,
                                deferred_eval=deferred, checkpointer=Checkpointer(folder),
                                ckpt_every=1, metrics_path=folder / "m.jsonl", progress=False)

    init = lambda: F.init_runs(keys, AGENT, OFF, env, LOOP, capacity=200, density_hidden=(32, 32))
    full, rows = runner.run(loop(tmp_path / "a", 3), init())
    runner.run(loop(tmp_path / "b", 2), init())
    resumed, rows_b = runner.run(loop(tmp_path / "b", 3), init(), resume=True)
    for a, b in zip(arrays(full), arrays(resumed), strict=True):
        np.testing.assert_array_equal(a, b)
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3] and all("return" in r for r in rows)
    for r, rb in zip(rows, rows_b, strict=True):
        np.testing.assert_array_equal(np.asarray(r["return"]), np.asarray(rb["return"]))
        np.testing.assert_array_equal(np.asarray(r.get("critic_loss", 0.0)), np.asarray(rb.get("critic_loss", 0.0)))


def test_eval_returns_shape():
    st = F.init_runs(jax.random.split(jax.random.key(4), 2), AGENT, OFF, ENV, LOOP, capacity=100)
    ret = F.make_eval_fn(ENV, SPEC, 3)(st.agent.actor, jax.random.split(jax.random.key(0), 2))
    assert ret.shape == (2, 3) and np.all(np.isfinite(np.asarray(ret)))
