"""upq_jax.data.generate / upq_jax.data.policies: D4RL-style datasets from behaviour-policy files (CPU)."""

from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from upq_jax.bench import bench_generate
from upq_jax.data import d4rl_filename, describe, read_d4rl, to_transitions, write_d4rl
from upq_jax.data.generate import (
    build_dataset,
    cache_mismatch,
    default_num_envs,
    effective_num_envs,
)
from upq_jax.data.generate.cache import read_metadata
from upq_jax.data.policies import (
    POLICY_DIR_ENV,
    PolicyNotFoundError,
    file_sha256,
    load_policy,
    policy_path,
    replay_record_path,
    save_policy,
)
from upq_jax.data.replay_record import from_stream, save_record
from upq_jax.envs import dataset_size, make_env
from upq_jax.envs.spec import SPECS
from upq_jax.networks import LOG_STD_MAX, LOG_STD_MIN, AgentSpec

HIDDEN = (16, 16)
KEYS = {
    "observations", "actions", "next_observations", "rewards", "terminals", "timeouts",
    "infos/action_log_probs", "infos/qpos", "infos/qvel",
}
QUIET = {"progress": False, "log": lambda *_: None, "backend": "mujoco"}


def _actor(spec, seed, log_std_bias):
    """A small actor with a recognisable action spread (log_std output bias)."""
    params = jax.tree.map(np.asarray, spec.init_actor(jax.random.key(seed)))
    out = sorted(params["MLP_0"])[-1]
    b = params["MLP_0"][out]["bias"].copy()
    b[spec.action_dim :] = log_std_bias
    params["MLP_0"][out]["bias"] = b
    return params


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    folder = tmp_path_factory.mktemp("policies")
    spec = AgentSpec(11, 3, HIDDEN)
    save_policy(folder, "hopper", "medium", spec, _actor(spec, 1, -1.0),
                {"env_steps": 1000, "eval_return": 1000.0})
    save_policy(folder, "hopper", "expert", spec, _actor(spec, 2, -2.0),
                {"env_steps": 5000, "eval_return": 3000.0})
    save_record(replay_record_path("hopper", folder), _random_record(600))
    return folder


def _random_record(steps):
    """A replay record of `steps` float16 random actions in one hopper env (auto-reset), as a
    behaviour run records its buffer."""
    env = make_env("hopper", "mujoco")
    actions = jax.random.uniform(jax.random.key(3), (steps, 1, 3), minval=-1, maxval=1).astype(jnp.float16)

    def body(state, a):
        before = env.qpos_qvel(state)
        state, tr = env.step(state, a.astype(jnp.float32))
        return state, (tr, before)

    _, (tr, (qpos, qvel)) = jax.jit(lambda s: jax.lax.scan(body, s, actions))(env.reset(jax.random.key(4), 1))
    tr, qpos, qvel = jax.tree.map(lambda x: np.asarray(x)[:, 0], (tr, qpos, qvel))
    return from_stream("hopper", tr.action, tr.obs, tr.reward, tr.terminated, tr.truncated, qpos, qvel,
                       {"env_steps": steps, "seed": 0})


@pytest.fixture(scope="module")
def medium(policies, tmp_path_factory):
    """hopper-medium, 2500 rows: the complete episodes of 3 streams of 834 + 1000 steps, in order."""
    path = tmp_path_factory.mktemp("medium") / "hopper_medium-v2.hdf5"
    build_dataset("hopper-medium", path, size=2500, num_envs=3, policy_dir=policies, **QUIET)
    rows, meta = read_d4rl(path)
    return path, rows, meta


def _episode_ends(rows):
    return np.flatnonzero(rows["terminals"] | rows["timeouts"])


