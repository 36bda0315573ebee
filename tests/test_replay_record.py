"""A behaviour run's replay buffer, recorded as actions and episode starts, re-simulates bit for bit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from upq_jax import pytree
from upq_jax.agents import sac
from upq_jax.data.replay_record import from_stream, load_record, resimulate, save_record
from upq_jax.envs import make_env
from upq_jax.networks import AgentSpec
from upq_jax.replay import density
from upq_jax.training import finetune as F
from upq_jax.types import Transition

pytestmark = pytest.mark.slow  # three recorded epochs compiled cold (~20 s); no mutation needs them


def empty(obs_dim, action_dim):
    z = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    return Transition(z(0, obs_dim), z(0, action_dim), z(0), z(0, obs_dim), jnp.zeros(0, bool), jnp.zeros(0, bool))


@pytest.fixture(scope="module")
def stream():
    """Three epochs of an rlkit-style SAC run on hopper (episodes of at most 12 steps, 40 steps an
    epoch, fresh episodes each epoch, float16 actions): the ring and each step's prior state."""
    env = make_env("hopper", "mujoco", max_episode_steps=12)
    spec = AgentSpec(env.obs_dim, env.action_dim, (16, 16))
    loop = F.LoopConfig(env_steps=40, updates=3, batch_size=8, sampling="online", reset_each_epoch=True,
                        quantize_actions=True, record_starts=True)
    offline = empty(env.obs_dim, env.action_dim)
    st = F.init_runs(jax.random.key(0)[None], sac.init(jax.random.key(1), spec), offline, env, loop, capacity=200,
                     density_hidden=(8,))
    hp = pytree.stack([F.FinetuneHParams(sac.hparams(env.action_dim), density.DensityHParams.create())])
    epoch = F.make_epoch_fn(env, loop)
    qpos, qvel = [], []
    for _ in range(3):
        st, m = epoch(st, hp, offline, 1)
        q, v = m["starts"]
        qpos.append(np.asarray(q)[0, :, 0])
        qvel.append(np.asarray(v)[0, :, 0])
    ring = jax.tree.map(lambda x: np.asarray(x[0, :120]), st.replay.online)
    return env, ring, np.concatenate(qpos), np.concatenate(qvel)


def test_the_stream_has_cuts_terminations_and_time_limits(stream):
    env, ring, _, _ = stream
    assert ring.truncated[[39, 79, 119]].all()  # each epoch's last step is cut (fresh episodes follow)
    assert ring.terminated.any() and ring.truncated.sum() > 3  # hopper falls, and 12-step limits are hit
    np.testing.assert_array_equal(ring.action.astype(np.float16).astype(np.float32), ring.action)


def test_resimulated_buffer_is_the_run_bit_for_bit(stream, tmp_path):
    env, ring, qpos, qvel = stream
    rec = from_stream("hopper", ring.action, ring.obs, ring.reward, ring.terminated, ring.truncated, qpos, qvel,
                      {"note": "test"}, max_episode_steps=12)
    assert rec.starts[0] == 0 and {40, 80} <= set(rec.starts.tolist())
    rec = load_record(save_record(tmp_path / "hopper-replay.npz", rec))
    rows = resimulate(rec)
    for key, want in (("observations", ring.obs), ("actions", ring.action), ("next_observations", ring.next_obs),
                      ("rewards", ring.reward), ("terminals", ring.terminated)):
        np.testing.assert_array_equal(rows[key], want, err_msg=key)
    np.testing.assert_array_equal(rows["timeouts"], ring.truncated & ~ring.terminated)
    np.testing.assert_array_equal(rows["infos/qpos"].astype(np.float32), qpos)
    # a prefix is the same rows, its last step a time-out unless it terminates
    part = resimulate(rec, 55)
    np.testing.assert_array_equal(part["rewards"], ring.reward[:55])
    assert part["timeouts"][-1] == (not ring.terminated[54])


def test_a_record_of_other_physics_is_refused(stream):
    env, ring, qpos, qvel = stream
    rec = from_stream("hopper", ring.action, ring.obs, ring.reward, ring.terminated, ring.truncated, qpos, qvel,
                      max_episode_steps=12)
    rec.meta["buffer_sha256"] = "0" * 64
    with pytest.raises(ValueError, match="differs from the recorded run"):
        resimulate(rec)
    early = type(rec)(rec.env_name, rec.actions, rec.starts, rec.start_qpos, rec.start_qvel,
                      {**rec.meta, "max_episode_steps": 5})
    with pytest.raises(ValueError, match="ended at step 4, the recorded one at"):
        resimulate(early)
    with pytest.raises(ValueError, match="not float16-exact"):
        from_stream("hopper", ring.action + 1e-4, ring.obs, ring.reward, ring.terminated, ring.truncated, qpos, qvel)
    with pytest.raises(ValueError, match="holds 120 steps; asked for 121"):
        resimulate(rec, 121)
