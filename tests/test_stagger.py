"""The staggered fine-tuning schedule (`upq_jax.training.stagger`): two halves of the runs half an
epoch apart make the runs of the sequential schedule, epoch by epoch."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from upq_jax import config as C
from upq_jax import pytree
from upq_jax.agents import upq
from upq_jax.bench.common import random_dataset
from upq_jax.envs import make_env
from upq_jax.networks import AgentSpec
from upq_jax.replay import density
from upq_jax.training import finetune as F
from upq_jax.training import stagger

EPOCHS = 3


def _leaves(tree):
    keys = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x  # noqa: E731
    return [np.asarray(x) for x in jax.tree.leaves(jax.tree.map(keys, tree))]


@pytest.fixture(scope="module")
def sweep():
    """4 runs (betas differ), episodes of at most 30 steps: an epoch collects 20 env steps and
    makes 25 updates, so the collection envs stand still for its last 5 updates and the
    evaluation's episodes run on after the first chunk."""
    env = make_env("hopper", "mujoco", max_episode_steps=30)
    spec = AgentSpec(env.obs_dim, env.action_dim, (16, 16))
    offline = random_dataset(jax.random.key(0), env.obs_dim, env.action_dim, 1000).transitions
    agent = upq.init(jax.random.key(1), upq.UPQConfig(spec, 2))
    loop = F.LoopConfig(env_steps=20, updates=25, batch_size=16, density_batch_size=16, eval_episodes=2,
                        eval_in="train")
    states = F.init_runs(jax.random.split(jax.random.key(2), 4), agent, offline, env, loop, capacity=200)
    hps = pytree.stack([F.FinetuneHParams(upq.UPQHParams.create(env.action_dim, beta=0.05 * i),
                                          density.DensityHParams.create()) for i in range(4)])
    return env, loop, offline, states, hps


def eval_keys(e):
    return None if e == 1 else jax.random.split(jax.random.key(10 + e), 4)  # epoch 1 evaluates nothing