# ----------------------------------------------------------------------------- policies
def test_policy_file_roundtrip_float16(policies):
    spec, params, meta = load_policy("hopper", "medium", policies)
    assert spec == AgentSpec(11, 3, HIDDEN)
    assert all(x.dtype == np.float32 for x in jax.tree.leaves(params))
    want = _actor(spec, 1, -1.0)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
        assert np.array_equal(a, b.astype(np.float16).astype(np.float32))
    assert meta["dtype"] == "float16" and meta["level"] == "medium" and meta["env"] == "hopper"
    assert (meta["obs_dim"], meta["action_dim"], meta["hidden"]) == (11, 3, list(HIDDEN))
    assert meta["env_steps"] == 1000 and meta["eval_return"] == 1000.0
    assert meta["sha256"] == file_sha256(policy_path("hopper", "medium", policies))
    _, rparams, r = load_policy("hopper", "random")
    assert r["hidden"] == [256, 256] and r["path"] == "" and len(r["sha256"]) == 64
    assert r["sha256"] == load_policy("hopper", "random")[2]["sha256"]


def test_save_policy_validates(tmp_path):
    spec = AgentSpec(11, 3, HIDDEN)
    params = spec.init_actor(jax.random.key(0))
    with pytest.raises(ValueError, match="eval_return"):
        save_policy(tmp_path, "hopper", "medium", spec, params, {"env_steps": 1})
    with pytest.raises(ValueError, match="dims"):
        save_policy(tmp_path, "walker2d", "medium", spec, params,
                    {"env_steps": 1, "eval_return": 0})
    with pytest.raises(ValueError, match="unknown policy level 'replay'"):
        save_policy(tmp_path, "hopper", "replay", spec, params, {"env_steps": 1, "eval_return": 0})
    assert not list(tmp_path.iterdir())


