"""upq_jax.envs.gym_vector: a gymnasium VectorEnv over the mujoco backend, against gymnasium's own
SyncVectorEnv of Hopper-v4 (same start states, same actions), in both autoreset modes, with
gymnasium's space checks, determinism checks and its vector wrappers."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.utils.passive_env_checker import check_obs
from gymnasium.vector import AutoresetMode

from upq_jax.envs.gym_vector import GymVectorEnv

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
B, STEPS, LIMIT = 4, 60, 25


def gym_envs(mode):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # v4 envs are deprecated in gymnasium 1.x
        return gym.vector.SyncVectorEnv([lambda: gym.make("Hopper-v4", max_episode_steps=LIMIT)] * B,
                                        autoreset_mode=mode)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_steps_as_gymnasiums_sync_vector_env(mode):
    ref = gym_envs(mode)
    ref_obs, _ = ref.reset(seed=0)
    qpos = np.stack([e.unwrapped.data.qpos.copy() for e in ref.envs])
    qvel = np.stack([e.unwrapped.data.qvel.copy() for e in ref.envs])
    env = GymVectorEnv("hopper", B, autoreset_mode=mode, max_episode_steps=LIMIT)
    obs, info = env.reset(seed=0, options={"qpos": qpos, "qvel": qvel})
    assert info == {} and env.metadata["autoreset_mode"] == mode
    np.testing.assert_array_equal(obs, ref_obs.astype(np.float32))
    rng = np.random.default_rng(1)
    scale = np.array([0.05, 1.0, 1.0, 1.0])[:, None]  # env 0 barely moves: it runs into the time limit
    live = np.ones(B, bool)  # envs still in their first episode (then their noise differs from gymnasium's)
    ended = np.zeros(B, int)
    for t in range(STEPS):
        action = (rng.uniform(-1, 1, (B, 3)) * scale).astype(np.float32)
        o, r, term, trunc, info = env.step(action)
        ro, rr, rterm, rtrunc, rinfo = ref.step(action)
        check_obs(o, env.observation_space, "step")
        assert r.dtype == np.float64 and term.dtype == trunc.dtype == np.bool_ and r.shape == term.shape == (B,)
        same = live & ~(term | trunc) if mode == AutoresetMode.SAME_STEP else live  # SAME_STEP: new episodes' obs
        np.testing.assert_array_equal(o[same], ro[same].astype(np.float32), err_msg=f"step {t}")
        np.testing.assert_array_equal(r[live], rr[live].astype(np.float32).astype(np.float64))
        np.testing.assert_array_equal(term[live], rterm[live])
        np.testing.assert_array_equal(trunc[live], rtrunc[live])
        done = (term | trunc) & live
        if mode == AutoresetMode.SAME_STEP:
            np.testing.assert_array_equal(info.get("_final_obs", np.zeros(B, bool)), term | trunc)
            for i in np.flatnonzero(done):
                np.testing.assert_array_equal(info["final_obs"][i], rinfo["final_obs"][i].astype(np.float32))
        ended[done] = t + 1
        live &= ~done
    assert ended[0] == LIMIT and not live.any(), ended  # a truncation (env 0) and ends in every env
    ref.close()


def test_next_step_autoreset_returns_the_new_episode_then_steps_it():
    env = GymVectorEnv("hopper", 2, max_episode_steps=3)
    env.reset(seed=5)
    for _ in range(3):
        o, r, term, trunc, _ = env.step(np.zeros((2, 3), np.float32))
    assert trunc.all() and not term.any()
    first, r, term, trunc, _ = env.step(np.ones((2, 3), np.float32))  # ignored: the new episodes' start
    assert (r == 0).all() and not (term | trunc).any()
    assert np.abs(first[:, 5:]).max() < 0.01  # gymnasium's reset noise: velocities within 0.005 of 0
    o, r, term, trunc, _ = env.step(np.zeros((2, 3), np.float32))
    assert (r != 0).all() and not np.array_equal(o, first)


def test_gymnasium_checks_determinism_and_wrappers():
    env = GymVectorEnv("hopper", B)
    assert env.single_observation_space == gym.spaces.Box(-np.inf, np.inf, (11,), np.float32)
    assert env.single_action_space == gym.spaces.Box(-1, 1, (3,), np.float32)
    assert env.observation_space.shape == (B, 11) and env.action_space.shape == (B, 3)
    obs_a, _ = env.reset(seed=7)
    check_obs(obs_a, env.observation_space, "reset")
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(5)]
    first = [env.step(a) for a in actions]
    obs_b, _ = env.reset(seed=7)  # same seed: same start and the same steps
    assert data_equivalence(obs_a, obs_b, exact=True)
    second = [env.step(a) for a in actions]
    assert data_equivalence(first, second, exact=True)
    kept = first[0][0].copy()
    env.step(actions[0])
    np.testing.assert_array_equal(first[0][0], kept)  # returned arrays are not reused
    assert not np.array_equal(env.reset(seed=8)[0], obs_a)
    with pytest.raises(ValueError, match="actions must have shape"):
        env.step(np.zeros((B, 2)))
    with pytest.raises(ValueError, match="seed must be one int"):
        env.reset(seed=[1, 2, 3, 4])
    with pytest.raises(ValueError, match="qpos and qvel together"):
        env.reset(options={"qpos": np.zeros((B, 6))})
    wrapped = gym.wrappers.vector.RecordEpisodeStatistics(gym.wrappers.vector.ClipAction(
        GymVectorEnv("hopper", 2, max_episode_steps=10)))
    wrapped.reset(seed=0)
    for _ in range(10):
        *_, info = wrapped.step(np.full((2, 3), 5.0, np.float32))  # clipped to 1
    assert info["_episode"].all() and (info["episode"]["l"] <= 10).all()
