"""upq_jax.bench.training's benchmark sweeps: a fresh agent or a shipped ensemble's members."""

import jax
import numpy as np
import pytest

from upq_jax.bench.training import finetune_inputs
from upq_jax.pipeline.ensembles import resolve_ensemble
from upq_jax.training import finetune as F
from upq_jax.training import pretrain

LOOP = F.LoopConfig(env_steps=10, updates=10, eval_episodes=2)


def test_a_benchmark_sweep_starts_from_the_shipped_ensembles_members_where_asked():
    env, spec, offline, states, hps = finetune_inputs(2, LOOP, size=64, epochs=1, precision="float16-activations",
                                                      ensemble="hopper-medium")
    _, params, _ = pretrain.load_ensemble(resolve_ensemble("hopper-medium"))
    assert spec.precision == "float16-activations" and spec.obs_dim == env.obs_dim == 11
    for run in range(2):  # every run starts from the members, critics as their own targets
        for ours, theirs in ((states.agent.actor, params["actor"]), (states.agent.critic, params["critic"]),
                             (states.agent.target_critic, params["critic"])):
            jax.tree.map(lambda a, b: np.testing.assert_array_equal(a[run], b), ours, theirs)
    _, fresh_spec, _, fresh, _ = finetune_inputs(2, LOOP, size=64, epochs=1)
    assert fresh_spec.precision == "default"
    assert not np.array_equal(jax.tree.leaves(fresh.agent.actor)[0], jax.tree.leaves(states.agent.actor)[0])


def test_an_ensemble_of_another_environment_is_refused():
    with pytest.raises(ValueError, match=r"ensemble dims \(11, 3\) do not match walker2d \(17, 6\)"):
        finetune_inputs(1, LOOP, env_name="walker2d", size=64, epochs=1, ensemble="hopper-medium")