def test_missing_policy_is_one_clear_line(tmp_path, monkeypatch):
    with pytest.raises(PolicyNotFoundError) as e:
        load_policy("walker2d", "expert", tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and str(tmp_path / "walker2d-expert.msgpack") in msg
    assert "python experiments/train_behaviour.py --env walker2d" in msg
    monkeypatch.setenv(POLICY_DIR_ENV, str(tmp_path))
    with pytest.raises(PolicyNotFoundError, match="hopper-replay.npz: no replay record for hopper"):
        build_dataset("hopper-medium-replay", tmp_path / "x.hdf5", size=100, **QUIET)
    assert not (tmp_path / "x.hdf5").exists()


def test_policy_dir_env_var(policies, monkeypatch):
    monkeypatch.setenv(POLICY_DIR_ENV, str(policies))
    assert load_policy("hopper", "expert")[2]["path"] == str(policies / "hopper-expert.msgpack")


# ----------------------------------------------------------------------------- datasets
def test_shapes_dtypes_keys_and_metadata(medium, policies):
    path, rows, meta = medium
    assert set(rows) == KEYS
    n = 2500
    shapes = {"observations": (n, 11), "next_observations": (n, 11), "actions": (n, 3),
              "rewards": (n,), "terminals": (n,), "timeouts": (n,), "infos/action_log_probs": (n,),
              "infos/qpos": (n, 6), "infos/qvel": (n, 6)}
    for k, shape in shapes.items():
        assert rows[k].shape == shape, k
        want = {"terminals": np.bool_, "timeouts": np.bool_, "infos/qpos": np.float64,
                "infos/qvel": np.float64}.get(k, np.float32)
        assert rows[k].dtype == want, k
    assert np.abs(rows["actions"]).max() <= 1.0
    assert not (rows["terminals"] & rows["timeouts"]).any()
    assert meta["generator"] == "upq_jax" and meta["generator_version"] == "0.1.0"
    assert meta["policy_level"] == "medium" and meta["policy_file"] == "hopper-medium.msgpack"
    assert meta["policy_sha256"] == file_sha256(policies / "hopper-medium.msgpack")
    assert (meta["env_name"], meta["backend"], meta["seed"]) == ("hopper", "mujoco", 0)
    assert meta["size"] == n
    assert (meta["num_envs"], meta["steps_per_env"], meta["recipe"]) == (3, 1834, 2)
    assert meta["policy_device"] == "cpu"
    # the observation is the env's function of the stored qpos/qvel
    obs = SPECS["hopper"].obs(rows["infos/qpos"], rows["infos/qvel"], np).astype(np.float32)
    np.testing.assert_array_equal(rows["observations"], obs)


def test_env_major_layout_and_episodes_contiguous(medium):
    _, rows, _ = medium
    n = 2500
    ends = _episode_ends(rows)
    # complete episodes only: each ends by termination or after exactly 1000 steps (a time-out);
    # the last row ends the one episode that is cut, at 2500 rows
    lengths = np.diff(np.concatenate([[-1], ends]))
    assert ends[-1] == n - 1 and len(ends) > 10
    assert (rows["terminals"][ends[:-1]] | (lengths[:-1] == 1000)).all()
    assert (rows["timeouts"][ends[:-1]] == (lengths[:-1] == 1000) & ~rows["terminals"][ends[:-1]]).all()
    # inside an episode each row's next observation is the following row's observation
    inside = np.setdiff1d(np.arange(n - 1), ends)
    nxt, obs = rows["next_observations"], rows["observations"]
    np.testing.assert_array_equal(nxt[inside], obs[inside + 1])
    # episodes restart from gymnasium's reset noise (|qpos - qpos0| <= 5e-3, |qvel| <= 5e-3)
    starts = np.concatenate([[0], ends[:-1] + 1])
    qpos0 = np.array([0.0, 1.25, 0.0, 0.0, 0.0, 0.0], np.float32)
    assert np.abs(rows["infos/qpos"][starts] - qpos0).max() <= 5e-3 + 1e-6
    assert np.abs(rows["infos/qvel"][starts]).max() <= 5e-3 + 1e-6
    tr = to_transitions(rows, "generated")
    assert len(tr["reward"]) == n - rows["timeouts"].sum()
    assert tr["terminated"].sum() == rows["terminals"].sum() > 10


def test_terminals_follow_hopper_health_rule(medium):
    _, rows, _ = medium
    spec = SPECS["hopper"]
    ends = set(_episode_ends(rows).tolist())
    nxt = np.array([i for i in range(len(rows["rewards"]) - 1) if i not in ends])
    assert not spec.terminated(rows["infos/qpos"][nxt + 1], rows["infos/qvel"][nxt + 1], np).any()
    term = np.flatnonzero(rows["terminals"])
    z, angle = rows["next_observations"][term, 0], rows["next_observations"][term, 1]
    big = np.abs(rows["next_observations"][term, 1:]).max(axis=1) >= 100  # (qvel is clipped at 10)
    assert ((z <= 0.7) | (np.abs(angle) >= 0.2) | big).all()


def _resimulate(env, rows, idx):
    state = env.reset_to(rows["infos/qpos"][idx], rows["infos/qvel"][idx], jax.random.key(0))
    _, tr = env.step(state, rows["actions"][idx])
    return jax.device_get(tr)


def test_rewards_and_next_obs_resimulate(medium):
    _, rows, _ = medium
    rng = np.random.default_rng(0)
    term = np.flatnonzero(rows["terminals"])
    some = rng.choice(len(rows["rewards"]), 60, replace=False)
    idx = np.unique(np.concatenate([some, term[:20]]))
    tr = _resimulate(make_env("hopper", "mujoco"), rows, idx)
    np.testing.assert_allclose(tr.reward, rows["rewards"][idx], atol=1e-5, rtol=0)
    np.testing.assert_allclose(tr.next_obs, rows["next_observations"][idx], atol=1e-5, rtol=0)
    np.testing.assert_array_equal(tr.terminated, rows["terminals"][idx])


@pytest.mark.slow
def test_halfcheetah_time_limit_and_resimulation(tmp_path):
    """One 1200-step stream: a 1000-step episode ending by time limit, then a cut one."""
    path = tmp_path / "halfcheetah_random-v2.hdf5"
    build_dataset("halfcheetah-random", path, size=1200, num_envs=1, **QUIET)
    rows, meta = read_d4rl(path)
    assert meta["policy_level"] == "random" and meta["algorithm"] == "random-init"
    assert np.flatnonzero(rows["timeouts"]).tolist() == [999, 1199] and not rows["terminals"].any()
    assert abs(rows["infos/qpos"][1000, 0]) <= 0.1 + 1e-6  # a fresh episode starts at row 1000
    idx = np.arange(0, 1200, 37)
    tr = _resimulate(make_env("halfcheetah", "mujoco"), rows, idx)
    np.testing.assert_allclose(tr.reward, rows["rewards"][idx], atol=1e-5, rtol=0)
    np.testing.assert_allclose(tr.next_obs, rows["next_observations"][idx], atol=1e-5, rtol=0)


@pytest.mark.slow
def test_deterministic_for_a_seed(policies, tmp_path):
    def build(name, seed, chunk=None):
        build_dataset("hopper-medium", tmp_path / name, size=600, num_envs=2, seed=seed,
                      policy_dir=policies, chunk_steps=chunk, **QUIET)
        return read_d4rl(tmp_path / name)[0]

    a, b, c = build("a.hdf5", 0), build("b.hdf5", 0, chunk=70), build("c.hdf5", 1)
    for k in KEYS:  # identical, also with another chunking of the scan
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["observations"], c["observations"])
    assert not np.array_equal(a["actions"], c["actions"])


