"""The CLI's edges: errors that must come before anything is written (one line, exit status 2),
--version, --debug, every option described, and the notice of a long run on a machine without GPU."""

import dataclasses
import importlib.util
import shutil
import subprocess
import tomllib
import warnings
from pathlib import Path

import pytest
import tyro

from upq_jax import cli, version
from upq_jax import config as C
from upq_jax.pipeline import Stages
from upq_jax.version import __version__


def run(args, capsys):
    rc = cli.main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err.strip()


@pytest.fixture
def bare(tmp_path, monkeypatch):
    """No dataset anywhere (a pipeline would generate one into tmp/cache)."""
    for var, sub in (("UPQ_JAX_DATA_DIR", "cache"), ("D4RL_DATASET_DIR", "d4rl"), ("MINARI_DATASETS_PATH", "minari"),
                     ("UPQ_JAX_ENSEMBLE_DIR", "ensembles")):
        monkeypatch.setenv(var, str(tmp_path / sub))
    monkeypatch.delenv("UPQ_JAX_DEBUG", raising=False)
    return tmp_path


def nothing_written(root: Path):
    assert not (root / "res").exists() and not (root / "cache").exists()


@pytest.mark.parametrize("args, message", [
    (["finetune", "--ensemble", "MISSING"], "--ensemble MISSING: no such file and no pretrained ensemble"),
    (["pretrain", "--ensemble", "{file}"], "--ensemble applies to finetune and run"),
    (["run", "--data.source", "d4rl"], "no D4RL file"),
    (["run", "--data.source", "minari"], "Minari dataset mujoco/hopper/medium-v0 is not in"),
    (["run", "--data.source", "minari", "--task", "hopper-random"], "Minari has no random dataset"),
    (["run", "--data.source", "d4rl", "--data.dataset", "{file}"], "--data.source d4rl applies only without it"),
    (["run", "--data.dataset", "mujoco/hopper/expert-v0"], "no Minari dataset of that id"),
    (["run", "--log", "none", "--log", "wandb"], "--log none cannot be combined with wandb"),
])
def test_refused_before_anything_is_written(bare, capsys, args, message):
    file = bare / "some.msgpack"
    file.write_bytes(b"x")
    args = [a.replace("{file}", str(file)) for a in args]
    rc, _, err = run(args + ["--preset", "test", "--out", str(bare / "res"), "--no-progress"]
                     + ["--task", "hopper-medium"] * ("--task" not in args), capsys)
    assert rc == 2 and message in err and len(err.splitlines()) == 1 and err.startswith("error: "), err
    nothing_written(bare)


def test_a_missing_logger_package_is_refused_first(bare, capsys, monkeypatch):
    from upq_jax import tracking

    real = tracking.importlib.util.find_spec
    monkeypatch.setattr(tracking.importlib.util, "find_spec", lambda n: None if n == "tensorboardX" else real(n))
    rc, _, err = run(["run", "--task", "hopper-medium", "--preset", "test", "--out", str(bare / "res"),
                      "--log", "tensorboard"], capsys)
    assert rc == 2 and err == ('error: --log tensorboard needs tensorboardX: pip install "upq_jax[tensorboard]" '
                               '(from a checkout: pip install -e ".[tensorboard]")')
    nothing_written(bare)


def test_version(capsys):
    rc, out, _ = run(["--version"], capsys)
    assert rc == 0 and out.strip() == f"upq_jax {__version__}"
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert pyproject["project"]["version"] == __version__  # the package says what it was installed as


def test_source_commit_is_none_for_a_copy_outside_its_checkout(tmp_path):
    """A package installed into site-packages names no commit, even where that folder lies in
    another repository (a project's .venv)."""
    other = tmp_path / "project"
    pkg = other / ".venv" / "site-packages" / "upq_jax"
    pkg.mkdir(parents=True)
    shutil.copy(version.__file__, pkg / "version.py")
    for cmd in (["init", "-q"], ["-c", "user.email=a@b", "-c", "user.name=a", "commit", "-q", "--allow-empty",
                                 "-m", "x"]):
        subprocess.run(["git", *cmd], cwd=other, check=True, capture_output=True)
    spec = importlib.util.spec_from_file_location("copied_version", pkg / "version.py")
    copied = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(copied)
    assert copied.source_commit() is None and copied.source_commit(mark_dirty=True) is None
    assert version.source_commit() is not None  # this checkout's own package does name one


def test_source_commit_is_dirty_for_changed_source_not_for_published_results(tmp_path):
    """A run that publishes into its own checkout (experiments/results, the shipped ensembles)
    records the commit it ran, not "+dirty"; a changed source file does mark it."""
    repo = tmp_path / "repo"
    (repo / "upq_jax" / "assets" / "ensembles").mkdir(parents=True)
    (repo / "experiments" / "results" / "t").mkdir(parents=True)
    shutil.copy(version.__file__, repo / "upq_jax" / "version.py")
    files = [repo / "experiments" / "results" / "t" / "done.json",
             repo / "upq_jax" / "assets" / "ensembles" / "t.msgpack", repo / "upq_jax" / "networks.py"]
    for f in files:
        f.write_text("a")
    git = lambda *a: subprocess.run(["git", *a], cwd=repo, check=True, capture_output=True)  # noqa: E731
    git("init", "-q")
    git("add", "-A")
    git("-c", "user.email=a@b", "-c", "user.name=a", "commit", "-q", "-m", "x")
    spec = importlib.util.spec_from_file_location("checkout_version", repo / "upq_jax" / "version.py")
    copied = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(copied)
    head = copied.source_commit()
    assert head and copied.source_commit(mark_dirty=True) == head
    files[0].unlink()  # a republished results folder
    files[1].write_text("b")  # a new ensemble
    assert copied.source_commit(mark_dirty=True) == head
    files[2].write_text("b")
    assert copied.source_commit(mark_dirty=True) == head + "+dirty"