def test_staggered_epochs_make_the_sequential_runs(sweep):
    env, loop, offline, states, hps = sweep
    seq, seq_rows = states, []
    for e in range(EPOCHS):
        keys = eval_keys(e)
        fn = F.make_epoch_fn(env, loop, evaluate=keys is not None)
        seq, m = fn(seq, hps, offline, 2 if e == 0 else 1, *(() if keys is None else (keys,)))
        seq_rows.append(jax.tree.map(np.asarray, m))
    st, epoch = stagger.split(states), stagger.make_epoch(env, loop, EPOCHS)
    for e in range(EPOCHS):
        st, m, before, after = epoch(st, hps, offline, e, 2 if e == 0 else 1, eval_keys(e))
        m = jax.tree.map(np.asarray, m)
        assert np.asarray(before).tolist() == [20 * e] * 4 and np.asarray(after).tolist() == [20 * (e + 1)] * 4
        assert ("eval_return" in m) == (e != 1) and set(m) == set(seq_rows[e])
        assert np.asarray(st.a.env_steps).tolist() == [20 * (e + 2)] * 2 if e + 1 < EPOCHS else [20 * EPOCHS] * 2
        for k, v in m.items():  # the episodes (collections and evaluations) step for step the same
            if k in ("eval_return", "train_episodes", "train_return_sum"):
                np.testing.assert_array_equal(v, seq_rows[e][k], err_msg=f"epoch {e} {k}")
            else:  # the means of the update metrics: XLA may sum them in another order
                np.testing.assert_allclose(v, seq_rows[e][k], rtol=1e-5, atol=1e-7, err_msg=f"epoch {e} {k}")
    final = stagger.runs(st)
    assert jax.tree.structure(final) == jax.tree.structure(seq)
    for a, b in zip(_leaves(final), _leaves(seq), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    ring = (final.replay.online.obs, seq.replay.online.obs)
    np.testing.assert_array_equal(*ring)  # the same online transitions, in the same slots


@pytest.mark.parametrize("reset_each_epoch", [False, True])
def test_a_collection_beside_training_is_the_collection_alone(sweep, reset_each_epoch):
    """`train_beside_collection` = `train` of one run and `collect` of another, in one program
    (episodes running on, or fresh ones each epoch with the last cut)."""
    env, loop, offline, states, hps = sweep
    loop = dataclasses.replace(loop, reset_each_epoch=reset_each_epoch)
    a, b = stagger.halves(states)
    hp_a, _ = stagger.halves(hps)
    keys = jax.random.split(jax.random.key(5), 2)
    a2, m, b2, stats = F.make_beside_fn(env, loop, True)(a, hp_a, b, offline, 1, keys)
    a_alone, m_alone = F.make_epoch_fn(env, loop, "train", evaluate=True)(a, hp_a, offline, 1, keys)
    b_alone, stats_alone = F.make_epoch_fn(env, loop, "collect")(b, hp_a, offline, 1)
    np.testing.assert_array_equal(m["eval_return"], m_alone["eval_return"])
    for k in stats_alone:
        np.testing.assert_array_equal(stats[k], stats_alone[k])
    ring = (b2.replay.online.truncated, b_alone.replay.online.truncated)
    np.testing.assert_array_equal(*ring)
    assert np.asarray(ring[0])[:, 19].all() == reset_each_epoch  # the collection's last step: cut or not
    first = np.asarray(b2.replay.online.obs)[:, 0]  # the collection's first step: a fresh episode or the running one
    assert (not np.allclose(first, np.asarray(b.env.obs)[:, 0])) == reset_each_epoch
    for x, y in zip(_leaves((a2, b2)), _leaves((a_alone, b_alone)), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)
    assert not np.array_equal(np.asarray(b2.env.obs), np.asarray(b.env.obs))  # it did collect


def test_the_schedule_refuses_what_it_cannot_run(sweep):
    env, loop, offline, states, hps = sweep
    with pytest.raises(ValueError, match="env_steps <= updates, got 30 > 25"):
        F.train_beside_collection(pytree.index(states, 0), pytree.index(hps, 0), pytree.index(states, 1), offline,
                                  1, dataclasses.replace(loop, env_steps=30), env)
    with pytest.raises(ValueError, match="even number of runs, got 3"):
        stagger.split(jax.tree.map(lambda x: x[:3], states))
    staggered = C.FinetuneConfig(schedule="staggered")
    C.check_schedule(staggered)  # the paper's sweep: 4 betas x 1 seed, 1000 env steps, 1000 updates
    for cfg, message in [
        (dataclasses.replace(staggered, betas=(0.1, 0.0, 0.01)), "needs an even number of runs, got 3 (1 seeds x 3"),
        (dataclasses.replace(staggered, eval_on="host"), "--finetune.eval-on must be auto or train, got host"),
        (dataclasses.replace(staggered, updates_per_epoch=500), "(1000) must not exceed --finetune.updates-per-epoch"),
        (dataclasses.replace(staggered, schedule="parallel"), "must be sequential or staggered, got 'parallel'"),
    ]:
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            C.check_schedule(cfg)


def test_the_sequential_schedule_keeps_the_fingerprints_of_stages_made_before_it_existed():
    as_before = C.FinetuneConfig(reset_each_epoch=False)  # episodes ran on across epochs before the field
    assert C.fingerprint(as_before, "x") == "54be54de7f689b03"  # as before the fields were added
    data, pre, fine = C.preset("paper")  # at TF32, the pretraining's precision default before float16-activations
    fine = dataclasses.replace(fine, reset_each_epoch=False)
    assert C.fingerprint(data, dataclasses.replace(pre, precision="default"), fine) == "7d0e351b1413a3a6"
    assert C.fingerprint(dataclasses.replace(as_before, schedule="staggered"), "x") != "54be54de7f689b03"
    assert C.fingerprint(dataclasses.replace(as_before, density_init="rlkit"), "x") != "54be54de7f689b03"
    written_before = C.to_dict(as_before)
    del written_before["density_init"]  # a config.json from before the field: its density nets started as torch's
    assert C.settings_differences(written_before, C.to_dict(as_before)) == {}
    assert C.settings_differences(written_before, C.to_dict(dataclasses.replace(as_before, density_init="rlkit"))) == {
        "density_init": ("torch", "rlkit")}
    assert C.fingerprint(C.FinetuneConfig(), "x") != "54be54de7f689b03"  # fresh episodes each epoch: a new stage
