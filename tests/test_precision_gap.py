"""experiments/benchmarks/precision_gap.py: the same states and sampled actions at every precision,
so the float32 run against itself differs by nothing and bfloat16 only by its rounding."""

import jax
import jax.numpy as jnp
import numpy as np
from scripts import load_script

from upq_jax.agents import cql

pg = load_script("experiments/benchmarks/precision_gap.py", "precision_gap")


def test_the_gap_at_one_precision_is_the_cql_losss_and_bfloat16_only_rounds_it():
    cfg = cql.CQLConfig(pg.AgentSpec(5, 2, (32, 32)))
    state = cql.init(jax.random.key(0), cfg)
    k_obs, k_next, k_act = jax.random.split(jax.random.key(1), 3)
    obs, next_obs = jax.random.normal(k_obs, (64, 5)), jax.random.normal(k_next, (64, 5))
    action = jax.random.uniform(k_act, (64, 2), minval=-1.0, maxval=1.0)
    args = (state.actor, state.critic, obs, next_obs, action, jax.random.key(2))
    gap, q, every = pg.critic_numbers(cfg.spec, "float32", *args)
    assert every.shape == (2, 1 + 3 * pg.NUM_RANDOM, 64)
    assert q == float(jnp.mean(every[:, 0]))
    again = pg.critic_numbers(cfg.spec, "float32", *args)
    assert again[0] == gap and np.array_equal(again[2], every)  # the actions depend on the key alone
    gap16, _, every16 = pg.critic_numbers(cfg.spec, "bfloat16", *args)
    err = np.abs(every16 - every)
    assert 0 < err.max() <= 0.05 * np.abs(every).max() + 1e-3 and abs(gap16 - gap) < 0.05
    other = pg.critic_numbers(cfg.spec, "float32", *args[:-1], jax.random.key(3))
    assert not np.array_equal(other[2][:, 1:], every[:, 1:]) and np.array_equal(other[2][:, 0], every[:, 0])
