"""`Env.step(..., active)`: held envs keep their whole state and end nothing; the others step as usual."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from upq_jax.envs import make_env


@pytest.mark.parametrize("backend", ["mujoco", pytest.param("mjx", marks=pytest.mark.slow)])
def test_held_envs_keep_their_state(backend):
    env = make_env("hopper", backend, max_episode_steps=30)
    start = env.reset(jax.random.key(0), 4)
    actions = jax.random.uniform(jax.random.key(1), (40, 4, 3), minval=-1, maxval=1)
    active = jnp.array([True, False, True, False])
    run = lambda act: jax.jit(lambda s: jax.lax.scan(lambda s, a: env.step(s, a, act), s, actions))(start)  # noqa: E731
    (held, tr), (_, ref) = run(active), run(None)
    on = np.asarray(active)
    for a, b in zip(jax.tree.leaves(tr), jax.tree.leaves(ref), strict=True):  # stepping envs: as without a mask
        np.testing.assert_array_equal(np.asarray(a)[:, on], np.asarray(b)[:, on])
    assert ref.terminated[:, on].any() or ref.truncated[:, on].any()  # episodes end and restart meanwhile
    assert not np.asarray(tr.reward)[:, ~on].any() and not (tr.terminated | tr.truncated)[:, ~on].any()
    keep = lambda s: jax.tree.map(lambda x: np.asarray(x)[~on], s.replace(key=jax.random.key_data(s.key)))  # noqa: E731
    for a, b in zip(jax.tree.leaves(keep(held)), jax.tree.leaves(keep(start)), strict=True):
        np.testing.assert_array_equal(a, b)
