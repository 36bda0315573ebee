"""`Env.step(..., active)`: held envs keep their whole state and end nothing; the others step as usual."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from upq_jax.envs import make_env


@pytest.mark.parametrize("backend", ["mujoco", pytest.param("mjx", marks=pytest.mark.slow)])
def test_held_envs_keep_their_state(backend):
    """One program: envs 0-3 stepped with the mask, envs 4-7 (the same starts and actions) all
    active, which is a plain step (one compile instead of two: MJX's take minutes on a CPU)."""
    env = make_env("hopper", backend, max_episode_steps=30)
    start4 = env.reset(jax.random.key(0), 4)
    actions4 = jax.random.uniform(jax.random.key(1), (40, 4, 3), minval=-1, maxval=1)
    start = jax.tree.map(lambda x: jnp.concatenate([x, x]), start4.replace(key=jax.random.key_data(start4.key)))
    start = start.replace(key=jax.random.wrap_key_data(start.key))
    actions = jnp.concatenate([actions4, actions4], axis=1)
    active = jnp.array([True, False, True, False] + [True] * 4)
    final, trs = jax.jit(lambda s: jax.lax.scan(lambda s, a: env.step(s, a, active), s, actions))(start)
    tr = jax.tree.map(lambda x: x[:, :4], trs)
    ref = jax.tree.map(lambda x: x[:, 4:], trs)
    held = jax.tree.map(lambda x: x[:4], final.replace(key=jax.random.key_data(final.key)))
    start = start4.replace(key=jax.random.key_data(start4.key))
    on = np.asarray(active[:4])
    for a, b in zip(jax.tree.leaves(tr), jax.tree.leaves(ref), strict=True):  # stepping envs: as without a mask
        np.testing.assert_array_equal(np.asarray(a)[:, on], np.asarray(b)[:, on])
    assert ref.terminated[:, on].any() or ref.truncated[:, on].any()  # episodes end and restart meanwhile
    assert not np.asarray(tr.reward)[:, ~on].any() and not (tr.terminated | tr.truncated)[:, ~on].any()
    keep = lambda s: jax.tree.map(lambda x: np.asarray(x)[~on], s)  # noqa: E731
    for a, b in zip(jax.tree.leaves(keep(held)), jax.tree.leaves(keep(start)), strict=True):
        np.testing.assert_array_equal(a, b)
