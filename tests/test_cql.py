"""CQL: the conservative term against numpy; vmapped agents equal single agents; the gap opens
(the whole update and the Lagrange multiplier's direction: test_updates_numpy.py)."""

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest
from scipy.special import logsumexp

from upq_jax import pytree
from upq_jax.agents import cql
from upq_jax.bench import random_batch
from upq_jax.networks import AgentSpec
from upq_jax.types import Transition

SPEC = AgentSpec(4, 2, (16, 16))


def batch_of(key, b=32, spec=SPEC):
    return random_batch(key, spec, b)


@pytest.mark.slow  # test_updates_numpy.py checks the conservative term inside a whole update in the fast tier
@pytest.mark.parametrize("temperature", [1.0, 0.5])
def test_conservative_gap_matches_numpy(temperature):
    critic = SPEC.init_critic(jax.random.key(0))
    critic = jax.tree.map(lambda x: x + 0.2 * jax.random.normal(jax.random.key(1), x.shape), critic)
    batch = batch_of(jax.random.key(2))
    rng = np.random.default_rng(0)
    K, B, A = 10, 32, SPEC.action_dim
    rand_a = rng.uniform(-1, 1, (K, B, A))
    curr_a, next_a = np.tanh(rng.normal(size=(K, B, A))), np.tanh(rng.normal(size=(K, B, A)))
    curr_lp, next_lp = rng.normal(size=(K, B)), rng.normal(size=(K, B))
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    values = jax.jit(cql.critic_values, static_argnums=0)
    q_data, q_rand, q_next, q_curr = values(SPEC, critic, batch.obs, batch.next_obs, batch.action,
                                            f32(rand_a), f32(next_a), f32(curr_a))
    gap = jax.jit(cql.conservative_gap, static_argnums=6)(q_data, q_rand, q_next, q_curr, f32(next_lp), f32(curr_lp),
                                                          A, jnp.float32(temperature))
    # numpy: official CQL's cat_q per head, next actions scored at s'.
    obs, nobs = np.asarray(batch.obs, np.float64), np.asarray(batch.next_obs, np.float64)
    ref = []
    qd = npref.twin_q(critic, obs, np.asarray(batch.action))
    for h in range(2):
        q_r = np.stack([npref.twin_q(critic, obs, rand_a[k])[h] for k in range(K)]) - np.log(0.5**A)
        q_n = np.stack([npref.twin_q(critic, nobs, next_a[k])[h] for k in range(K)]) - next_lp
        q_c = np.stack([npref.twin_q(critic, obs, curr_a[k])[h] for k in range(K)]) - curr_lp
        cat = np.concatenate([q_r, q_n, q_c], 0)
        ref.append((temperature * logsumexp(cat / temperature, axis=0)).mean() - qd[h].mean())
    np.testing.assert_allclose(gap, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.slow  # two CQL programs; the sweep's vmap over runs is checked in the fast tier (test_finetune)
def test_vmapped_agents_equal_single_agents():
    cfg = cql.CQLConfig(SPEC, num_random=3, bc_steps=2)
    hp = cql.CQLHParams.create(SPEC.action_dim)
    keys = jax.random.split(jax.random.key(0), 3)
    states = jax.vmap(cql.init, in_axes=(0, None))(keys, cfg)
    batches = jax.vmap(batch_of)(jax.random.split(jax.random.key(1), 3))
    step_keys = jax.random.split(jax.random.key(2), (4, 3))

    def run(states, batches, step_keys, vmapped):
        upd = jax.vmap(cql.update, in_axes=(0, 0, 0, None)) if vmapped else cql.update
        for k in step_keys:  # 4 steps: crosses the BC -> Q switch at step 2
            states, _ = jax.jit(upd)(states, batches, k, hp)
        return states

    together = run(states, batches, step_keys, True)
    for i in range(3):
        alone = run(pytree.index(states, i), pytree.index(batches, i), step_keys[:, i], False)
        for a, b in zip(jax.tree.leaves(pytree.index(together, i)), jax.tree.leaves(alone), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # a learning check (hundreds of updates); the fast tier checks the update's math
def test_cql_gap_opens_on_good_policy_data():
    """On data of one good deterministic policy, Q(s, a_data) ends above Q(s, a_random)."""
    spec = AgentSpec(3, 1, (32, 32))
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2048, 3)).astype(np.float32)
    act = np.tanh(obs[:, :1]).astype(np.float32)  # the "expert" action
    rew = (1.0 - (act[:, 0] - np.tanh(obs[:, 0])) ** 2).astype(np.float32)
    data = Transition(jnp.asarray(obs), jnp.asarray(act), jnp.asarray(rew), jnp.asarray(np.roll(obs, 1, 0)),
                      jnp.zeros(2048, bool), jnp.zeros(2048, bool))
    cfg = cql.CQLConfig(spec, num_random=4, bc_steps=100)
    hp = cql.CQLHParams.create(1, critic_lr=1e-3, actor_lr=1e-3)

    def body(st, k):
        kb, ku = jax.random.split(k)
        idx = jax.random.randint(kb, (128,), 0, 2048)
        return cql.update(st, jax.tree.map(lambda x: x[idx], data), ku, hp)

    st, m = jax.jit(lambda s, ks: jax.lax.scan(body, s, ks))(cql.init(jax.random.key(0), cfg),
                                                             jax.random.split(jax.random.key(1), 600))
    q_data = np.asarray(m["q_data"][-50:]).mean()
    q_rand = np.asarray(m["q_random"][-50:]).mean()
    assert np.all(np.isfinite(np.asarray(m["critic_loss"])))
    assert q_data - q_rand > 1.0, (q_data, q_rand)


