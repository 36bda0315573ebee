"""Fine-tuning loop: a sweep equals separate runs; resume equals an uninterrupted run."""

import dataclasses
import functools
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest
from npref import arrays

from upq_jax import config as C
from upq_jax import pytree, replay
from upq_jax.agents import upq
from upq_jax.checkpoint import Checkpointer
from upq_jax.envs import make_env
from upq_jax.envs.mujoco_backend import rows_to_f64
from upq_jax.networks import AgentSpec
from upq_jax.optim import adam_init
from upq_jax.pipeline.settings import Stages
from upq_jax.pipeline.sweep import make_sweep, sweep_arrays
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


@functools.partial(jax.jit, static_argnums=(4,))
def one_run_epoch(state, hp, offline, n_chunks, loop=LOOP):
    """One run's epoch without the runs axis: `collect` then `train`, un-vmapped."""
    state, stats = F.collect(state, offline, ENV, loop)
    state, m = F.train(state, hp, offline, n_chunks, loop)
    return state, {**stats, **m}


def assert_collected_by(actor, key, online, t):
    """The first t ring rows are `collect`'s transitions from a run whose key was `key` and whose
    ensemble actor was `actor`: actions tanh(mu_E + std_E eps) of the ensemble policy (Eq. 2) at
    their observations, eps the collection key's normal draws, one env's steps in order."""
    on = jax.tree.map(np.asarray, online)
    heads = [npref.actor(npref.member(actor, i), on.obs[:t]) for i in range(jax.tree.leaves(actor)[0].shape[0])]
    mu_e, std_e = npref.mixture_moments(np.stack([m for m, _ in heads]), np.exp(np.stack([ls for _, ls in heads])))
    _, k_collect = jax.random.split(key)
    eps = np.asarray(jax.vmap(lambda k: jax.random.normal(k, (1, SPEC.action_dim))[0])(jax.random.split(k_collect, t)))
    np.testing.assert_allclose(on.action[:t], np.tanh(mu_e + std_e * eps), rtol=1e-5, atol=1e-6)
    assert np.abs(on.action[:t]).mean() > 0.3  # sampled actions, not the near-zero means of a fresh actor
    going_on = ~(on.terminated[: t - 1] | on.truncated[: t - 1])  # step t + 1 starts at step t's s'
    np.testing.assert_array_equal(on.obs[1:t][going_on], on.next_obs[: t - 1][going_on])


