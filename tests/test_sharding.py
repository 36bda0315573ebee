"""The runs axis sharded over 4 (virtual CPU) devices gives the results of the unsharded sweep."""

import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent('''
    import jax, numpy as np
    assert jax.device_count() == 4, jax.devices()
    import test_finetune as T
    from npref import arrays
    from upq_jax import pytree
    from upq_jax.training.sharding import runs_mesh
    betas = [0.1, 0.01, 0.001, 0.0]
    keys = jax.random.split(jax.random.key(1), 4)
    hps = pytree.stack([T.hp(b) for b in betas])
    env = T.make_env("hopper", "mujoco", max_episode_steps=60)
    loop = T.F.LoopConfig(env_steps=40, updates=15, batch_size=32, density_batch_size=32, eval_episodes=2)
    init = lambda: T.F.init_runs(keys, T.AGENT, T.OFF, env, loop, capacity=200, density_hidden=(32, 32))
    mesh = runs_mesh()
    plain = T.F.make_epoch_fn(env, loop, evaluate=True)
    sharded = T.F.make_epoch_fn(env, loop, mesh=mesh, evaluate=True)
    ev_keys = jax.random.split(jax.random.key(7), 4)
    a, ma = plain(init(), hps, T.OFF, 1, ev_keys)
    b, mb = sharded(init(), hps, T.OFF, 1, ev_keys)
    assert len(b.agent.log_alpha.sharding.device_set) == 4
    for x, y in zip(arrays(a.replace(env=None)), arrays(b.replace(env=None)), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ma["eval_return"], mb["eval_return"], rtol=1e-4)
    np.testing.assert_allclose(T.F.make_eval_fn(env, T.SPEC, 2)(a.agent.actor, ev_keys),
                               T.F.make_eval_fn(env, T.SPEC, 2, mesh=mesh)(b.agent.actor, ev_keys), rtol=1e-4)
    print("SHARDED-OK")
''')


@pytest.mark.slow  # a subprocess compiling the sharded and the plain epoch
def test_sharded_sweep_equals_unsharded():
    here = os.path.dirname(__file__)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": here + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "XLA_FLAGS": "--xla_force_host_platform_device_count=4 --xla_cpu_multi_thread_eigen=false"}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=900)
    assert "SHARDED-OK" in out.stdout, out.stdout[-2000:] + out.stderr[-4000:]
