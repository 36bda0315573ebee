"""Evaluation against gymnasium and numpy: the deterministic ensemble policy is tanh(mean_i mu_i)
(not mean_i tanh(mu_i)), each agent's is tanh(mu_i), and the returns of the jitted rollouts
(fine-tuning's evaluation over runs, pretraining's agents-and-ensemble evaluation) are those of
gymnasium's Hopper-v4 played from the same initial states with the actions numpy computes.

The actors' means are of order one and differ between members (output layers set by hand),
where tanh(mean) and mean(tanh) differ by about 0.1 per action dimension; freshly initialised
actors (|mu| ~ 3e-3) could not tell them apart.
"""

import warnings

import gymnasium as gym
import jax
import jax.numpy as jnp
import npref
import numpy as np

from upq_jax.agents import ensemble as E
from upq_jax.envs import make_env
from upq_jax.networks import AgentSpec
from upq_jax.training import finetune as F
from upq_jax.training import pretrain

ENV = make_env("hopper", "mujoco", max_episode_steps=40)
SPEC = AgentSpec(ENV.obs_dim, ENV.action_dim, (16, 16))


def large_mean_actors(n, seed):
    """n actors [n, ...] whose means are of order one, differ between members and depend on obs."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(SPEC.init_actor, jax.random.key(0))
    hidden = {name: {"kernel": rng.normal(0.0, 1.0 / np.sqrt(s["kernel"].shape[0]), (n,) + s["kernel"].shape),
                     "bias": rng.normal(0.0, 0.1, (n,) + s["bias"].shape)}
              for name, s in shapes["MLP_0"].items()}
    out = f"Dense_{len(SPEC.hidden)}"
    a = SPEC.action_dim
    hidden[out]["kernel"] *= 0.3
    hidden[out]["bias"][:, :a] = rng.normal(0.0, 1.2, (n, a))  # member-specific mean offsets
    hidden[out]["bias"][:, a:] = -1.0
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), {"MLP_0": hidden})


def np_ensemble_action(actor, obs):
    mus = np.stack([npref.actor(npref.member(actor, i), obs)[0] for i in range(jax.tree.leaves(actor)[0].shape[0])])
    return np.tanh(mus.mean(0))


def gym_returns(starts, policy):
    """Gymnasium Hopper-v4 episodes from exact float64 (qpos, qvel) rows, `policy(obs [O]) -> action`,
    each to termination or ENV.max_episode_steps: (returns [E], lengths [E])."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("Hopper-v4")
    env.reset(seed=0)
    rets, lens = [], []
    for qpos, qvel in zip(*starts, strict=True):
        env.unwrapped.set_state(qpos, qvel)
        obs, ret, t = env.unwrapped._get_obs(), 0.0, 0
        while t < ENV.max_episode_steps:
            obs, r, term, _, _ = env.step(np.asarray(policy(obs), np.float32))
            ret, t = ret + r, t + 1
            if term:
                break
        rets.append(ret)
        lens.append(t)
    env.close()
    return np.array(rets), np.array(lens)


def starts_of(state):
    return ENV.impl.qpos_qvel_f64(state.physics)


def test_deterministic_ensemble_action_is_tanh_of_the_mean():
    actor = large_mean_actors(4, 0)
    obs = np.random.default_rng(1).normal(size=(64, SPEC.obs_dim))
    got = np.asarray(E.deterministic_ensemble_action(SPEC.actor_apply, actor, jnp.asarray(obs, jnp.float32)))
    want = np_ensemble_action(actor, obs)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    mus = np.stack([npref.actor(npref.member(actor, i), obs)[0] for i in range(4)])
    assert np.abs(mus).mean() > 0.7
    assert np.abs(np.tanh(mus).mean(0) - want).mean() > 0.05  # mean(tanh) would be told apart


def test_finetune_evaluation_returns_are_gymnasium_returns_of_tanh_mean_mu():
    """`finetune.make_eval_fn` over R = 2 runs of 3 members, 3 episodes each: every episode's
    return is gymnasium's under numpy's tanh(mean_i mu_i(obs))."""
    runs = [large_mean_actors(3, 10 + r) for r in range(2)]
    actor = jax.tree.map(lambda *x: jnp.stack(x), *runs)
    keys = jax.random.split(jax.random.key(5), 2)
    got = np.asarray(F.make_eval_fn(ENV, SPEC, 3)(actor, keys))
    assert got.shape == (2, 3)
    lengths = []
    for r in range(2):
        want, n = gym_returns(starts_of(ENV.reset(keys[r], 3)), lambda o, r=r: np_ensemble_action(runs[r], o[None])[0])
        np.testing.assert_allclose(got[r], want, rtol=1e-4)
        lengths += list(n)
    assert min(lengths) < ENV.max_episode_steps  # terminations are exercised


def test_pretrain_evaluation_is_each_agent_and_the_ensemble_on_gymnasium():
    """`pretrain.make_eval_fn`: agent i's episodes under tanh(mu_i), the ensemble's under
    tanh(mean_i mu_i), from the initial states its key gives."""
    n, e = 3, 2
    actor = large_mean_actors(n, 20)
    key = jax.random.key(6)
    agent_ret, ens_ret = (np.asarray(x) for x in pretrain.make_eval_fn(ENV, SPEC, e)(actor, key))
    assert agent_ret.shape == (n, e) and ens_ret.shape == (e,)
    k_agents, k_ens = jax.random.split(key)
    for i, k in enumerate(jax.random.split(k_agents, n)):
        mine = npref.member(actor, i)
        want, _ = gym_returns(starts_of(ENV.reset(k, e)), lambda o, p=mine: np.tanh(npref.actor(p, o[None])[0][0]))
        np.testing.assert_allclose(agent_ret[i], want, rtol=1e-4)
    want, _ = gym_returns(starts_of(ENV.reset(k_ens, e)), lambda o: np_ensemble_action(actor, o[None])[0])
    np.testing.assert_allclose(ens_ret, want, rtol=1e-4)