def test_sweep_equals_separate_runs():
    """Two epochs (the first with 2 update chunks) of a 2-run sweep, the vmapped program, against
    each run's un-vmapped collect and train: same states (agent, density net, replay, env, keys)
    and metrics; the agents took 2 x + 1 x `updates` steps; the first epoch's collection played
    the stochastic ensemble policy of the starting agent."""
    betas = [0.1, 0.0]
    keys = jax.random.split(jax.random.key(1), 2)
    epoch = F.make_epoch_fn(ENV, LOOP)
    start = F.init_runs(keys, AGENT, OFF, ENV, LOOP, capacity=200, density_hidden=(32, 32))
    together = start
    for n_chunks in (2, 1):
        together, m = epoch(together, pytree.stack([hp(b) for b in betas]), OFF, n_chunks)
    for r in range(2):
        alone = pytree.index(start, r)
        for n_chunks in (2, 1):
            alone, ma = one_run_epoch(alone, hp(betas[r]), OFF, n_chunks)
        mine = pytree.index(together, r)
        assert int(mine.agent.step) == int(alone.agent.step) == 3 * LOOP.updates
        assert_collected_by(AGENT.actor, pytree.index(start, r).key, alone.replay.online, LOOP.env_steps)
        for a, b in zip(arrays(mine.replace(env=None)), arrays(alone.replace(env=None)), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        # C MuJoCo's float64 state travels as raw bits: compare it as float64
        np.testing.assert_allclose(rows_to_f64(mine.env.physics.rows), rows_to_f64(alone.env.physics.rows),
                                   rtol=1e-4, atol=1e-5)
        assert set(ma) == set(m)
        for k in ma:
            np.testing.assert_allclose(m[k][r], ma[k], rtol=1e-4, atol=1e-6, err_msg=k)
    assert int(together.replay.count[0]) == 2 * LOOP.env_steps
    assert np.all(np.asarray(m["online_fraction"]) > 0)
    assert not np.allclose(m["target_mean"][0], m["target_mean"][1])  # the betas make the runs differ


def step_density(obs_dim, action_dim, hidden=(4, 4)):
    """Density-net parameters with w(s, a) = 3 max(s_0, 0): zero for s_0 < 0, unbounded above."""
    net = density.DensityConfig(obs_dim, action_dim, hidden)
    shapes = jax.eval_shape(lambda k: density.init(k, net).params, jax.random.key(0))
    params = jax.tree.map(lambda x: np.zeros(x.shape, np.float32), shapes)
    params["Dense_0"]["kernel"][0, 0] = 3.0
    params["Dense_1"]["kernel"][0, 0] = 1.0
    params["Dense_2"]["kernel"][0, 0] = 1.0
    params = jax.tree.map(jnp.asarray, params)
    return density.DensityState(params, adam_init(params), net)


def test_train_step_writes_density_priorities_of_the_net_before_its_update():
    """One balanced-replay step: the sampled indices get clip(w^(1/T) / mean_offline(w^(1/T)),
    0.001, 1000) from the density net before that step's update, w on the RL batch and the mean
    over the step's offline density batch; both clips are reached; nothing else is written."""
    m, c, n_on = 200, 64, 40
    rng = np.random.default_rng(3)
    rows = jax.tree.map(np.array, offline_data(m + n_on))
    rows.obs[:m, 0] = rng.normal(size=m)  # offline: w = 0 for about half, of order one for the rest
    rows.obs[m:, 0] = rng.uniform(1e7, 2e7, n_on)  # online: w far above the offline mean
    offline, online = (jax.tree.map(lambda x, sl=sl: jnp.asarray(x[sl]), rows) for sl in (slice(m), slice(m, None)))
    rep = replay.add(replay.init(offline, c, steps_per_epoch=n_on), online)
    dens = step_density(SPEC.obs_dim, SPEC.action_dim)
    hps = F.FinetuneHParams(upq.UPQHParams.create(3), density.DensityHParams.create(lr=0.5, temperature=2.0))
    loop = F.LoopConfig(batch_size=64, density_batch_size=32)
    key = jax.random.key(4)
    (_, new_dens, new_rep), metrics = jax.jit(F._train_step, static_argnums=(3,))((AGENT, dens, rep), key, hps, loop)

    k_rl, k_off, _, _ = jax.random.split(key, 4)
    batch, idx = replay.sample(rep, k_rl, loop.batch_size, "balanced")
    off, _ = replay.sample_offline(rep, k_off, loop.density_batch_size)
    idx = np.asarray(idx)

    def ref_priorities(params):
        w = lambda t: npref.density_w(params, t.obs, t.action) ** 0.5  # noqa: E731
        return np.clip(w(batch) / (w(off).mean() + 1e-10), 1e-3, 1e3)

    want = ref_priorities(dens.params)
    assert (want == 1e-3).any() and (want == 1e3).any() and ((want > 1e-3) & (want < 1e3)).any()
    flat_before = np.asarray(rep.priorities).reshape(-1)
    expect = flat_before.copy()
    expect[idx] = want  # numpy assigns repeated indices in order: the last occurrence wins
    np.testing.assert_allclose(np.asarray(new_rep.priorities).reshape(-1), expect, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(new_rep.block_sums), np.asarray(new_rep.priorities).sum(1), rtol=1e-5)
    assert float(new_rep.max_priority) == max(float(rep.max_priority), 1e3)
    after = ref_priorities(new_dens.params)
    middle = (want > 1e-3) & (want < 1e3)
    assert np.abs(after[middle] - want[middle]).max() > 1e-2  # the updated net would give other values
    np.testing.assert_allclose(float(metrics["priority_mean"]), want.mean(), rtol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("sampling", ["uniform", "symmetric"])
def test_other_sampling_modes_run(sampling):
    loop = F.LoopConfig(env_steps=20, updates=5, batch_size=16, density_batch_size=16, sampling=sampling)
    st = F.init_runs(jax.random.split(jax.random.key(2), 1), AGENT, OFF, ENV, loop, capacity=100)
    st, m = F.make_epoch_fn(ENV, loop)(st, pytree.stack([hp(0.01)]), OFF, 1)
    assert "density_loss" not in m and np.isfinite(float(m["critic_loss"][0]))
    if sampling == "symmetric":
        assert float(m["online_fraction"][0]) == pytest.approx(0.5)


@pytest.mark.slow  # each evaluation site: its own epoch programs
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow  # test_evaluate.py checks this evaluation's returns against gymnasium
def test_eval_returns_shape():
    st = F.init_runs(jax.random.split(jax.random.key(4), 2), AGENT, OFF, ENV, LOOP, capacity=100)
    ret = F.make_eval_fn(ENV, SPEC, 3)(st.agent.actor, jax.random.split(jax.random.key(0), 2))
    assert ret.shape == (2, 3) and np.all(np.isfinite(np.asarray(ret)))


def test_the_sweeps_density_nets_start_as_the_setting_says():
    """`--finetune.density-init` reaches every run's fresh density net (2 x 256): rlkit's first
    layer is U(+-1/sqrt(256)), torch's U(+-1/sqrt(obs + action dims))."""
    data, pre, fine = C.preset("test")
    params = {"actor": AGENT.actor, "critic": AGENT.critic}
    bounds = {}
    for scheme in ("torch", "rlkit"):
        st = Stages("hopper-medium", "test", data, pre, dataclasses.replace(fine, density_init=scheme), Path("unused"))
        states, _ = sweep_arrays(make_sweep(st, SPEC, 3, env=ENV), params, OFF)
        bounds[scheme] = float(jnp.abs(states.density.params["Dense_0"]["kernel"]).max())
        assert states.density.config.init_scheme == scheme
    fan_in = SPEC.obs_dim + SPEC.action_dim
    assert 0.95 / 16 < bounds["rlkit"] <= 1 / 16
    assert 0.95 / np.sqrt(fan_in) < bounds["torch"] <= 1 / np.sqrt(fan_in)
