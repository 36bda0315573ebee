"""upq_jax.data: D4RL read/write/validation, Minari conversion, sampling, dataset resolution."""

from __future__ import annotations

import os
import sys
import types

import h5py
import jax
import numpy as np
import pytest

from upq_jax.data import (
    Dataset,
    DatasetError,
    d4rl_filename,
    default_paths,
    episode_returns_from_rows,
    read_d4rl,
    read_minari,
    resolve_dataset,
    sample,
    to_transitions,
    write_d4rl,
)

# Episodes of the hand-made rows: 0-2 end by time-out at 2, 3-4 terminate at 4, 5-7 are cut
# by the end of the data. Rows 2 (time-out) drops; row 7 drops too when next obs is derived.
TIMEOUTS = np.array([0, 0, 1, 0, 0, 0, 0, 0], bool)
TERMINALS = np.array([0, 0, 0, 0, 1, 0, 0, 0], bool)
HOPPER = (11, 3)


def rows(n=8, dims=(3, 2), reward=None, next_obs=True, infos=False):
    """Raw D4RL rows; observations[i] = i + [0, .1, .2, ...] so rows are recognisable."""
    obs = (np.arange(n)[:, None] + 0.1 * np.arange(dims[0])).astype(np.float32)
    out = {
        "observations": obs,
        "actions": np.tile(np.linspace(-1, 1, dims[1], dtype=np.float32), (n, 1)),
        "rewards": np.arange(n, dtype=np.float32) if reward is None else np.full(n, reward),
        "terminals": np.resize(TERMINALS, n),
        "timeouts": np.resize(TIMEOUTS, n),
    }
    if next_obs:
        out["next_observations"] = obs + 0.5
    if infos:
        out["infos"] = {
            "qpos": np.ones((n, 4)),
            "qvel": np.zeros((n, 5)),
            "action_log_probs": np.full(n, -1.5, np.float32),
        }
    return out


def write_raw(path, arrays, metadata=None):
    """A file as a foreign tool (D4RL) writes it: no checks, no completeness flag."""
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
        for key, value in (metadata or {}).items():
            f.create_dataset(f"metadata/{key}", data=value)
    return path


def test_round_trip(tmp_path):
    arrays = rows(infos=True)
    path = write_d4rl(
        tmp_path / "sub" / "x.hdf5", arrays, {"algorithm": "SAC", "policy": {"seed": 3}}
    )
    got, meta = read_d4rl(path)
    assert sorted(got) == sorted(
        [k for k in arrays if k != "infos"] + ["infos/qpos", "infos/qvel", "infos/action_log_probs"]
    )
    for key, value in arrays.items():
        if key != "infos":
            np.testing.assert_array_equal(got[key], value)
            assert got[key].dtype == value.dtype
    for key, value in arrays["infos"].items():
        np.testing.assert_array_equal(got[f"infos/{key}"], value)
        assert got[f"infos/{key}"].dtype == value.dtype
    assert meta["algorithm"] == "SAC" and meta["policy/seed"] == 3
    assert meta["complete"] is True and meta["n_transitions"] == 8
    assert os.listdir(tmp_path / "sub") == ["x.hdf5"]  # no temporary file left behind
    assert "infos/qpos" not in read_d4rl(path, infos=False)[0]


def test_timeouts_dropped_with_next_observations(tmp_path):
    got, _ = read_d4rl(write_raw(tmp_path / "d.hdf5", rows()))
    t = to_transitions(got, "d")
    keep = [0, 1, 3, 4, 5, 6, 7]
    np.testing.assert_array_equal(t["reward"], keep)
    np.testing.assert_array_equal(t["obs"], rows()["observations"][keep])
    np.testing.assert_array_equal(t["next_obs"], rows()["observations"][keep] + 0.5)
    np.testing.assert_array_equal(t["terminated"], [0, 0, 0, 1, 0, 0, 0])
    assert t["truncated"].dtype == bool and not t["truncated"].any()
    assert t["obs"].dtype == np.float32 and t["terminated"].dtype == bool