def test_medium_replay_is_the_recorded_buffer(policies, tmp_path):
    """medium-replay re-simulates the replay record: the buffer's own rows, in training order, the
    same whatever backend or seed is asked for; a prefix for a smaller size."""
    path = tmp_path / "hopper_medium_replay-v2.hdf5"
    build_dataset("hopper-medium-replay", path, policy_dir=policies, **QUIET)
    rows, meta = read_d4rl(path)
    rec = _random_record(600)
    assert meta["policy_level"] == "replay" and meta["size"] == 600 and meta["num_envs"] == 1
    assert meta["policy_sha256"] == file_sha256(replay_record_path("hopper", policies))
    np.testing.assert_array_equal(rows["actions"], rec.actions.astype(np.float32))
    ends = np.flatnonzero(rows["terminals"] | rows["timeouts"])
    np.testing.assert_array_equal(np.concatenate([[0], ends[:-1] + 1]), rec.starts)
    assert ends[-1] == 599 and "infos/action_log_probs" not in rows
    small = tmp_path / "small.hdf5"
    build_dataset("hopper-medium-replay", small, size=250, seed=3, policy_dir=policies,
                  **{**QUIET, "backend": "mjx"})
    part, pmeta = read_d4rl(small)
    assert pmeta["backend"] == "mujoco" and len(part["rewards"]) == 250
    np.testing.assert_array_equal(part["observations"], rows["observations"][:250])
    with pytest.raises(ValueError, match="holds 600 steps; asked for 601"):
        build_dataset("hopper-medium-replay", tmp_path / "big.hdf5", size=601, policy_dir=policies, **QUIET)
    d = describe(path)
    assert d["transitions"] == 600 and d["kind"] == "medium-replay"


def test_dataset_sizes():
    assert dataset_size("hopper", "medium-replay") == 402_000
    assert dataset_size("walker2d", "medium-expert") == 2_000_000
    assert default_num_envs(1_000_000) == 100 and default_num_envs(202_000) == 20
    assert default_num_envs(500) == 1
    assert effective_num_envs(10, 8) == 5 and effective_num_envs(2500, 3) == 3


