"""upq_jax.envs.brax_env: brax's training wrappers (VmapWrapper, EpisodeWrapper, AutoResetWrapper)
and jax.jit(env.step) on the gym-exact MJX hopper, step for step against upq_jax's own Env (its
C MuJoCo backend, which MJX at upq_jax's solver settings follows to ~1e-5 over 50 hopper steps:
one MJX program to compile, not two)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax")
from brax.envs.wrappers import training as brax_wrappers  # noqa: E402

from upq_jax.envs import make_env  # noqa: E402
from upq_jax.envs.brax_env import BraxEnv  # noqa: E402

pytestmark = pytest.mark.slow  # one MJX step program: minutes to compile on a 2-core CPU
B, STEPS, LIMIT = 4, 40, 30


def test_brax_wrappers_step_as_upq_jax_env():
    single = BraxEnv("hopper")
    assert (single.observation_size, single.action_size, single.backend) == (11, 3, "mjx")
    with pytest.raises(ValueError, match="impl 'jax'"):
        BraxEnv("hopper", impl="warp")
    env = brax_wrappers.wrap(single, episode_length=LIMIT)  # vmap, time limit, auto-reset
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    state = reset(jax.random.split(jax.random.PRNGKey(0), B))
    assert state.obs.shape == (B, 11) and state.done.shape == (B,)
    first_obs = np.asarray(state.obs)
    qpos0 = np.asarray(make_env("hopper", "mjx").impl.qpos0)
    assert 0 < np.abs(np.asarray(state.pipeline_state.qpos) - qpos0).max() <= 5e-3  # gymnasium's reset noise
    assert len({tuple(o) for o in first_obs}) == B  # one draw per env

    ours = make_env("hopper", "mujoco", max_episode_steps=LIMIT)
    mine = ours.reset_to(np.asarray(state.pipeline_state.qpos), np.asarray(state.pipeline_state.qvel),
                         jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(mine.obs), first_obs)
    our_step = jax.jit(ours.step)

    actions = jax.random.uniform(jax.random.key(2), (STEPS, B, 3), minval=-1, maxval=1)
    actions = actions * jnp.array([0.05, 1.0, 1.0, 1.0])[None, :, None]  # env 0 runs into the time limit
    live, ended = np.ones(B, bool), np.zeros(B, int)
    for t in range(STEPS):
        state = step(state, actions[t])
        mine, tr = our_step(mine, actions[t])
        done, trunc = np.asarray(state.done) > 0, np.asarray(state.info["truncation"]) > 0
        np.testing.assert_allclose(np.asarray(state.reward)[live], np.asarray(tr.reward)[live], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(done[live], np.asarray(tr.terminated | tr.truncated)[live])
        np.testing.assert_array_equal(trunc[live], np.asarray(tr.truncated)[live])
        ending = live & done
        # brax's auto-reset restarts an ended env from its first state; before that the two agree
        np.testing.assert_allclose(np.asarray(state.obs)[ending], first_obs[ending], rtol=1e-6)
        going = live & ~done
        np.testing.assert_allclose(np.asarray(state.obs)[going], np.asarray(tr.next_obs)[going], rtol=1e-4, atol=2e-4)
        ended[ending] = t + 1
        live &= ~done
    assert ended[0] == LIMIT and not live.any(), ended  # a time limit (env 0) and terminations