def test_next_observations_derived(tmp_path):
    got, _ = read_d4rl(write_raw(tmp_path / "d.hdf5", rows(next_obs=False)))
    t = to_transitions(got, "d")
    keep = [0, 1, 3, 4, 5, 6]  # 2 timed out; 7 is last and its next obs unknown
    obs = rows()["observations"]
    np.testing.assert_array_equal(t["reward"], keep)
    np.testing.assert_array_equal(t["next_obs"], obs[np.array(keep) + 1])
    # A row that both terminates and times out is kept; a terminal last row is kept too.
    both = rows(n=3, next_obs=False)
    both["terminals"] = np.array([0, 1, 1], bool)
    both["timeouts"] = np.array([0, 1, 0], bool)
    np.testing.assert_array_equal(to_transitions(both, "b")["reward"], [0, 1, 2])


def test_episode_returns():
    r = np.arange(8, dtype=np.float32)
    np.testing.assert_allclose(episode_returns_from_rows(r, TERMINALS, TIMEOUTS), [3, 7, 18])
    np.testing.assert_allclose(episode_returns_from_rows(r[:5], TERMINALS[:5], TIMEOUTS[:5]), [3, 7])


def _corrupt(arrays, key, fn):
    arrays[key] = fn(arrays[key])
    return arrays


def _nan(a):
    a = a.copy()
    a[5, 1] = np.nan
    return a


@pytest.mark.parametrize(
    "arrays, dims, message",
    [
        ({k: v for k, v in rows().items() if k != "rewards"}, None, "missing key 'rewards'"),
        (_corrupt(rows(), "observations", _nan), None, "NaN in observations at row 5"),
        (
            _corrupt(rows(), "rewards", lambda a: a[:-1]),
            None,
            "length mismatch: observations has 8 rows but rewards has 7",
        ),
        (rows(), (17, 2), "obs dim 3 but env expects 17"),
        (rows(), (3, 6), "action dim 2 but env expects 6"),
        (_corrupt(rows(), "terminals", lambda a: a * 2.0), None, "terminals has values other"),
        (_corrupt(rows(), "actions", lambda a: a[:, 0]), None, "actions must be 2-D"),
    ],
    ids=["missing", "nan", "length", "obs-dim", "action-dim", "flags", "actions-1d"],
)
def test_invalid_rows(tmp_path, arrays, dims, message):
    path = write_raw(tmp_path / "bad.hdf5", arrays)
    with pytest.raises(DatasetError) as e:
        read_d4rl(path, dims)
    _one_line(e, path, message)
    if dims is None:  # the writer refuses what the reader would
        with pytest.raises(DatasetError) as e:
            write_d4rl(tmp_path / "out.hdf5", arrays)
        _one_line(e, tmp_path / "out.hdf5", message)
        assert not (tmp_path / "out.hdf5").exists()


def _one_line(e, path, text):
    message = str(e.value)
    assert "\n" not in message and message.startswith(f"{path}: ") and text in message


def test_truncated_file(tmp_path):
    path = write_d4rl(tmp_path / "t.hdf5", rows(n=500))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError) as e:
        read_d4rl(path)
    _one_line(e, path, "truncated or corrupt HDF5 file")


def test_not_hdf5_and_missing(tmp_path):
    path = tmp_path / "x.hdf5"
    path.write_text("observations,actions\n1,2\n")
    with pytest.raises(DatasetError) as e:
        read_d4rl(path)
    _one_line(e, path, "not an HDF5 file")
    with pytest.raises(DatasetError) as e:
        read_d4rl(tmp_path / "none.hdf5")
    _one_line(e, tmp_path / "none.hdf5", "no such file")


