"""Pretrained ensembles by task name (`finetune --ensemble hopper-medium`) as well as by path."""

import functools
from pathlib import Path

import jax
import pytest

import upq_jax
from upq_jax import cli
from upq_jax import config as C
from upq_jax import pipeline as P
from upq_jax.agents import cql
from upq_jax.networks import AgentSpec
from upq_jax.pipeline.ensembles import ENV_VAR, available_ensembles, ensemble_dir, resolve_ensemble
from upq_jax.training import pretrain


@functools.cache
def _states(obs_dim: int, action_dim: int, n: int = 2) -> cql.CQLState:
    cfg = cql.CQLConfig(AgentSpec(obs_dim, action_dim, (8, 8)))
    return jax.vmap(cql.init, in_axes=(0, None))(jax.random.split(jax.random.key(0), n), cfg)


def _write_ensemble(path: Path, obs_dim=11, action_dim=3) -> Path:
    return pretrain.save_ensemble(path, _states(obs_dim, action_dim), {"task": path.stem})


@pytest.fixture
def assets(tmp_path, monkeypatch):
    folder = tmp_path / "ensembles"
    folder.mkdir()
    monkeypatch.setenv(ENV_VAR, str(folder))
    return folder


def test_default_folder_is_the_packages_assets(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert ensemble_dir() == Path(upq_jax.__file__).parent / "assets" / "ensembles"


def test_resolve_by_name_and_by_path(assets, tmp_path):
    assert available_ensembles() == []
    path = _write_ensemble(assets / "hopper-medium.msgpack")
    assert available_ensembles() == ["hopper-medium"]
    assert resolve_ensemble("hopper-medium") == path
    spec, params, meta = pretrain.load_ensemble(resolve_ensemble("hopper-medium"))
    assert (spec.obs_dim, spec.action_dim, meta["task"]) == (11, 3, "hopper-medium")
    assert params["log_alpha"].shape == (2,)
    elsewhere = _write_ensemble(tmp_path / "mine.msgpack")
    assert resolve_ensemble(elsewhere) == elsewhere and resolve_ensemble(str(elsewhere)) == elsewhere


def test_missing_name_names_the_tasks_that_have_one(assets):
    with pytest.raises(FileNotFoundError, match="tasks with one: none") as e:
        resolve_ensemble("hopper-medium")
    assert "\n" not in str(e.value)
    _write_ensemble(assets / "hopper-medium.msgpack")
    _write_ensemble(assets / "walker2d-medium-replay.msgpack")
    with pytest.raises(FileNotFoundError, match="tasks with one: hopper-medium, walker2d-medium-replay"):
        resolve_ensemble("halfcheetah-medium")


def test_cli_tasks_lists_them_and_finetune_resolves_a_name(assets, tmp_path, monkeypatch, capsys):
    assert cli.main(["tasks"]) == 0
    assert "pretrained ensembles: none" in capsys.readouterr().out
    path = _write_ensemble(assets / "hopper-medium.msgpack")
    assert cli.main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "pretrained ensembles: hopper-medium" in out
    assert "hopper-random (paper): pretrain.hidden=(256, 256, 256)" in out  # config.TASK_SETTINGS
    assert C.describe_task_settings("quick") == [] and all(
        "(paper)" not in line for line in C.describe_task_settings("paper"))

    seen = {}
    monkeypatch.setattr(P, "run_all", lambda st, upto, ensemble, **kw: seen.update(upto=upto, ensemble=ensemble))
    base = ["finetune", "--task", "hopper-medium", "--preset", "test", "--out", str(tmp_path / "out")]
    assert cli.main(base + ["--ensemble", "hopper-medium"]) == 0
    assert seen == {"upto": "finetune", "ensemble": path}
    assert cli.main(base + ["--ensemble", "walker2d-medium"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "walker2d-medium" in err and "tasks with one: hopper-medium" in err


def test_an_ensemble_is_loaded_for_fine_tuning_only_on_an_env_of_its_sizes(tmp_path):
    from upq_jax.envs import make_env

    path = _write_ensemble(tmp_path / "hopper-medium.msgpack")  # 2 members, hopper's sizes
    spec, params, n = pretrain.load_members(path, make_env("hopper-medium", "mujoco"), "hopper-medium")
    assert (spec.obs_dim, spec.action_dim, spec.hidden, n) == (11, 3, (8, 8), 2)
    with pytest.raises(ValueError, match=r"ensemble dims \(11, 3\) do not match walker2d-medium \(17, 6\)") as e:
        pretrain.load_members(path, make_env("walker2d-medium", "mujoco"), "walker2d-medium")
    assert "\n" not in str(e.value)