@pytest.mark.slow  # test_evaluate.py checks this evaluation against gymnasium in the fast tier
def test_pretrain_eval_in_one_batch_equals_each_policy_alone():
    """The (N + 1) E evaluation episodes step in one env batch; each agent's and the ensemble's
    returns equal those of rolling each deterministic policy out on its own."""
    from upq_jax.envs import make_env
    from upq_jax.training import pretrain
    from upq_jax.training.evaluate import episode_returns

    env = make_env("hopper", "mujoco", max_episode_steps=40)
    spec = AgentSpec(env.obs_dim, env.action_dim, (32, 32))
    states = pretrain.init_agents(jax.random.key(0), cql.CQLConfig(spec), 3)
    key = jax.random.key(1)
    agent_ret, ens_ret = pretrain.make_eval_fn(env, spec, 2)(states.actor, key)
    k_agents, k_ens = jax.random.split(key)
    for i, k in enumerate(jax.random.split(k_agents, 3)):
        actor_i = jax.tree.map(lambda x, i=i: x[i], states.actor)
        alone, _ = episode_returns(env, lambda p, o: jnp.tanh(spec.actor_apply(p, o)[0]), actor_i, k, 2)
        np.testing.assert_allclose(agent_ret[i], alone, rtol=1e-5)
    mean_mu = lambda p, o: jnp.tanh(jnp.mean(jax.vmap(spec.actor_apply, in_axes=(0, None))(p, o)[0], 0))  # noqa: E731
    alone, _ = episode_returns(env, mean_mu, states.actor, k_ens, 2)
    np.testing.assert_allclose(ens_ret, alone, rtol=1e-5)
    assert agent_ret.shape == (3, 2) and ens_ret.shape == (2,)


def test_q_bound_is_the_discounted_reward_bound_and_names_the_first_agent_past_it():
    from upq_jax.training.pretrain import diverging_agent, q_bound

    assert q_bound(np.array([-3.0, 2.0, 0.5]), 0.99, 2.0) == pytest.approx(2 * 3.0 / 0.01)
    assert q_bound(np.array([0.2, -0.1]), 0.9, 1.0) == pytest.approx(1.0 / 0.1)  # the floor of 1 on max|r|
    assert q_bound(np.array([5.0]), 0.99, 0.0) == float("inf")
    assert diverging_agent(np.array([250.0, -700.0, 800.0]), 600.0) == 1
    assert diverging_agent(np.array([250.0, -599.0]), 600.0) is None
    assert diverging_agent(np.array([1e30]), float("inf")) is None


@pytest.mark.parametrize("floor", [-20.0, -5.0])
def test_the_actor_clips_its_log_std_at_the_specs_floor(floor):
    spec = AgentSpec(3, 2, (8,), log_std_min=floor)
    params = spec.init_actor(jax.random.key(0))
    out = params["MLP_0"]["Dense_1"]
    params["MLP_0"]["Dense_1"] = {"kernel": out["kernel"] * 0, "bias": jnp.array([0.3, -0.4, -100.0, 1.0])}
    mu, log_std = spec.actor_apply(params, jnp.ones((5, 3)))
    np.testing.assert_array_equal(np.asarray(log_std), np.tile([floor, 1.0], (5, 1)))
    np.testing.assert_array_equal(np.asarray(mu), np.tile(np.float32([0.3, -0.4]), (5, 1)))
    with pytest.raises(ValueError, match="log_std_min must be below the log std's ceiling 2.0, got 2.0"):
        AgentSpec(3, 2, log_std_min=2.0)


