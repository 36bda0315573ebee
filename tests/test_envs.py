"""upq_jax.envs: gymnasium parity of both backends, resets, auto-reset, jit/vmap/scan, registry."""

import functools
import warnings

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from npref import arrays

from upq_jax.envs import (
    DATASET_KINDS,
    ENV_NAMES,
    REF_SCORES,
    TASKS,
    make_env,
    normalized_score,
    parse_task,
)
from upq_jax.envs.mujoco_backend import f32_to_f64_bits, rows_to_f64

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

GYM_IDS = {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4", "halfcheetah": "HalfCheetah-v4"}
EPISODES, STEPS = 5, 200


def _gym(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make(GYM_IDS[name])


@functools.cache
def gym_reference(name):
    """EPISODES gymnasium episodes (reset seeds 0..4), <= STEPS random actions, stopped at
    termination. Arrays [E, T, ...] are NaN-padded after an episode's end."""
    env = _gym(name)
    data = env.unwrapped.data
    rng = np.random.default_rng(0)
    nu = env.action_space.shape[0]
    actions = rng.uniform(-1, 1, (EPISODES, STEPS, nu)).astype(np.float32)
    obs_dim = env.observation_space.shape[0]
    ref = {
        "actions": actions,
        "obs": np.full((EPISODES, STEPS, obs_dim), np.nan),
        "reward": np.full((EPISODES, STEPS), np.nan),
        "qpos": np.full((EPISODES, STEPS, data.qpos.size), np.nan),  # before each step
        "qvel": np.full((EPISODES, STEPS, data.qvel.size), np.nan),
        "length": np.zeros(EPISODES, int),
        "terminated": np.zeros(EPISODES, bool),
        "final_qpos": np.zeros((EPISODES, data.qpos.size)),
        "final_qvel": np.zeros((EPISODES, data.qvel.size)),
    }
    for e in range(EPISODES):
        env.reset(seed=e)
        for t in range(STEPS):
            ref["qpos"][e, t], ref["qvel"][e, t] = data.qpos, data.qvel
            o, r, term, trunc, _ = env.step(actions[e, t])
            ref["obs"][e, t], ref["reward"][e, t] = o, r
            if term:
                break
        ref["length"][e], ref["terminated"][e] = t + 1, term
        ref["final_qpos"][e], ref["final_qvel"][e] = data.qpos, data.qvel
    ref["qpos0"], ref["qvel0"] = ref["qpos"][:, 0].copy(), ref["qvel"][:, 0].copy()
    env.close()
    return ref


@functools.cache
def _scan(env):
    """jit((state, actions [T, B, A]) -> (state, Transition [T, B]))."""
    return jax.jit(lambda s, a: jax.lax.scan(env.step, s, a))


def rollout(env, state, actions_ebta):
    final, tr = _scan(env)(state, jnp.swapaxes(jnp.asarray(actions_ebta), 0, 1))
    return final, jax.tree.map(lambda x: np.swapaxes(np.asarray(x), 0, 1), tr)  # [E, T, ...]


def first_termination(terminated):
    idx = np.nonzero(terminated)[0]
    return int(idx[0]) + 1 if len(idx) else None


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,nthread", [(n, None) for n in ENV_NAMES] + [("walker2d", 1)])
def test_mujoco_backend_is_bit_exact(name, nthread):
    """Against gymnasium at the host's fastest thread count (None) and on one thread."""
    ref = gym_reference(name)
    env = make_env(name, "mujoco", **({} if nthread is None else {"nthread": nthread}))
    state = env.reset_to(ref["qpos0"], ref["qvel0"], jax.random.key(0))
    q64, v64 = env.impl.qpos_qvel_f64(state.physics)
    np.testing.assert_array_equal(q64, ref["qpos0"])
    np.testing.assert_array_equal(v64, ref["qvel0"])
    assert env.impl.threads(EPISODES) is None  # chosen at the first step of a batch size
    final, tr = rollout(env, state, ref["actions"])
    assert 1 <= env.impl.threads(EPISODES) <= (nthread or EPISODES)
    fq, fv = env.impl.qpos_qvel_f64(final.physics)
    for e in range(EPISODES):
        n = ref["length"][e]
        # obs and rewards are gymnasium's float64 values rounded once to float32
        np.testing.assert_array_equal(tr.next_obs[e, :n], ref["obs"][e, :n].astype(np.float32))
        np.testing.assert_array_equal(tr.reward[e, :n], ref["reward"][e, :n].astype(np.float32))
        assert np.abs(tr.next_obs[e, :n] - ref["obs"][e, :n]).max() < 1e-6 * max(
            1.0, np.abs(ref["obs"][e, :n]).max() / 16
        )
        assert first_termination(tr.terminated[e, :n]) == (n if ref["terminated"][e] else None)
        if not ref["terminated"][e]:  # the full float64 state after 200 steps is gymnasium's
            np.testing.assert_array_equal(fq[e], ref["final_qpos"][e])
            np.testing.assert_array_equal(fv[e], ref["final_qvel"][e])


def mjx_env(name, impl):
    """The mjx backend with MJX's `impl` ("warp" is skipped where warp-lang is not installed)."""
    if impl == "warp":
        pytest.importorskip("warp", reason="MJX impl 'warp' needs warp-lang (pip install -e .[warp])")
    return make_env(name, "mjx", impl=impl)


@pytest.mark.slow  # MJX step programs: about a minute each to compile on a 2-core CPU
@pytest.mark.parametrize("name,impl", [("hopper", "jax"), ("walker2d", "jax"), ("hopper", "warp")])
def test_mjx_rollout_parity(name, impl):
    ref = gym_reference(name)
    env = mjx_env(name, impl)
    state = env.reset_to(ref["qpos0"], ref["qvel0"], jax.random.key(0))
    _, tr = rollout(env, state, ref["actions"])
    for e in range(EPISODES):
        n = ref["length"][e]
        m = min(n, 50)
        assert np.abs(tr.next_obs[e, :m] - ref["obs"][e, :m]).max() < 1e-3
        assert np.abs(tr.reward[e, :m] - ref["reward"][e, :m]).max() < 1e-3
        assert first_termination(tr.terminated[e, :n]) == (n if ref["terminated"][e] else None)


@pytest.mark.slow
@pytest.mark.parametrize("impl", ["jax", "warp"])
def test_mjx_halfcheetah_short_horizon_parity(impl):
    """HalfCheetah under random actions is chaotic (C MuJoCo itself, started 1e-8 away, leaves
    its own trajectory by O(1) within 50 steps), so float32 MJX is checked from every state of
    the gymnasium episodes over a few steps instead of along one 200-step rollout."""
    name, k = "halfcheetah", 3
    ref = gym_reference(name)
    env = mjx_env(name, impl)
    starts = [(e, t) for e in range(EPISODES) for t in range(ref["length"][e] - k + 1)]
    ei, ti = np.array(starts).T
    state = env.reset_to(ref["qpos"][ei, ti], ref["qvel"][ei, ti], jax.random.key(0))
    actions = np.stack([ref["actions"][ei, ti + j] for j in range(k)], axis=1)
    _, tr = rollout(env, state, actions)
    for j in range(k):
        err = np.abs(tr.next_obs[:, j] - ref["obs"][ei, ti + j]).max(-1)
        assert err.max() < (1e-3 if j == 0 else 1e-2), (j, err.max())
        assert np.quantile(err, 0.99) < 1e-3, (j, np.quantile(err, 0.99))
        assert np.abs(tr.reward[:, j] - ref["reward"][ei, ti + j]).max() < 1e-3
    assert not tr.terminated.any()


_FLOAT64_SCRIPT = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
import test_envs as T
out = {}
for name in ["halfcheetah"]:
    ref = T.gym_reference(name)
    env = T.make_env(name, "mjx", dtype=jnp.float64)  # SOLVER_DEFAULTS, as in float32
    _, tr = T.rollout(env, env.reset_to(ref["qpos0"], ref["qvel0"], jax.random.key(0)), ref["actions"])
    rows = []
    for e in range(T.EPISODES):
        n = ref["length"][e]
        m = min(n, 50)
        end = T.first_termination(tr.terminated[e, :n])
        rows.append({"obs": float(np.abs(tr.next_obs[e, :m] - ref["obs"][e, :m]).max()),
                     "reward": float(np.abs(tr.reward[e, :m] - ref["reward"][e, :m]).max()),
                     "same_end": bool(end == (n if ref["terminated"][e] else None))})
    out[name] = {"dtype": str(tr.next_obs.dtype), "episodes": rows}
print("F64", json.dumps(out))
"""


@pytest.mark.slow  # an MJX program in float64, in a subprocess
def test_mjx_float64_parity_over_50_steps():
    """MJX at our solver settings in float64 (JAX's x64 mode, a subprocess) follows gymnasium's
    HalfCheetah within 1e-3 over the first 50 steps of every episode: what float32 HalfCheetah
    loses over 50 steps is float32 rounding amplified by its chaos, not the physics or the
    solver settings (hopper and walker2d already follow it in float32, above)."""
    import json
    import os
    import subprocess
    import sys

    here = os.path.dirname(__file__)
    env = {**os.environ, "JAX_ENABLE_X64": "1", "PYTHONPATH": here + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-c", _FLOAT64_SCRIPT], env=env, capture_output=True, text=True,
                          timeout=900)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("F64 ")), None)
    assert line is not None, proc.stdout[-2000:] + proc.stderr[-4000:]
    for name, r in json.loads(line[4:]).items():
        assert r["dtype"] == "float64", name
        for e, ep in enumerate(r["episodes"]):
            assert ep["obs"] < 1e-3 and ep["reward"] < 1e-3 and ep["same_end"], (name, e, ep)


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", [n if n == "hopper" else pytest.param(n, marks=pytest.mark.slow) for n in ENV_NAMES])
def test_reset_distribution_matches_gymnasium(name):
    env_m, env_x = make_env(name, "mujoco"), make_env(name, "mjx")
    n = 4000
    obs = np.asarray(env_m.reset(jax.random.key(1), n).obs)
    # both backends draw the same noise from the same key
    np.testing.assert_array_equal(np.asarray(env_x.reset(jax.random.key(1), 64).obs), obs[:64])
    g = _gym(name)
    g_obs = np.stack([g.reset(seed=i)[0] for i in range(1000)])
    g.close()
    se = np.sqrt(obs.var(0) / n + g_obs.var(0) / len(g_obs))
    assert (np.abs(obs.mean(0) - g_obs.mean(0)) < 5 * se + 1e-9).all()
    ratio = obs.std(0) / g_obs.std(0)
    assert ((ratio > 0.9) & (ratio < 1.1)).all(), ratio
    spec = env_m.spec  # uniform noise stays within +-scale of the noiseless obs
    obs0 = np.asarray(spec.obs(env_m.impl.qpos0, jnp.zeros(env_m.nv)))
    uniform = slice(None, env_m.nq - 1 if spec.gaussian_qvel_noise else None)
    assert (np.abs(obs - obs0)[:, uniform] <= spec.noise_scale * (1 + 1e-6)).all()
    assert (np.abs(g_obs - obs0)[:, uniform] <= spec.noise_scale * (1 + 1e-6)).all()
    # distinct keys, distinct noise
    assert len(np.unique(obs, axis=0)) == n


def test_f32_to_f64_bits_is_exact():
    rng = np.random.default_rng(0)
    x = (rng.standard_normal(2000) * 10.0 ** rng.integers(-45, 38, 2000)).astype(np.float32)
    x = np.concatenate([x, np.float32([0.0, -0.0, np.inf, -np.inf, 1e-45, -3e-40, 1.2e-38])])
    y = rows_to_f64(np.asarray(f32_to_f64_bits(jnp.asarray(x))))
    np.testing.assert_array_equal(y, x.astype(np.float64))
    np.testing.assert_array_equal(np.signbit(y), np.signbit(x))


# ---------------------------------------------------------------------------------------------
def test_truncation_keeps_true_final_obs():
    env = make_env("halfcheetah", "mujoco", max_episode_steps=20)
    b, steps = 3, 45
    state = env.reset(jax.random.key(2), b)
    actions = np.asarray(jax.random.uniform(jax.random.key(3), (b, steps, env.action_dim), minval=-1))
    _, tr = rollout(env, state, actions)
    done_at = [19, 39]
    expect = np.zeros((b, steps), bool)
    expect[:, done_at] = True
    np.testing.assert_array_equal(tr.truncated, expect)
    assert not tr.terminated.any()
    # the same start without the short limit runs on: its obs at step 20 is the true final one
    long_env = make_env("halfcheetah", "mujoco")
    _, tr_long = rollout(long_env, state, actions[:, :20])
    np.testing.assert_array_equal(tr.next_obs[:, :20], tr_long.next_obs)
    # after each end a fresh episode starts: obs continue except at the ends
    cont = np.ones(steps - 1, bool)
    cont[done_at] = False
    np.testing.assert_array_equal(tr.obs[:, 1:][:, cont], tr.next_obs[:, :-1][:, cont])
    fresh = tr.obs[:, [20, 40]]  # [B, 2, O]
    assert not np.isclose(fresh, tr.next_obs[:, done_at]).all(-1).any()
    qpos0 = np.asarray(env.impl.qpos0[1:])
    assert (np.abs(fresh[..., :8] - qpos0) <= 0.1 + 1e-6).all()
    assert len(np.unique(fresh[..., 0])) == 2 * b  # new noise per env and per episode


def test_termination_autoreset_and_episode_stats():
    env = make_env("hopper", "mujoco")
    b, steps = 4, 120
    state = env.reset(jax.random.key(4), b)
    actions = np.asarray(jax.random.uniform(jax.random.key(5), (b, steps, env.action_dim), minval=-1))
    step = jax.jit(env.step)
    qpos0 = np.asarray(env.impl.qpos0[1:])
    ends = 0
    ep_return = np.zeros(b)
    for t in range(steps):
        state, tr = step(state, actions[:, t])
        ep_return += np.asarray(tr.reward, np.float64)
        term = np.asarray(tr.terminated)
        assert not np.asarray(tr.truncated).any()
        for i in np.nonzero(term)[0]:
            ends += 1
            o = np.asarray(tr.next_obs[i])
            assert o[0] <= 0.7 or abs(o[1]) >= 0.2 or (np.abs(o[5:]) >= 10).any()  # unhealthy
            fresh = np.asarray(state.obs[i])
            assert (np.abs(fresh[:5] - qpos0) <= 5e-3 + 1e-7).all()
            assert (np.abs(fresh[5:]) <= 5e-3 + 1e-7).all()
            assert int(state.t[i]) == 0 and int(state.episode_length[i]) == 0
            np.testing.assert_allclose(float(state.last_return[i]), ep_return[i], rtol=1e-5)
            ep_return[i] = 0.0
        assert (np.asarray(state.num_episodes).sum()) == ends
    assert ends >= b
    np.testing.assert_allclose(np.asarray(state.episode_return), ep_return, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["mujoco", "mjx"])
def test_jit_vmap_scan(backend):
    """step (and step_begin / step_end) vmapped over a leading runs axis [R, B] inside a jitted
    scan, with truncation."""
    env = make_env("halfcheetah", backend, max_episode_steps=20)
    r, b, steps = 2, 2, 23
    states = jax.vmap(lambda k: env.reset(k, b))(jax.random.split(jax.random.key(6), r))
    actions = jax.random.uniform(jax.random.key(7), (steps, r, b, env.action_dim), minval=-1)
    run = jax.jit(lambda s, a: jax.lax.scan(jax.vmap(env.step), s, a))
    final, tr = run(states, actions)
    assert tr.next_obs.shape == (steps, r, b, env.obs_dim)
    assert np.asarray(tr.truncated[19]).all() and not np.asarray(tr.truncated[:19]).any()
    assert np.asarray(final.num_episodes == 1).all() and np.asarray(final.t == 3).all()
    # the step in two halves (the mujoco backend's physics on a host thread between them)
    halves = jax.jit(lambda s, a: jax.lax.scan(jax.vmap(lambda s, a: env.step_end(env.step_begin(s, a))), s, a))
    for x, y in zip(arrays((final, tr)), arrays(halves(states, actions)), strict=True):
        np.testing.assert_array_equal(x, y)
    # reference: each run alone on the exact backend
    exact = make_env("halfcheetah", "mujoco", max_episode_steps=20)
    for i in range(r):
        s_i = jax.tree.map(lambda x, i=i: x[i], states)
        s_i = exact.reset_to(*env.qpos_qvel(s_i), jax.random.key(0)).replace(key=s_i.key)
        _, tr_i = _scan(exact)(s_i, actions[:, i])
        ref_obs, got = np.asarray(tr_i.next_obs), np.asarray(tr.next_obs[:, i])
        np.testing.assert_array_equal(np.asarray(tr.obs[20, i]), np.asarray(tr_i.obs[20]))  # reset
        if backend == "mujoco":
            np.testing.assert_array_equal(got, ref_obs)
        else:
            assert np.abs(got[:3] - ref_obs[:3]).max() < 1e-3
            assert np.isfinite(got).all()


# ---------------------------------------------------------------------------------------------
def test_registry():
    assert ENV_NAMES == ("halfcheetah", "hopper", "walker2d")
    assert DATASET_KINDS == ("random", "medium", "medium-replay", "medium-expert", "expert")
    assert len(TASKS) == 12 and "walker2d-medium-expert" in TASKS and "hopper-expert" not in TASKS
    assert parse_task("walker2d") == ("walker2d", None)
    assert parse_task("walker2d-medium-replay") == ("walker2d", "medium-replay")
    assert parse_task("walker2d-medium-replay-v2") == ("walker2d", "medium-replay")
    assert parse_task("walker2d_medium_replay-v2") == ("walker2d", "medium-replay")
    assert parse_task("HalfCheetah-Medium-Expert-v2") == ("halfcheetah", "medium-expert")
    assert parse_task("Hopper-v3") == ("hopper", None)
    assert all(parse_task(t) == tuple(t.split("-", 1)) for t in TASKS)
    for bad in ("ant-medium", "hopper-mediocre", "walker2d-medium-replay-extra"):
        with pytest.raises(ValueError) as err:
            parse_task(bad)
        msg = str(err.value)
        assert "\n" not in msg and "hopper-medium-replay" in msg and "halfcheetah" in msg
    # D4RL's reference returns (random, expert), written out here rather than read from the package
    d4rl = {"halfcheetah": (-280.178953, 12135.0), "hopper": (-20.272305, 3234.3), "walker2d": (1.629008, 4592.3)}
    assert set(REF_SCORES) == set(d4rl)
    for env, (lo, hi) in d4rl.items():
        assert normalized_score(f"{env}-medium-replay", 1234.5) == pytest.approx(100 * (1234.5 - lo) / (hi - lo))
        assert normalized_score(env, lo) == pytest.approx(0.0, abs=1e-9)
        assert normalized_score(f"{env}-medium-v2", hi) == pytest.approx(100.0)
        np.testing.assert_allclose(normalized_score(env, np.array([lo, hi])), [0.0, 100.0], atol=1e-9)
        np.testing.assert_allclose(normalized_score(env, jnp.array([lo, hi])), [0, 100], atol=1e-3)


def test_make_env():
    dims = {"hopper": (11, 3, 0.008), "walker2d": (17, 6, 0.008), "halfcheetah": (17, 6, 0.05)}
    for name, (o, a, dt) in dims.items():
        for backend in ("mujoco", "mjx"):
            env = make_env(f"{name}-medium-v2", backend)
            assert (env.obs_dim, env.action_dim, env.max_episode_steps) == (o, a, 1000)
            assert env.dt == pytest.approx(dt) and env.backend == backend and env.name == name
            assert make_env(name, backend) is env and hash(env) == hash(make_env(name, backend))
    with pytest.raises(ValueError, match="backend"):
        make_env("hopper", "brax")


@pytest.mark.slow
def test_bench_envs_smoke():
    from upq_jax.bench.env import bench_envs

    rows = bench_envs(("hopper",), ("mujoco",), batch_sizes=(1, 4), steps=5, gymnasium_batch_sizes=(1,))
    assert [(r["backend"], r["batch"]) for r in rows] == [("mujoco", 1), ("mujoco", 4), ("gymnasium", 1)]
    assert all(r["ms_per_step"] > 0 and r["env_steps_per_s"] > 0 for r in rows)
    assert rows[0]["compile_s"] > 0 and rows[-1]["compile_s"] is None


@pytest.mark.slow
def test_mjx_warp_vmapped_over_runs_equals_separate_runs():
    """impl "warp" pools contacts over the env batch; vmapped over R runs (as a sweep does) each
    run still steps as it does alone."""
    env = mjx_env("hopper", "warp")
    keys = jax.random.split(jax.random.key(0), 3)
    actions = jax.random.uniform(jax.random.key(1), (3, 4, env.action_dim), jnp.float32, -1, 1)
    _, tr = jax.jit(jax.vmap(env.step))(jax.vmap(lambda k: env.reset(k, 4))(keys), actions)
    for i in range(3):
        _, one = jax.jit(env.step)(env.reset(keys[i], 4), actions[i])
        np.testing.assert_array_equal(tr.next_obs[i], one.next_obs)
        np.testing.assert_array_equal(tr.reward[i], one.reward)


def test_mjx_impl_errors():
    with pytest.raises(ValueError, match="unknown MJX impl 'cuda'; valid: jax, warp"):
        make_env("hopper", "mjx", impl="cuda")


def test_mjx_dtype_errors():
    with pytest.raises(ValueError, match="JAX_ENABLE_X64=1"):
        make_env("hopper", "mjx", dtype=jnp.float64)
    with pytest.raises(ValueError, match="float32 or float64"):
        make_env("hopper", "mjx", dtype=jnp.float16)
