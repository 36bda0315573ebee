"""experiments/benchmarks/precision_gap.py: the same states and sampled actions at every precision,
so the float32 run against itself differs by nothing and bfloat16 only by its rounding; the
critic loss's gradient repeats exactly at float32, and float16's rounding keeps it closer than bfloat16's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scripts import load_script

from upq_jax.agents import cql

pg = load_script("experiments/benchmarks/precision_gap.py", "precision_gap")


@pytest.mark.slow  # a benchmark script's check, ~25 s of compiling
def test_the_gap_at_one_precision_is_the_cql_losss_and_bfloat16_only_rounds_it():
    cfg = cql.CQLConfig(pg.AgentSpec(5, 2, (32, 32)))
    state = cql.init(jax.random.key(0), cfg)
    k_obs, k_next, k_act = jax.random.split(jax.random.key(1), 3)
    obs, next_obs = jax.random.normal(k_obs, (64, 5)), jax.random.normal(k_next, (64, 5))
    action = jax.random.uniform(k_act, (64, 2), minval=-1.0, maxval=1.0)
    reward = jax.random.normal(jax.random.key(4), (64,))
    args = (state.actor, state.critic, obs, next_obs, action, reward, jax.random.key(2))
    gap, q, every, grad, dq_da = pg.critic_numbers(cfg.spec, "float32", *args)
    assert every.shape == (2, 1 + 3 * pg.NUM_RANDOM, 64) and dq_da.shape == (64, 2)
    assert q == float(jnp.mean(every[:, 0]))
    assert grad.shape == (sum(x.size for x in jax.tree.leaves(state.critic)),) and np.linalg.norm(grad) > 0
    again = pg.critic_numbers(cfg.spec, "float32", *args)
    assert again[0] == gap and np.array_equal(again[2], every)  # the actions depend on the key alone
    assert np.array_equal(again[3], grad) and np.array_equal(again[4], dq_da)
    gap16, _, every16, grad16, _ = pg.critic_numbers(cfg.spec, "bfloat16", *args)
    err = np.abs(every16 - every)
    assert 0 < err.max() <= 0.05 * np.abs(every).max() + 1e-3 and abs(gap16 - gap) < 0.05
    _, _, every_f16, grad_f16, _ = pg.critic_numbers(cfg.spec, "float16-activations", *args)
    assert 0 < np.abs(every_f16 - every).max() < err.max()
    assert 0 < np.linalg.norm(grad_f16 - grad) < np.linalg.norm(grad16 - grad)
    other = pg.critic_numbers(cfg.spec, "float32", *args[:-1], jax.random.key(3))
    assert not np.array_equal(other[2][:, 1:], every[:, 1:]) and np.array_equal(other[2][:, 0], every[:, 0])