def test_the_cloning_steps_actor_does_not_depend_on_the_critic():
    """During behaviour cloning the actor's step is the same with a critic whose weights are
    non-finite (no NaN reaches it through the unused Q term); after it the critic moves it."""
    cfg = cql.CQLConfig(SPEC, num_random=2, bc_steps=1)
    hp = cql.CQLHParams.create(SPEC.action_dim)
    state, batch, key = cql.init(jax.random.key(0), cfg), batch_of(jax.random.key(1)), jax.random.key(2)
    step = jax.jit(cql.update)
    broken = state.replace(critic=jax.tree.map(lambda x: x * jnp.inf, state.critic))
    other = state.replace(critic=SPEC.init_critic(jax.random.key(3)))
    cloned = [step(s, batch, key, hp)[0].actor for s in (state, broken, other)]
    for leaves in zip(*map(jax.tree.leaves, cloned), strict=True):
        assert np.all(np.isfinite(leaves[1]))
        np.testing.assert_array_equal(leaves[0], leaves[1])
        np.testing.assert_array_equal(leaves[0], leaves[2])
    after = [step(s.replace(step=jnp.ones((), jnp.int32)), batch, key, hp)[0].actor for s in (state, other)]
    assert any(not np.array_equal(x, y) for x, y in zip(*map(jax.tree.leaves, after), strict=True))


def test_normalised_agents_see_the_observation_less_its_mean_over_its_std():
    """AgentSpec.obs_mean / obs_std (CORL's state normalisation): the actor and both critics of
    a normalised spec on obs are the plain spec's networks on (obs - mean) / std, the same
    parameters (numpy reference)."""
    mean, std = (0.5, -1.0, 2.0, 0.0), (2.0, 0.5, 1.0, 4.0)
    norm = AgentSpec(4, 2, (16, 16), obs_mean=mean, obs_std=std)
    k = jax.random.split(jax.random.key(0), 4)
    actor, critic = SPEC.init_actor(k[0]), SPEC.init_critic(k[1])
    obs, act = jax.random.normal(k[2], (7, 4)) * 3, jnp.tanh(jax.random.normal(k[3], (7, 2)))
    seen = jnp.asarray((np.asarray(obs) - np.array(mean)) / np.array(std), jnp.float32)
    for got, want in ((norm.actor_apply(actor, obs), SPEC.actor_apply(actor, seen)),
                      (norm.critic_apply(critic, obs, act), SPEC.critic_apply(critic, seen, act)),
                      (norm.critic_apply(critic, obs, act, copy_input=True), SPEC.critic_apply(critic, seen, act))):
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-5, atol=1e-6)
    assert jax.tree.structure(norm.init_actor(k[0])) == jax.tree.structure(actor)  # no new parameters
    assert hash(norm) != hash(SPEC) and norm.obs_mean == mean  # static: compiled into its programs
    with pytest.raises(ValueError, match="needs both obs_mean and obs_std, or neither"):
        AgentSpec(4, 2, obs_mean=mean)
    with pytest.raises(ValueError, match="obs_dim = 4 values each, got 3 and 4"):
        AgentSpec(4, 2, obs_mean=mean[:3], obs_std=std)
    with pytest.raises(ValueError, match="obs_std must be positive and finite"):
        AgentSpec(4, 2, obs_mean=mean, obs_std=(1.0, 0.0, 1.0, 1.0))


def test_rlkit_init_starts_the_networks_as_the_official_cql_code():
    """init_scheme "rlkit": every hidden kernel U(+-1/sqrt(its output width)) (rlkit's fanin_init
    reads a torch weight's first dimension), hidden biases 0.1, the policy's output layer
    U(+-1e-3) and the critics' U(+-3e-3), kernel and bias; "torch" (the default) is the spec's
    own init, unchanged."""
    spec = AgentSpec(17, 6, (256, 256))
    key = jax.random.key(3)
    torch = cql.init(key, cql.CQLConfig(spec))
    k_actor, k_critic = jax.random.split(key)
    for got, want in ((torch.actor, spec.init_actor(k_actor)), (torch.critic, spec.init_critic(k_critic))):
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(a, b)
    rl = cql.init(key, cql.CQLConfig(spec, init_scheme="rlkit"))
    for tree, out_scale in ((rl.actor["MLP_0"], 1e-3), (rl.critic["VmapMLP_0"], 3e-3)):
        for name in ("Dense_0", "Dense_1"):
            k = np.asarray(tree[name]["kernel"])
            bound = 1 / np.sqrt(k.shape[-1])  # 1/16 at width 256, the first layer's too
            assert np.abs(k).max() <= bound and np.abs(k).max() > 0.99 * bound, name
            assert k.std() == pytest.approx(bound / np.sqrt(3), rel=0.03), name
            np.testing.assert_array_equal(np.asarray(tree[name]["bias"]), np.float32(0.1))
        for part in ("kernel", "bias"):
            x = np.abs(np.asarray(tree["Dense_2"][part]))
            assert x.max() <= out_scale and x.max() > 0.5 * out_scale, part
    np.testing.assert_array_equal(np.asarray(rl.target_critic["VmapMLP_0"]["Dense_0"]["kernel"]),
                                  np.asarray(rl.critic["VmapMLP_0"]["Dense_0"]["kernel"]))
    with pytest.raises(ValueError, match=r"unknown initialisation 'xavier'; valid: torch, rlkit"):
        cql.CQLConfig(spec, init_scheme="xavier")