@pytest.mark.slow
def test_medium_expert_is_medium_then_expert(policies, tmp_path):
    logs = []
    path = tmp_path / "hopper_medium_expert-v2.hdf5"
    kw = {**QUIET, "log": logs.append}
    build_dataset("hopper-medium-expert", path, size=500, num_envs=2, policy_dir=policies, **kw)
    me, meta = read_d4rl(path)
    m, _ = read_d4rl(tmp_path / d4rl_filename("hopper", "medium"))
    x, _ = read_d4rl(tmp_path / d4rl_filename("hopper", "expert"))
    for k in KEYS:
        np.testing.assert_array_equal(me[k], np.concatenate([m[k], x[k]]), err_msg=k)
    assert (meta["n_medium"], meta["n_expert"], meta["size"]) == (500, 500, 1000)
    assert meta["policy_level"] == "medium+expert"
    # the parts equal stand-alone builds, so a second build reuses them
    build_dataset("hopper-medium", tmp_path / "solo.hdf5", size=500, num_envs=2,
                  policy_dir=policies, **QUIET)
    solo = read_d4rl(tmp_path / "solo.hdf5")[0]
    np.testing.assert_array_equal(solo["observations"], m["observations"])
    logs.clear()
    build_dataset("hopper-medium-expert", path, size=500, num_envs=2, policy_dir=policies, **kw)
    assert sum("reusing" in s for s in logs) == 2
    np.testing.assert_array_equal(read_d4rl(path)[0]["actions"], me["actions"])
    # a part made with other settings is left alone and rebuilt in memory
    before = (tmp_path / d4rl_filename("hopper", "medium")).read_bytes()
    logs.clear()
    build_dataset("hopper-medium-expert", path, size=300, num_envs=2, policy_dir=policies, **kw)
    assert (tmp_path / d4rl_filename("hopper", "medium")).read_bytes() == before
    assert read_d4rl(path)[1]["size"] == 600 and sum("other settings" in s for s in logs) == 2
    check = lambda **kw: cache_mismatch("hopper-medium-expert", path, **{"size": 300, "num_envs": 2,  # noqa: E731
                                                                          "policy_dir": policies, **kw})
    assert check() is None
    assert check(size=500) == "size 600, expected 1000" and check(seed=2) == "seed 0, expected 2"


def test_cache_mismatch_names_what_changed(medium, policies, tmp_path):
    path, rows, _ = medium
    check = lambda **kw: cache_mismatch("hopper-medium", path, **{"size": 2500, "num_envs": 3,  # noqa: E731
                                                                   "policy_dir": policies, **kw})
    assert check() is None
    assert check(seed=1) == "seed 0, expected 1"
    assert check(backend="mjx") == "backend 'mujoco', expected 'mjx'"
    # a new behaviour policy (another file, so another sha256) makes the dataset out of date
    newer = tmp_path / "policies"
    shutil.copytree(policies, newer)
    spec = AgentSpec(11, 3, HIDDEN)
    save_policy(newer, "hopper", "medium", spec, _actor(spec, 99, -1.0), {"env_steps": 2000, "eval_return": 1.0})
    assert check(policy_dir=newer).startswith("policy_sha256 '")
    # a build from before the policy ran on the CPU everywhere (no policy_device) is made again
    older = write_d4rl(tmp_path / "older" / d4rl_filename("hopper", "medium"), rows,
                       {k: v for k, v in read_metadata(path).items() if k != "policy_device"})
    assert cache_mismatch("hopper-medium", older, size=2500, num_envs=3, policy_dir=policies) == (
        "policy_device None, expected 'cpu'")
    # a file this generator did not make is not judged
    foreign = write_d4rl(tmp_path / d4rl_filename("hopper", "medium"), rows, {"generator": "someone"})
    assert cache_mismatch("hopper-medium", foreign, policy_dir=policies) is None
    # nor one whose policies are not there to compare with
    assert cache_mismatch("hopper-medium", path, size=2500, num_envs=3, policy_dir=tmp_path / "none") is None


def test_the_behaviour_policy_runs_on_the_cpu_beside_c_mujoco(policies, monkeypatch):
    """The rollout (policy, sampling, env state) runs with the CPU as the default device, so a
    machine's accelerator cannot change the rows."""
    from upq_jax.data.generate import recipes

    seen = []

    def spy(env, spec, params, *args):
        seen.append(jax.config.jax_default_device)
        return rollout(env, spec, params, *args)

    rollout = recipes.rollout
    monkeypatch.setattr(recipes, "rollout", spy)
    _, meta = recipes.generate_arrays("hopper", "medium", 300, "mujoco", 0, 2, policies, None, False)
    cpu = jax.devices("cpu")[0]  # (the default device otherwise: None)
    assert seen == [cpu] and meta["policy_device"] == "cpu"