def test_incomplete_generated_file(tmp_path):
    path = write_raw(tmp_path / "g.hdf5", rows(), {"upq_jax_version": "0.1.0", "n_transitions": 8})
    with pytest.raises(DatasetError) as e:
        read_d4rl(path)
    _one_line(e, path, "incomplete file written by upq_jax")
    with h5py.File(path, "a") as f:
        f["metadata/complete"] = True
    assert read_d4rl(path)[0]["rewards"].shape == (8,)
    with h5py.File(path, "a") as f:
        f["metadata/n_transitions"][()] = 9
    with pytest.raises(DatasetError, match="n_transitions=9 but 8 rows"):
        read_d4rl(path)


def test_crash_while_writing_leaves_nothing(tmp_path, monkeypatch):
    def crash(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        write_d4rl(tmp_path / "c.hdf5", rows())
    assert os.listdir(tmp_path) == []


def test_sample_shapes_and_uniformity():
    m = 8
    raw = rows(n=m) | {"timeouts": np.zeros(m, bool)}
    ds = Dataset.from_numpy(to_transitions(raw, "s"))
    assert ds.size == m
    batch = jax.jit(sample, static_argnums=2)(ds, jax.random.key(0), 8192)
    assert batch.obs.shape == (8192, 3) and batch.action.shape == (8192, 2)
    assert batch.reward.shape == batch.terminated.shape == (8192,)
    assert batch.obs.dtype == np.float32 and batch.terminated.dtype == bool
    counts = np.bincount(np.asarray(batch.reward).astype(int), minlength=m)
    assert counts.size == m and np.all(np.abs(counts - 8192 / m) < 0.15 * 8192 / m), counts
    np.testing.assert_array_equal(np.asarray(batch.obs[:, 0]), np.asarray(batch.reward))
    keys = jax.random.split(jax.random.key(1), 3)
    many = jax.vmap(lambda k: sample(ds, k, 5))(keys)
    assert many.next_obs.shape == (3, 5, 3)


# ---- Minari -------------------------------------------------------------------------------


def _episode(t, obs_dim, terminated, offset=0.0):
    return types.SimpleNamespace(
        observations=offset + np.arange((t + 1) * obs_dim, dtype=float).reshape(t + 1, obs_dim),
        actions=np.zeros((t, 3), np.float32),
        rewards=np.ones(t),
        terminations=np.array([False] * (t - 1) + [terminated]),
        truncations=np.array([False] * (t - 1) + [not terminated]),
    )


def fake_minari(monkeypatch, root, obs_dim=11, episodes=None):
    """A stand-in `minari` module whose datasets live under `root` (dirs must exist)."""
    calls = []

    def load_dataset(dataset_id):
        assert os.environ["MINARI_DATASETS_PATH"] == os.fspath(root)
        assert (root / dataset_id).is_dir()
        calls.append(dataset_id)
        eps = episodes or [_episode(3, obs_dim, True), _episode(2, obs_dim, False, 100.0)]
        return types.SimpleNamespace(iterate_episodes=lambda: iter(eps))

    module = types.ModuleType("minari")
    module.load_dataset = load_dataset
    monkeypatch.setitem(sys.modules, "minari", module)
    for kind in ("medium", "expert"):
        for env in ("hopper", "walker2d", "halfcheetah"):
            (root / "mujoco" / env / f"{kind}-v0").mkdir(parents=True, exist_ok=True)
    return calls


def test_minari_conversion(tmp_path, monkeypatch):
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    calls = fake_minari(monkeypatch, tmp_path)
    got, meta = read_minari("hopper", "medium", tmp_path, dims=HOPPER)
    assert "MINARI_DATASETS_PATH" not in os.environ  # restored
    assert calls == ["mujoco/hopper/medium-v0"] and "v5" in meta["note"]
    ep0, ep1 = _episode(3, 11, True), _episode(2, 11, False, 100.0)
    np.testing.assert_array_equal(
        got["observations"], np.concatenate([ep0.observations[:-1], ep1.observations[:-1]])
    )
    np.testing.assert_array_equal(
        got["next_observations"], np.concatenate([ep0.observations[1:], ep1.observations[1:]])
    )
    np.testing.assert_array_equal(got["terminals"], [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(got["timeouts"], [0, 0, 0, 0, 1])
    assert got["observations"].dtype == np.float32 and got["rewards"].shape == (5,)
    assert to_transitions(got, "m")["reward"].shape == (4,)  # the truncated last step drops
    calls.clear()
    assert len(read_minari("hopper", "medium-expert", tmp_path)[0]["rewards"]) == 10
    assert calls == ["mujoco/hopper/medium-v0", "mujoco/hopper/expert-v0"]


def test_minari_errors(tmp_path, monkeypatch):
    bad = _episode(3, 11, True)
    bad.actions = bad.actions[:2]
    fake_minari(monkeypatch, tmp_path, episodes=[bad])
    with pytest.raises(DatasetError, match="4 observations for 2 actions"):
        read_minari("hopper", "medium", tmp_path)
    with pytest.raises(DatasetError, match="obs dim 11 but env expects 17"):
        fake_minari(monkeypatch, tmp_path)
        read_minari("hopper", "medium", tmp_path, dims=(17, 3))
    with pytest.raises(DatasetError, match="Minari has no such dataset"):
        read_minari("hopper", "random", tmp_path)
    monkeypatch.setitem(sys.modules, "minari", None)  # makes `import minari` fail
    with pytest.raises(ImportError, match=r'pip install -e "\.\[minari\]"'):
        read_minari("hopper", "medium", tmp_path)


# ---- resolution ---------------------------------------------------------------------------


@pytest.fixture
def home(tmp_path, monkeypatch):
    for var in ("D4RL_DATASET_DIR", "MINARI_DATASETS_PATH", "UPQ_JAX_DATA_DIR"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", os.fspath(tmp_path / "home"))
    monkeypatch.setitem(sys.modules, "minari", None)
    return tmp_path / "home"


def test_default_paths(home, monkeypatch, tmp_path):
    assert default_paths() == {
        "d4rl": home / ".d4rl/datasets",
        "minari": home / ".minari/datasets",
        "cache": home / ".cache/upq_jax/datasets",
    }
    monkeypatch.setenv("D4RL_DATASET_DIR", os.fspath(tmp_path / "d"))
    monkeypatch.setenv("UPQ_JAX_DATA_DIR", os.fspath(tmp_path / "c"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", os.fspath(tmp_path / "m"))
    expected = {"d4rl": tmp_path / "d", "minari": tmp_path / "m", "cache": tmp_path / "c"}
    assert default_paths() == expected


def test_resolution_order(home, monkeypatch, tmp_path):
    name = d4rl_filename("hopper", "medium")
    assert name == "hopper_medium-v2.hdf5"
    assert d4rl_filename("walker2d", "medium-replay") == "walker2d_medium_replay-v2.hdf5"
    logs = []

    def resolve(**kw):
        logs.clear()
        ds, info = resolve_dataset("hopper-medium", log=logs.append, dims=HOPPER, **kw)
        assert f"{info.source} {info.path} (" in logs[-1]
        return float(ds.transitions.reward[0]), info

    with pytest.raises(DatasetError, match="no dataset found"):
        resolve()

    generated = []

    def generate(task, path):
        generated.append((task, path))
        write_d4rl(path, rows(dims=HOPPER, reward=4.0), {"generator": "test"})

    cache = home / ".cache/upq_jax/datasets" / name
    ds, info = resolve_dataset("hopper-medium", generate_fn=generate, log=logs.append, dims=HOPPER)
    assert generated == [("hopper-medium", cache)] and info.source == "generated"
    assert info.path == os.fspath(cache) and "generating" in logs[0]
    assert info.n_transitions == ds.size == 7 and info.n_episodes == 3
    np.testing.assert_allclose(info.return_mean, 4.0 * 8 / 3, rtol=1e-6)
    assert info.score_mean is not None and info.metadata["generator"] == "test"
    assert resolve(generate_fn=generate)[1].source == "generated" and len(generated) == 1

    # A Minari copy wins over the cache, but only when minari is installed.
    minari_root = home / ".minari/datasets"
    (minari_root / "mujoco/hopper/medium-v0").mkdir(parents=True)
    assert resolve()[1].source == "generated" and 'pip install -e ".[minari]"' in logs[0]
    fake_minari(monkeypatch, minari_root)
    value, info = resolve()
    assert (value, info.source) == (1.0, "minari") and "v5" in logs[-1]

    d4rl_dir = tmp_path / "d4rl"
    write_raw((d4rl_dir.mkdir() or d4rl_dir) / name, rows(dims=HOPPER, reward=2.0))
    assert resolve(d4rl_dir=d4rl_dir)[:1] == (2.0,)
    monkeypatch.setenv("D4RL_DATASET_DIR", os.fspath(d4rl_dir))
    value, info = resolve()
    assert (value, info.source, info.path) == (2.0, "d4rl", os.fspath(d4rl_dir / name))

    own = write_d4rl(tmp_path / "mine.hdf5", rows(dims=HOPPER, reward=3.0))
    assert resolve(dataset_path=own)[:1] == (3.0,)
    assert resolve(dataset_path=own)[1].source == "path"
    with pytest.raises(DatasetError, match="no such file"):
        resolve(dataset_path=tmp_path / "absent.hdf5")  # an explicit path never falls back


def test_an_out_of_date_cache_is_generated_again(home):
    """`cache_check` names what changed; the file is then remade, or refused without generate_fn."""
    made, logs = [], []

    def generate(task, path):
        made.append(path)
        write_d4rl(path, rows(dims=HOPPER, reward=float(len(made))), {"generator": "test"})

    stale = {"reason": None}
    resolve = lambda **kw: resolve_dataset("hopper-medium", log=logs.append, dims=HOPPER,  # noqa: E731
                                           cache_check=lambda p: stale["reason"], **kw)
    ds, _ = resolve(generate_fn=generate)
    assert len(made) == 1 and float(ds.transitions.reward[0]) == 1.0
    assert float(resolve(generate_fn=generate)[0].transitions.reward[0]) == 1.0 and len(made) == 1  # current
    stale["reason"] = "policy_sha256 'a', expected 'b'"
    logs.clear()
    ds, info = resolve(generate_fn=generate)
    assert len(made) == 2 and float(ds.transitions.reward[0]) == 2.0 and info.source == "generated"
    assert "is out of date (policy_sha256 'a', expected 'b'); generating it again" in logs[0]
    with pytest.raises(DatasetError, match=r"out of date \(policy_sha256 'a', expected 'b'\); delete it"):
        resolve()


def test_resolution_errors(home, tmp_path):
    with pytest.raises(ValueError, match="unknown task"):
        resolve_dataset("hopper-nonsense", log=lambda s: None, dims=HOPPER)
    with pytest.raises(ValueError, match="names no dataset kind"):
        resolve_dataset("hopper", log=lambda s: None, dims=HOPPER)
    with pytest.raises(DatasetError, match="wrote no file"):
        resolve_dataset(
            "hopper-medium", generate_fn=lambda t, p: None, log=lambda s: None, dims=HOPPER
        )
    bad = write_raw(tmp_path / "bad.hdf5", rows())
    with pytest.raises(DatasetError, match="obs dim 3 but env expects 11"):
        resolve_dataset("hopper-medium", dataset_path=bad, log=lambda s: None)  # env's dims
    (home / ".minari/datasets/mujoco/hopper/medium-v0").mkdir(parents=True)
    logs = []
    with pytest.raises(DatasetError, match="no dataset found"):
        resolve_dataset("hopper-medium", log=logs.append, dims=HOPPER)
    assert 'pip install -e ".[minari]"' in logs[0]
