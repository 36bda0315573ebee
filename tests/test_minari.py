"""Data sources: Minari datasets written by minari's own DataCollector (gymnasium Hopper-v5,
tiny, in a tmp MINARI_DATASETS_PATH) read by id, folder and main_data.hdf5, and as a task's
Minari source; sources that must exist fail in one line; the summary names its data source and
calls only D4RL's own data comparable with the paper."""

import os
import warnings

import numpy as np
import pytest

from upq_jax.data import DatasetError, resolve_dataset
from upq_jax.data import minari as M
from upq_jax.data.resolve import source_problem
from upq_jax.pipeline.report import comparable, format_table

minari = pytest.importorskip("minari")
gym = pytest.importorskip("gymnasium")

HOPPER = (11, 3)


datasets_path = M._datasets_path  # the reader's own: Minari reads the variable on each call


def collect(dataset_id: str, episodes: int, steps: int, seed: int) -> None:
    """Random actions in Hopper-v5, recorded by minari.DataCollector into $MINARI_DATASETS_PATH."""
    env = minari.DataCollector(gym.make("Hopper-v5", max_episode_steps=steps))
    env.action_space.seed(seed)
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            done = term or trunc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari's notes on an unset description / eval env
        env.create_dataset(dataset_id=dataset_id, algorithm_name="random", author="test",
                           author_email="test@example.com", code_permalink="none")
    env.close()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    with datasets_path(root):
        collect("test/hopper/tiny-v0", episodes=3, steps=25, seed=0)
        collect("mujoco/hopper/medium-v0", episodes=2, steps=20, seed=10)  # the id hopper-medium reads
    return root


def minari_rows(root, dataset_id):
    """What minari itself loads, as raw rows (observations t, t+1; actions; rewards; flags)."""
    with datasets_path(root):
        eps = list(minari.load_dataset(dataset_id).iterate_episodes())
    cat = lambda f: np.concatenate([f(e) for e in eps])  # noqa: E731
    return {"observations": cat(lambda e: e.observations[:-1]), "next_observations": cat(lambda e: e.observations[1:]),
            "actions": cat(lambda e: e.actions), "rewards": cat(lambda e: e.rewards),
            "terminals": cat(lambda e: e.terminations), "timeouts": cat(lambda e: e.truncations)}


def test_a_minari_dataset_by_path_folder_and_id(store):
    want = minari_rows(store, "test/hopper/tiny-v0")
    folder = store / "test/hopper/tiny-v0"
    for given in (folder / "data" / "main_data.hdf5", folder, folder / "data"):
        rows, meta = M.read_minari_path(given, HOPPER)
        assert set(rows) == set(want), given
        for k, v in want.items():
            np.testing.assert_allclose(rows[k], v, rtol=1e-6, err_msg=f"{given}: {k}")
        assert meta["minari_id"] == "test/hopper/tiny-v0" and meta["minari_env"] == "Hopper-v5" and "v5" in meta["note"]
    logs = []
    for given in (folder / "data" / "main_data.hdf5", "test/hopper/tiny-v0"):  # a file; an id in the store
        logs.clear()
        ds, info = resolve_dataset("hopper-medium", dataset_path=given, minari_dir=store, log=logs.append)
        assert info.source == "minari" and "gymnasium v5" in logs[-1]
        # steps that end by time-out alone are dropped, as for D4RL files
        assert info.n_transitions == ds.size == int((~want["timeouts"] | want["terminals"]).sum())
        np.testing.assert_allclose(np.asarray(ds.transitions.reward[:5]), want["rewards"][:5], rtol=1e-6)


def test_a_tasks_minari_source_reads_through_minari(store, tmp_path):
    want = minari_rows(store, "mujoco/hopper/medium-v0")
    logs = []
    ds, info = resolve_dataset("hopper-medium", source="minari", minari_dir=store, d4rl_dir=tmp_path, log=logs.append)
    assert info.source == "minari" and info.path == os.fspath(store / "mujoco/hopper/medium-v0")
    assert ds.size == int((~want["timeouts"] | want["terminals"]).sum())
    np.testing.assert_allclose(np.asarray(ds.transitions.obs[:3]), want["observations"][:3], rtol=1e-6)


def test_sources_that_must_exist_fail_in_one_line(store, tmp_path):
    empty = tmp_path / "empty"
    problem = source_problem("hopper-medium", "d4rl", d4rl_dir=empty)
    assert "no D4RL file" in problem and "hopper_medium-v2.hdf5" in problem and "\n" not in problem
    with pytest.raises(DatasetError, match="no D4RL file"):
        resolve_dataset("hopper-medium", source="d4rl", d4rl_dir=empty, log=lambda s: None)
    problem = source_problem("hopper-expert", "minari", minari_dir=store)
    assert "mujoco/hopper/expert-v0 is not in" in problem and "minari download mujoco/hopper/expert-v0" in problem
    assert "Minari has no medium-replay dataset" in source_problem("hopper-medium-replay", "minari", minari_dir=store)
    assert "no such file or folder" in source_problem("hopper-medium", dataset_path=tmp_path / "nope.hdf5")
    assert "applies only without it" in source_problem("hopper-medium", "d4rl", dataset_path=store)
    assert "unknown data source 'kaggle'" in source_problem("hopper-medium", "kaggle")
    assert source_problem("hopper-medium", "minari", minari_dir=store) is None
    assert source_problem("hopper-medium", "generated", d4rl_dir=empty) is None


def test_not_a_minari_folder(tmp_path):
    with pytest.raises(DatasetError, match="not a Minari dataset"):
        M.read_minari_path(tmp_path)
    assert M.data_dir(tmp_path) is None and M.data_dir(tmp_path / "absent") is None


@pytest.mark.parametrize("source, heading, comparable_", [
    ("d4rl", "data: D4RL,", True),
    ("generated", "data: generated by upq_jax, not D4RL's,", False),
    ("minari", "data: Minari (gymnasium v5 envs, not D4RL's),", False),
    (None, "data: unrecorded,", False),
])
def test_the_summary_names_its_data_source(source, heading, comparable_):
    summary = {"task": "hopper-medium", "preset": "paper", "overrides": {}, "env_steps": 200_000, "device": "H100",
               "comparable": comparable("paper", {}, source), "table": [],
               "dataset": None if source is None else {"source": source}}
    text = format_table(summary)
    assert heading in text.splitlines()[0] and summary["comparable"] == comparable_
    assert ("NOT comparable" in text) != comparable_
    if not comparable_:
        assert "The offline data are not D4RL's" in text  # the settings are the paper's: the data are why
    reduced = format_table({**summary, "preset": "quick", "comparable": comparable("quick", {}, source)})
    assert "This is a reduced configuration: NOT comparable to the paper." in reduced