@pytest.mark.parametrize("how", ["option", "first", "env"])
def test_debug_reraises_with_the_traceback(bare, capsys, monkeypatch, how):
    args = ["run", "--preset", "huge"]
    if how == "env":
        monkeypatch.setenv("UPQ_JAX_DEBUG", "1")
    else:
        args = ["--debug", *args] if how == "first" else [*args, "--debug"]
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        cli.main(args)
    with pytest.raises(ValueError, match="name at least one task"):  # commands without the option take it too
        cli.main(["data", "--debug"] if how != "env" else ["data"])
    monkeypatch.delenv("UPQ_JAX_DEBUG", raising=False)
    assert run(["data"], capsys)[0] == 2  # without it: the one-line error


def _actions(cls):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # tyro.extras.get_parser
        parser = tyro.extras.get_parser(cls, default=cli.RunArgs())
    return [a for a in parser._actions if a.option_strings and a.option_strings[0] != "-h"]


def test_every_run_option_has_a_description():
    actions = _actions(cli.RunArgs)
    flags = {a.option_strings[0] for a in actions}
    assert {"--task", "--log", "--debug", "--data.source", "--wandb.project", "--pretrain.n-agents",
            "--finetune.betas", "--finetune.seed"} <= flags
    for a in actions:
        text = (a.help or "").split("(default:")[0].split("(repeatable")[0].strip()
        assert len(text) >= 8, f"{a.option_strings[0]} has no description: {a.help!r}"
    for cls in (C.DataConfig, C.PretrainConfig, C.FinetuneConfig, C.WandbConfig):  # so library users see them too
        for f in dataclasses.fields(cls):
            assert any(a.option_strings[0].endswith("." + f.name.replace("_", "-")) for a in actions), f.name


@pytest.mark.slow  # compiles CQL's update to time it
def test_the_paper_preset_on_a_cpu_says_how_long_it_takes(tmp_path):
    data, pre, fine = C.preset("paper")
    tiny = dataclasses.replace(pre, n_agents=2, hidden=(8,), batch_size=8)  # 2 x 1M updates, timed fast
    st = Stages("hopper-medium", "paper", data, tiny, fine, tmp_path / "res")
    line = cli.cpu_notice(st, steps=2)
    assert line is not None and "\n" not in line
    assert "no GPU" in line and "pretraining 2 CQL agents x 1,000,000 updates takes about" in line
    assert "fine-tuning 4 runs x 200,000 updates on top" in line and "--preset quick" in line
    _, quick_pre, quick_fine = C.preset("quick")
    assert cli.cpu_notice(Stages("hopper-medium", "quick", data, quick_pre, quick_fine, tmp_path / "q")) is None
    (tmp_path / "res" / "pretrain").mkdir(parents=True)
    (tmp_path / "res" / "pretrain" / "done.json").write_text("{}")
    assert cli.cpu_notice(st) is None  # pretrained already: nothing long left to announce


def test_a_tasks_own_preset_settings_are_its_defaults_and_an_option_overrides_them(tmp_path, monkeypatch):
    from upq_jax import pipeline as P
    from upq_jax.pipeline.report import overrides

    assert C.preset("paper", "walker2d-medium-replay")[1].seed == 1  # config.TASK_SETTINGS
    assert C.preset("paper", "walker2d-medium")[1].seed == 0 and C.preset("paper")[1].seed == 0
    assert C.preset("quick", "walker2d-medium-replay")[1].seed == 0  # the paper preset's departure only
    assert C.preset("paper", "walker2d-medium-replay")[1:] != C.preset("paper")[1:]
    assert C.preset("paper", "walker2d-medium-replay")[2] == C.preset("paper")[2]
    assert C.preset("paper", "hopper-random")[1].hidden == (256, 256, 256)  # the official CQL code's size
    assert C.preset("paper", "hopper-medium")[1].hidden == (256, 256)
    assert C.preset("quick", "hopper-random")[1].hidden == (128, 128)  # the paper preset's departure only
    seen = []
    monkeypatch.setattr(P, "run_all", lambda st, **kw: seen.append(st.pretrain.seed))
    monkeypatch.setattr(P, "check_data", lambda st: None)
    monkeypatch.setattr(cli, "cpu_notice", lambda st: None)
    out = ["--out", str(tmp_path / "o")]
    for argv, seed in ((["--task", "walker2d_medium_replay-v2"], 1), (["--task=walker2d-medium-replay"], 1),
                       (["--task", "walker2d-medium-replay", "--pretrain.seed", "3"], 3),
                       (["--task", "walker2d-medium"], 0),
                       (["--task", "walker2d-medium-replay", "--preset", "quick"], 0)):
        assert cli.main(["pretrain", *argv, *out]) == 0, argv
        assert seen.pop() == seed, argv
    assert cli.main(["pretrain", "--task", "walker2d-nothing", *out]) == 2  # a bad task still fails as before
    folder = tmp_path / "published"
    folder.mkdir()
    for seed, changed in ((1, {}), (0, {"pretrain.seed": 0})):  # a folder's settings against its task's preset
        (folder / "config.json").write_text(f'{{"task": "walker2d-medium-replay", "pretrain": {{"seed": {seed}}}}}')
        assert overrides(folder, "paper") == changed
