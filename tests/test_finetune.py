"""Fine-tuning loop: a sweep equals separate runs; resume equals an uninterrupted run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from npref import arrays

from upq_jax import density, pytree, runner, upq
from upq_jax import finetune as F
from upq_jax.checkpoint import Checkpointer
from upq_jax.envs import make_env
from upq_jax.envs.mujoco_backend import rows_to_f64
from upq_jax.networks import AgentSpec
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


def test_resume_equals_uninterrupted(tmp_path):
    keys = jax.random.split(jax.random.key(3), 2)
    hps = pytree.stack([hp(0.1), hp(0.0)])
    epoch_jit = F.make_epoch_fn(ENV, LOOP)
    evaluate = F.make_eval_fn(ENV, 1)

    def loop(folder, n):
        def epoch(st, e):
            st, m = epoch_jit(st, hps, OFF, 2 if e == 0 else 1)
            return st, {k: np.asarray(v) for k, v in m.items()}

        def ev(st, e):
            return {"return": np.asarray(evaluate(st, jax.random.split(jax.random.key(e), 2))).mean(1)}

        return runner.EpochLoop("ft", n, LOOP.updates, epoch, ev,
                                eval_every=1, eval_initial=True, checkpointer=Checkpointer(folder),
                                ckpt_every=1, progress=False)

    init = lambda: F.init_runs(keys, AGENT, OFF, ENV, LOOP, capacity=200, density_hidden=(32, 32))
    full, _ = runner.run(loop(tmp_path / "a", 3), init())
    runner.run(loop(tmp_path / "b", 2), init())
    resumed, _ = runner.run(loop(tmp_path / "b", 3), init(), resume=True)
    for a, b in zip(arrays(full), arrays(resumed), strict=True):
        np.testing.assert_array_equal(a, b)


def test_eval_returns_shape():
    st = F.init_runs(jax.random.split(jax.random.key(4), 2), AGENT, OFF, ENV, LOOP, capacity=100)
    ret = F.make_eval_fn(ENV, 3)(st, jax.random.split(jax.random.key(0), 2))
    assert ret.shape == (2, 3) and np.all(np.isfinite(np.asarray(ret)))