def _chain(x, layers, fused):
    """numpy: each matmul as multiply-adds over k = 0, 1, ... in float32, each rounded once (a fused
    multiply-add) or product and sum rounded apart."""
    for i, (w, b) in enumerate(layers):
        acc = np.broadcast_to(b, (x.shape[0],) + b.shape).astype(np.float32)
        for k in range(w.shape[0]):
            if fused:
                acc = (acc.astype(np.float64) + x[:, k:k + 1].astype(np.float64) * w[k].astype(np.float64))
                acc = acc.astype(np.float32)
            else:
                acc = acc + x[:, k:k + 1] * w[k]
        x = np.maximum(acc, 0) if i < len(layers) - 1 else acc
    return x


def test_the_behaviour_policy_sums_its_matmuls_in_a_fixed_order(policies):
    """Actor's function, each row's bits independent of the batch, and those of a chain of float32
    multiply-adds (XLA's own matmuls pick their blocking by shape and machine)."""
    from upq_jax.data.generate.rollout import fixed_order_actor

    spec, params, _ = load_policy("hopper", "medium", policies)
    params = jax.tree.map(jnp.asarray, params)
    obs = 2.0 * jax.random.normal(jax.random.key(0), (64, 11))
    fn = jax.jit(fixed_order_actor)
    mu, log_std = fn(params, obs)
    ref_mu, ref_log_std = spec.actor_apply(params, obs)
    np.testing.assert_allclose(mu, ref_mu, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(log_std, ref_log_std, rtol=1e-5, atol=1e-5)
    for m in (1, 2, 7):
        assert np.array_equal(fn(params, obs[:m])[0], mu[:m])
    layers = [(np.asarray(d["kernel"]), np.asarray(d["bias"])) for _, d in sorted(params["MLP_0"].items())]
    out = np.asarray(jnp.concatenate([mu, log_std], -1))

    def chain(fused):
        x = _chain(np.asarray(obs), layers, fused)
        return np.concatenate([x[:, :3], np.clip(x[:, 3:], LOG_STD_MIN, LOG_STD_MAX)], -1)

    assert any(np.array_equal(chain(fused), out) for fused in (True, False))


def test_the_rollout_samples_from_the_fixed_order_policy(policies, monkeypatch):
    from upq_jax.data.generate import recipes, rollout

    calls = []
    fixed = rollout.fixed_order_actor
    monkeypatch.setattr(rollout, "fixed_order_actor", lambda *a: calls.append(1) or fixed(*a))
    monkeypatch.setattr(rollout, "_FNS", {})  # trace the chunk program again
    recipes.generate_arrays("hopper", "medium", 300, "mujoco", 0, 2, policies, None, False)
    assert calls


def test_generation_without_a_cpu_backend_is_one_clear_line(policies, monkeypatch):
    from upq_jax.data.generate import recipes

    def devices(platform=None):
        raise RuntimeError(f"Unknown backend {platform}")

    monkeypatch.setattr(recipes.jax, "devices", devices)
    monkeypatch.setenv("JAX_PLATFORMS", "cuda")
    with pytest.raises(ValueError, match=r"^dataset generation runs the behaviour policy on 'cpu', which JAX does "
                                         r"not have here \(JAX_PLATFORMS='cuda'\); allow it, e.g. "
                                         r"JAX_PLATFORMS=cuda,cpu$"):
        recipes.generate_arrays("hopper", "medium", 300, "mujoco", 0, 2, policies, None, False)


def test_describe_and_bench(medium, policies):
    path, rows, _ = medium
    d = describe(path)
    assert d["transitions"] == 2500 and d["env_name"] == "hopper" and d["kind"] == "medium"
    assert d["episodes"] == len(_episode_ends(rows))
    assert np.isclose(d["return_mean"] * d["episodes"], rows["rewards"].astype(np.float64).sum())
    assert d["score_mean"] is not None and d["metadata"]["policy_level"] == "medium"
    recs = bench_generate(["medium"], ["hopper"], size=200, backend="mujoco", num_envs=2,
                          policy_dir=policies)
    assert len(recs) == 1 and recs[0]["transitions"] == 200 and recs[0]["transitions_per_s"] > 0
    assert recs[0]["stand_in"] is False and recs[0]["kind"] == "medium"
