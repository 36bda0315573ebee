"""experiments/benchmarks/precision_learning.py: the seed-spread test of two precisions' runs (plain and
stratified by beta), against numpy written out, and the whole script on two tiny pretraining runs and
two tiny fine-tuning sweeps from one published pretraining."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scripts import ROOT, load_script

pl = load_script("experiments/benchmarks/precision_learning.py", "precision_learning")


def test_within_spread_is_the_welch_two_standard_error_test():
    a, b = [10.0, 12.0, 11.0, 13.0], [11.5, 12.5, 14.0, 13.0]
    t = pl.within_spread(a, b)
    se = np.sqrt(np.var(a, ddof=1) / 4 + np.var(b, ddof=1) / 4)
    assert t["diff"] == pytest.approx(np.mean(b) - np.mean(a)) and t["se"] == pytest.approx(se)
    assert t["within"] == (abs(np.mean(b) - np.mean(a)) <= 2 * se)
    assert t["within"]
    assert not pl.within_spread(a, [x + 10 for x in b])["within"]  # far outside the seeds' spread


def test_the_stratified_test_averages_each_betas_difference_against_their_pooled_error():
    a = [10.0, 100.0, 12.0, 104.0, 11.0, 102.0, 13.0, 98.0]  # betas 0.1, 0 alternating, seed-major
    b = [11.0, 101.0, 14.0, 108.0, 12.5, 103.0, 13.5, 99.0]
    strata = [0.1, 0.0] * 4
    t = pl.within_spread(a, b, strata)
    x, y, g = np.array(a), np.array(b), np.array(strata)
    diffs = [y[g == v].mean() - x[g == v].mean() for v in (0.0, 0.1)]
    var = sum(x[g == v].var(ddof=1) / 4 + y[g == v].var(ddof=1) / 4 for v in (0.0, 0.1))
    assert t["diff"] == pytest.approx(np.mean(diffs)) and t["se"] == pytest.approx(np.sqrt(var) / 2)
    assert t["within"] == (abs(np.mean(diffs)) <= 2 * np.sqrt(var) / 2)
    # pooled over betas, the spread between them hides the difference; stratified, it does not
    shifted = [v + 3.0 for v in a]
    assert pl.within_spread(a, shifted)["within"] and not pl.within_spread(a, shifted, strata)["within"]


def _run(precision, wall, returns, q_shift):
    epochs = [10, 20, 30]
    return {"precision": precision, "wall_s": wall, "return_agents": returns,
            "curves": {"epoch": epochs, **{k: [[e + q_shift + s for s in (0.0, 1.0, 2.0, 3.0)] for e in epochs]
                                            for k in pl.CURVES}}}


def test_compare_reports_the_speedup_and_which_epochs_part():
    base = _run("default", 600.0, [100.0, 110.0, 105.0, 95.0], 0.0)
    same = pl.compare(base, _run("bfloat16", 400.0, [101.0, 108.0, 104.0, 99.0], 0.1), "pretrain")
    assert same["speedup"] == pytest.approx(1.5) and same["final_return"]["within"]
    assert all(same[k]["epochs_compared"] == 3 and same[k]["within_fraction"] == 1.0 for k in pl.CURVES)
    apart = pl.compare(base, _run("bfloat16", 400.0, [10.0, 12.0, 11.0, 9.0], 50.0), "pretrain")
    assert not apart["final_return"]["within"]
    assert all(apart[k]["within_fraction"] == 0.0 and apart[k]["last"]["diff"] == 50.0 for k in pl.CURVES)


@pytest.mark.slow
def test_the_script_runs_both_precisions_and_records_them(tmp_path):
    out = tmp_path / "pl.json"
    cmd = [sys.executable, str(ROOT / "experiments/benchmarks/precision_learning.py"), str(out),
           "--task", "hopper-medium", "--work", str(tmp_path / "work"), "--preset", "test", "--every", "1"]
    subprocess.run(cmd, check=True, cwd=tmp_path)
    rec = json.loads(out.read_text())
    assert [r["precision"] for r in rec["runs"]] == ["default", "bfloat16"]
    assert all(len(r["return_agents"]) == r["agents"] and r["wall_s"] > 0 for r in rec["runs"])
    (c,) = rec["comparisons"]
    assert c["baseline"] == "default" and c["precision"] == "bfloat16"
    assert all(c[k]["epochs_compared"] == len(rec["runs"][0]["curves"]["epoch"]) for k in pl.CURVES)
    # a second call reuses the finished folders (the pipeline skips their stage) and writes the same runs
    subprocess.run(cmd, check=True, cwd=tmp_path)
    again = json.loads(out.read_text())
    assert [r["wall_s"] for r in again["runs"]] == [r["wall_s"] for r in rec["runs"]]


@pytest.mark.slow  # a tiny run, published, then fine-tuned from it at two precisions
def test_the_script_compares_fine_tuning_sweeps_from_one_published_pretraining(tmp_path):
    from cli_runs import published_run

    run_options = published_run(tmp_path, "--finetune.seeds", "2")
    base = ["--data.dataset", run_options[run_options.index("--data.dataset") + 1], "--finetune.seeds", "2"]
    out = tmp_path / "ft.json"
    cmd = [sys.executable, str(ROOT / "experiments/benchmarks/precision_learning.py"), str(out), "--stage",
           "finetune", "--pretrained-from", str(tmp_path / "pub"), "--task", "hopper-medium", "--work",
           str(tmp_path / "work"), "--preset", "test", "--precisions", "default", "float16-activations",
           "--every", "1", "--", *base]
    subprocess.run(cmd, check=True, cwd=tmp_path, env={**os.environ, "UPQ_JAX_ENSEMBLE_DIR": str(tmp_path / "ens")})
    rec = json.loads(out.read_text())
    assert rec["stage"] == "finetune" and rec["pretrained_from"] == str(tmp_path / "pub")
    assert [r["precision"] for r in rec["runs"]] == ["default", "float16-activations"]
    for r in rec["runs"]:  # 2 betas x 2 seeds, each run's final return beside its beta
        assert len(r["return_runs"]) == len(r["strata"]) == 4 and sorted(set(r["strata"])) == [0.0, 0.01]
        assert r["curves"]["epoch"] == [1, 2] and all(len(v) == 4 for v in r["curves"]["return"])
    (c,) = rec["comparisons"]
    assert c["precision"] == "float16-activations" and np.isfinite(c["final_return"]["se"])
    assert all(c[k]["epochs_compared"] == 2 for k in pl.FINETUNE_CURVES)
    # the default run as the baseline folder: not rerun, the other precision's run the same as before
    w, cut, base = cmd.index("--work"), cmd.index("--"), str(tmp_path / "work" / "default")
    subprocess.run([*cmd[:w + 1], str(tmp_path / "work2"), *cmd[w + 2:cut], "--baseline-from", base, *cmd[cut:]],
                   check=True, cwd=tmp_path, env={**os.environ, "UPQ_JAX_ENSEMBLE_DIR": str(tmp_path / "ens")})
    again = json.loads(out.read_text())
    assert not (tmp_path / "work2" / "default").exists() and again["baseline_from"] == base
    assert again["runs"][0]["reused_from"] == base and again["runs"][0]["devices"]
    assert again["runs"][0]["return_runs"] == rec["runs"][0]["return_runs"]
    assert again["runs"][1]["return_runs"] == rec["runs"][1]["return_runs"]  # deterministic on one machine
    (c2,) = again["comparisons"]
    assert c2["speedup"] is None and c2["final_return"] == c["final_return"]


def _finished_folder(path, stage, argv, **changes):
    """A results folder as the pipeline leaves it, its config.json the settings `argv` runs with
    (`changes`: "section.field" -> value written instead), its stage finished."""
    from upq_jax import config as C
    from upq_jax.cli import parse_run_args

    args = parse_run_args(stage, argv)
    cfg = {"task": args.task, "preset": args.preset,
           **{sec: json.loads(json.dumps(C.to_dict(getattr(args, sec)))) for sec in ("data", "pretrain", "finetune")}}
    for key, value in changes.items():
        sec, field = key.split(".")
        cfg[sec][field] = value
    (path / stage).mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(cfg))
    (path / stage / "done.json").write_text("{}")
    return path


def test_a_baseline_folder_must_be_the_baseline_precisions_run_with_the_other_runs_settings(tmp_path):
    from pathlib import Path

    opts = ["--finetune.seeds", "4"]
    others = [pl.run_command("finetune", "hopper-medium", "paper", "float16-activations", Path("w"), opts, None)]
    argv = ["--task", "hopper-medium", "--preset", "paper", *opts]
    same = _finished_folder(tmp_path / "same", "finetune", argv, **{"finetune.precision": "default"})
    assert pl.baseline_problem(same, "finetune", "hopper-medium", "default", others) is None
    # a field added after the folder was written counts as its as-before value (normalize_obs off)
    cfg = json.loads((same / "config.json").read_text())
    del cfg["pretrain"]["normalize_obs"]
    (same / "config.json").write_text(json.dumps(cfg))
    assert pl.baseline_problem(same, "finetune", "hopper-medium", "default", others) is None
    for name, changes, named in (
            ("seeds", {"finetune.seeds": 2}, "finetune settings differ from the runs' in seeds (2 there, 4 here)"),
            ("hidden", {"pretrain.hidden": [64, 64]}, "pretrain settings differ from the runs' in hidden"),
            ("data", {"data.seed": 3}, "data settings differ from the runs' in seed (3 there, 0 here)"),
            ("prec", {}, "its finetune ran at precision 'default', not the baseline's 'bfloat16'")):
        folder = _finished_folder(tmp_path / name, "finetune", argv, **{"finetune.precision": "default", **changes})
        baseline = "bfloat16" if name == "prec" else "default"
        assert named in pl.baseline_problem(folder, "finetune", "hopper-medium", baseline, others)
    problem = pl.baseline_problem(same, "finetune", "walker2d-medium", "default", others)
    assert "a hopper-medium folder, not walker2d-medium" in problem
    # episodes that ran on across epochs: another protocol on hopper, the same episodes on halfcheetah
    cheetah = [pl.run_command("finetune", "halfcheetah-medium", "paper", "float16-activations", Path("w"), opts, None)]
    for task, runs, differs in (("hopper-medium", others, True), ("halfcheetah-medium", cheetah, False)):
        carried = {"finetune.precision": "default", "finetune.reset_each_epoch": False}
        folder = _finished_folder(tmp_path / f"carried-{task}", "finetune",
                                  ["--task", task, "--preset", "paper", *opts], **carried)
        problem = pl.baseline_problem(folder, "finetune", task, "default", runs)
        assert (problem is not None and "reset_each_epoch (False there, True here)" in problem) == differs, problem
    problem = pl.baseline_problem(same, "pretrain", "hopper-medium", "default", others)
    assert "no finished pretrain stage there" in problem


def test_a_run_on_other_data_than_the_baseline_is_named(tmp_path):
    def folder(name, **data):
        (tmp_path / name / "finetune").mkdir(parents=True)
        (tmp_path / name / "finetune" / "stage.json").write_text(json.dumps({"data": {"path": f"/{name}", **data}}))
        return tmp_path / name

    base = folder("base", source="generated", n=1000, return_mean=12.5)
    assert pl.data_problem(base, folder("same", source="generated", n=1000, return_mean=12.5), "finetune") is None
    assert "return_mean 12.25 against 12.5" in pl.data_problem(base, folder("other", source="generated", n=1000,
                                                                             return_mean=12.25), "finetune")


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    for bad, named in ((["--precisions", "default"], "--values default: give two or more distinct precision"),
                       (["--stage", "finetune"], "--pretrained-from DIR goes with --stage finetune"),
                       (["--pretrained-from", str(tmp_path)], "--pretrained-from DIR goes with --stage finetune"),
                       (["--precisions", "default", "fp8"], "--values default fp8"),
                       (["--precisions", "bfloat16", "bfloat16"], "--values bfloat16 bfloat16"),
                       (["--setting", "density_init", "--values", "torch", "rlkit"],
                        "--setting density_init is a finetune setting, not --stage pretrain's"),
                       (["--setting", "net_init", "--values", "torch", "xavier"],
                        "--values torch xavier: give two or more distinct net_init values of torch, rlkit"),
                       (["--every", "0"], "--every 0: must be at least 1")):
        with pytest.raises(SystemExit) as e:
            pl.main([str(tmp_path / "x.json"), *bad])
        assert e.value.code == 2 and named in capsys.readouterr().err.strip().splitlines()[-1]
    assert not (tmp_path / "x.json").exists()


def test_another_setting_is_compared_as_the_precision_is(tmp_path):
    """--setting density_init: the runs get --finetune.density-init; a published folder made
    before the field existed is the torch baseline (its as-before value), one at rlkit is not;
    the summaries carry the setting's value."""
    from pathlib import Path

    opts = ["--finetune.seeds", "4"]
    cmd = pl.run_command("finetune", "hopper-medium", "paper", "rlkit", Path("w"), opts, None, "density_init")
    assert cmd[cmd.index("--finetune.density-init") + 1] == "rlkit" and "--finetune.precision" not in cmd
    argv = ["--task", "hopper-medium", "--preset", "paper", *opts]
    before = _finished_folder(tmp_path / "before", "finetune", argv)
    cfg = json.loads((before / "config.json").read_text())
    del cfg["finetune"]["density_init"]
    (before / "config.json").write_text(json.dumps(cfg))
    assert pl.baseline_problem(before, "finetune", "hopper-medium", "torch", [cmd], "density_init") is None
    assert pl.value_of(cfg["finetune"], "density_init") == "torch"
    at_rlkit = _finished_folder(tmp_path / "rlkit", "finetune", argv, **{"finetune.density_init": "rlkit"})
    problem = pl.baseline_problem(at_rlkit, "finetune", "hopper-medium", "torch", [cmd], "density_init")
    assert "its finetune ran at density_init 'rlkit', not the baseline's 'torch'" in problem
    # the other runs' settings but the compared one: a precision that differs is named
    other = _finished_folder(tmp_path / "prec", "finetune", argv, **{"finetune.precision": "float32"})
    problem = pl.baseline_problem(other, "finetune", "hopper-medium", "torch", [cmd], "density_init")
    assert "finetune settings differ from the runs' in precision ('float32' there, 'default' here)" in problem
