"""experiments/table1.py on fake results folders (the files the pipeline writes): the CSV's numbers
against numpy, the aggregate against a direct IQM, Figure 2's 12 panels, and what it would run."""

import csv
import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
from scripts import load_script

from upq_jax.envs import REF_SCORES, TASKS
from upq_jax.paper import METHODS, method_name, paper_value

table1 = load_script("experiments/table1.py", "table1")

BETAS = (0.1, 0.01, 0.001, 0.0)
N_EVALS = 14  # more than the 10 of last10_mean


def _score(task, x):
    lo, hi = REF_SCORES[task.split("-")[0]]
    return 100 * (np.asarray(x) - lo) / (hi - lo)


def _write(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def test_a_published_pretraining_at_the_presets_settings_is_taken_up(monkeypatch, tmp_path):
    from upq_jax import config as C

    root, work, ens = tmp_path / "results", tmp_path / "work", tmp_path / "ens"
    paper = json.loads(json.dumps(C.to_dict(C.preset("paper")[1])))
    fake_folder(root / "hopper-medium", "hopper-medium", np.zeros((0, 4, N_EVALS)), np.ones(4),
                config={"pretrain": paper})  # a pretraining only
    _write(root / "hopper-medium" / "pretrain" / "ensemble.json", {"file": "hopper-medium.msgpack", "sha256": "s"})
    calls = []
    monkeypatch.setattr(table1.subprocess, "call", lambda cmd, env=None: calls.append((cmd, env)) or 1)

    def run_args(extra=(), ensembles=ens):
        calls.clear()
        table1.run_missing(["hopper-medium"], root, work, ensembles, "paper", 4, BETAS, list(extra))
        (cmd, env), = calls
        return cmd, env

    cmd, env = run_args()
    assert cmd[-2:] == ["--pretrained-from", str(root / "hopper-medium")] and env[table1.ENV_VAR] == str(ens)
    assert "--pretrained-from" not in run_args(["--pretrain.epochs", "5"])[0]  # another pretraining: run it
    assert "--pretrained-from" not in run_args(ensembles=None)[0]  # no ensembles folder to take it from
    _write(root / "hopper-medium" / "config.json", {"task": "hopper-medium", "pretrain": {**paper, "epochs": 5}})
    assert run_args()[1] is None  # pretrained at other settings than the preset's
    other = "default" if paper["precision"] != "default" else "float16-activations"  # TF32 learns the same
    _write(root / "hopper-medium" / "config.json", {"task": "hopper-medium", "pretrain": {**paper, "precision": other}})
    assert run_args()[0][-4:] == ["--pretrained-from", str(root / "hopper-medium"), "--pretrain.precision", other]
    _write(root / "hopper-medium" / "config.json",
           {"task": "hopper-medium", "pretrain": {**paper, "precision": "bfloat16-activations"}})
    assert run_args()[1] is None  # a precision that learns otherwise
    _write(root / "hopper-medium" / "config.json", {"task": "hopper-medium", "pretrain": paper})
    (work / "hopper-medium" / "pretrain").mkdir(parents=True)
    _write(work / "hopper-medium" / "pretrain" / "restored.json", {"from": "there"})
    assert "--pretrained-from" in run_args()[0]  # an interrupted run from it resumes with the same options
    (work / "hopper-medium" / "pretrain" / "restored.json").unlink()
    assert "--pretrained-from" not in run_args()[0]  # the run's own pretraining is resumed instead
    shutil.rmtree(work)
    fake_folder(root / "hopper-medium", "hopper-medium", np.ones((4, 4, N_EVALS)), np.ones(4),
                config={"pretrain": paper})  # fine-tuned with every seed and beta
    _write(root / "hopper-medium" / "pretrain" / "ensemble.json", {"file": "hopper-medium.msgpack", "sha256": "s"})
    calls.clear()
    table1.run_missing(["hopper-medium"], root, work, ens, "paper", 4, BETAS, [])
    assert calls == []  # done by the current protocol: skipped
    _write(root / "hopper-medium" / "config.json", {"task": "hopper-medium", "pretrain": paper, "finetune": {}})
    cmd, _ = run_args()  # its episodes ran on across epochs: the sweep again, from its pretraining
    assert cmd[-2:] == ["--pretrained-from", str(root / "hopper-medium")]


def test_a_published_pretraining_at_its_tasks_own_preset_settings_is_taken_up(monkeypatch, tmp_path):
    from upq_jax import config as C

    task, root, ens = "walker2d-medium-replay", tmp_path / "results", tmp_path / "ens"
    own = json.loads(json.dumps(C.to_dict(C.preset("paper", task)[1])))  # pretrain.seed 1 (config.TASK_SETTINGS)
    calls = []
    monkeypatch.setattr(table1.subprocess, "call", lambda cmd, env=None: calls.append(cmd) or 1)
    taken = ["--pretrained-from", str(root / task)]
    for change, options in (({"seed": 1}, taken),  # the task's own preset seed: no option
                            ({"seed": 0}, [*taken, "--pretrain.seed", "0"]),  # another draw: the same protocol
                            ({"epochs": 5}, None)):  # another pretraining: run it
        fake_folder(root / task, task, np.zeros((0, 4, N_EVALS)), np.ones(4), config={"pretrain": {**own, **change}})
        _write(root / task / "pretrain" / "ensemble.json", {"file": f"{task}.msgpack", "sha256": "s"})
        calls.clear()
        table1.run_missing([task], root, tmp_path / "work", ens, "paper", 4, BETAS, [])
        assert (calls[0][-len(options):] == options) if options else ("--pretrained-from" not in calls[0]), change


def _q(run, epoch):
    """The fake runs' mean Q: run 3 (Off2OnRL, seed 0) runs away after epoch 9."""
    return 250.0 + run + epoch + (1e8 * (epoch - 9) if run == 3 and epoch > 9 else 0.0)


def fake_folder(folder, task, returns, agents, tidy=False, config=None, source="d4rl"):
    """A results folder as the pipeline writes it; returns [seeds, betas, evals] -> the runs' evaluations."""
    runs = [{"beta": b, "seed": s} for s in range(returns.shape[0]) for b in BETAS]
    _write(folder / "config.json", {"task": task, "preset": "paper", "finetune": {"reset_each_epoch": True},
                                    **(config or {})})
    _write(folder / "dataset.json", {"task": task, "source": source})
    _write(folder / "pretrain" / "done.json", {"fingerprint": "p", "final_eval": {"return_agents": list(agents)}})
    if returns.shape[0] == 0:
        return
    _write(folder / "finetune" / "stage.json", {"fingerprint": "f", "runs": runs})
    _write(folder / "finetune" / "done.json", {"fingerprint": "f", "runs": runs})
    per_run = returns.reshape(-1, returns.shape[2])  # [R, T], seed-major as `runs`
    steps = 1000 * np.arange(N_EVALS)
    if tidy:
        with (folder / "metrics.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, ["stage", "epoch", "task", "method", "beta", "seed", "env_steps", "return",
                                   "critic_loss", "q_mean", "u_mean"])
            w.writeheader()
            w.writerow({"stage": "pretrain", "epoch": 5, "task": task, "return": 123.0})
            for e in range(N_EVALS):
                for i, run in enumerate(runs):
                    w.writerow({"stage": "finetune", "epoch": e, "task": task, "method": "x", "beta": run["beta"],
                                "seed": run["seed"], "env_steps": steps[e], "return": per_run[i, e]})
                    w.writerow({"stage": "finetune", "epoch": e, "task": task, "beta": run["beta"],
                                "seed": run["seed"], "env_steps": steps[e], "critic_loss": 1.0,
                                "q_mean": _q(i, e), "u_mean": _q(i, e) / 100})
    else:
        lines = []
        for e in range(N_EVALS):
            lines.append({"epoch": e, "return": list(per_run[:, e]), "eval_env_steps": [int(steps[e])] * len(runs)})
            lines.append({"epoch": e, "critic_loss": [1.0] * len(runs),  # a training row without evaluation
                          "q_mean": [_q(i, e) for i in range(len(runs))],
                          "u_mean": [_q(i, e) / 100 for i in range(len(runs))]})
        (folder / "finetune" / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """hopper-medium-replay: 3 seeds (jsonl); walker2d-medium: 2 seeds (metrics.csv, the pipeline's
    nested <task>/paper layout); halfcheetah-random: pretraining alone, a changed setting, generated data
    of no recipe version; walker2d-medium-replay: 2 seeds, with CQL's older estimator."""
    root = tmp_path_factory.mktemp("results")
    rng = np.random.default_rng(0)
    data = {"hopper-medium-replay": (rng.uniform(500, 3500, (3, 4, N_EVALS)), rng.uniform(500, 1500, 4)),
            "walker2d-medium": (rng.uniform(1000, 5000, (2, 4, N_EVALS)), rng.uniform(2000, 3500, 4)),
            "halfcheetah-random": (np.zeros((0, 4, N_EVALS)), rng.uniform(1000, 3000, 4))}
    fake_folder(root / "hopper-medium-replay", "hopper-medium-replay", *data["hopper-medium-replay"])
    fake_folder(root / "walker2d-medium" / "paper", "walker2d-medium", *data["walker2d-medium"], tidy=True)
    fake_folder(root / "halfcheetah-random", "halfcheetah-random", *data["halfcheetah-random"],
                config={"pretrain": {"epochs": 3}}, source="generated")
    data["walker2d-medium-replay"] = (rng.uniform(1000, 4000, (2, 4, N_EVALS)), rng.uniform(500, 1500, 4))
    fake_folder(root / "walker2d-medium-replay", "walker2d-medium-replay", *data["walker2d-medium-replay"],
                config={"pretrain": {"next_actions_at": "next_obs"}})
    out = root / "out"
    res = table1.write_outputs(root, out, "paper", reps=200, seed=0)
    with (out / "table1.csv").open() as f:
        rows = list(csv.DictReader(f))
    return {"root": root, "out": out, "data": data, "res": res, "csv": rows}


def test_csv_numbers_are_numpy_over_seeds(results):
    rows = results["csv"]
    assert tuple(rows[0]) == table1.COLUMNS
    assert len(rows) == len(TASKS) * len(METHODS)
    by = {(r["task"], r["method"]): r for r in rows}
    for task, (ret, agents) in results["data"].items():
        for j, beta in enumerate(BETAS if len(ret) else ()):
            r = by[(task, method_name(beta))]
            final = ret[:, j, -1]
            assert int(r["seeds"]) == len(ret)
            assert float(r["return_mean"]) == pytest.approx(final.mean(), abs=0.006)
            assert float(r["return_std"]) == pytest.approx(final.std(ddof=1), abs=0.006)
            assert float(r["last10_mean"]) == pytest.approx(ret[:, j, -10:].mean(), abs=0.006)
            assert float(r["score"]) == pytest.approx(_score(task, final.mean()), abs=0.006)
            assert int(r["env_steps"]) == 1000 * (N_EVALS - 1)
            q = max(_q(seed * len(BETAS) + j, e) for seed in range(len(ret)) for e in range(N_EVALS))
            assert float(r["largest_q"]) == pytest.approx(q) and float(r["largest_u"]) == pytest.approx(q / 100)
            assert float(r["paper"]) == paper_value(task, r["method"])
            current = task != "walker2d-medium-replay"
            assert r["dataset_source"] == "d4rl" and r["comparable"] == str(current)
            assert r["protocol"] == "current" if current else r["protocol"].startswith("superseded: CQL's next")
        cql = by[(task, "CQL")]
        assert int(cql["seeds"]) == 4 and cql["last10_mean"] == "" and int(cql["env_steps"]) == 0
        assert cql["largest_q"] == cql["largest_u"] == ""
        assert float(cql["return_mean"]) == pytest.approx(agents.mean(), abs=0.006)
        assert float(cql["return_std"]) == pytest.approx(agents.std(ddof=1), abs=0.006)
    assert by[("halfcheetah-random", "CQL")]["comparable"] == "False"  # a changed setting, generated data
    assert by[("halfcheetah-random", "CQL")]["dataset_source"] == "generated"
    assert by[("halfcheetah-random", "CQL")]["protocol"].startswith("superseded: data generated by an older recipe")
    assert by[("halfcheetah-random", "Off2OnRL")]["seeds"] == "0"
    missing = by[("walker2d-random", "UPQ b=0.01")]
    assert missing["seeds"] == "0" and missing["return_mean"] == "" and float(missing["paper"]) == 3190.8


def test_markdown_marks_missing_cells_and_reports_the_aggregate(results):
    md = (results["out"] / "table1.md").read_text()
    assert "| walker2d-random | - [372.2] | - [2706.1] | - [2224.1] | - [3190.8] | - [2759.2] |" in md
    assert "(n=3)" in md and "(n=2)" in md
    off2on = next(x for x in md.splitlines() if x.startswith("| hopper-medium-replay | Off2OnRL | 3 |"))
    assert "| 13000 | 4e+08 | 4e+06 | d4rl |" in off2on  # its seed 0's critics run away (_q)
    b01 = next(x for x in md.splitlines() if x.startswith("| hopper-medium-replay | UPQ b=0.1 | 3 |"))
    assert f"| 13000 | {_q(8, N_EVALS - 1):.1f} | {_q(8, N_EVALS - 1) / 100:.1f} | d4rl |" in b01
    assert ("Tasks with results: 4 of 12 (1 pretrained, not yet fine-tuned: halfcheetah-random); made by the "
            "current protocol: 2 (walker2d-medium, hopper-medium-replay); comparable to the paper: 2 "
            "(walker2d-medium, hopper-medium-replay).") in md
    assert "(superseded): made on a dataset of an older recipe" in md  # two tasks are
    assert "| walker2d-medium-replay (superseded) | " in md and "| walker2d-medium | " in md
    assert ("Over the 2 of 12 tasks that have every method, made by the current protocol (walker2d-medium, "
            "hopper-medium-replay), 2 of them comparable") in md
    assert "computed by rliable. Left out as superseded: halfcheetah-random, walker2d-medium-replay." in md


def test_aggregate_iqm_and_mean_match_numpy_on_the_same_scores(results):
    agg = json.loads((results["out"] / "aggregate.json").read_text())
    assert agg == results["res"]["aggregate"] and agg["n_tasks"] == 2
    assert agg.pop("comparable_tasks") == ["walker2d-medium", "hopper-medium-replay"]
    assert agg.pop("superseded_tasks") == ["halfcheetah-random", "walker2d-medium-replay"]
    assert set(agg["tasks"]) == {"hopper-medium-replay", "walker2d-medium"}
    for m in METHODS:
        if m == "CQL":
            runs = [_score(t, results["data"][t][1]) for t in agg["tasks"]]
        else:
            j = [method_name(b) for b in BETAS].index(m)
            runs = [_score(t, results["data"][t][0][:2, j, -1]) for t in agg["tasks"]]  # 2: the fewest seeds
        x = np.sort(np.concatenate(runs))
        cut = len(x) // 4
        got = agg["methods"][m]
        assert got["runs"] == len(runs[0])
        assert got["iqm"] == pytest.approx(x[cut:len(x) - cut].mean(), rel=1e-9)
        assert got["mean"] == pytest.approx(x.mean(), rel=1e-9)
        assert got["iqm_ci"][0] <= got["iqm_ci"][1] and got["mean_ci"][0] <= got["mean"] <= got["mean_ci"][1]
    assert set(agg["probability_of_improvement"]) == {"UPQ b=0.1", "UPQ b=0.01", "UPQ b=0.001"}
    for v in agg["probability_of_improvement"].values():
        assert 0 <= v["ci"][0] <= v["ci"][1] <= 1 and 0 <= v["p"] <= 1
    scores = table1.collect(results["root"], "paper")[2]
    assert "walker2d-medium-replay" in scores  # it has every method, but is superseded: left out
    current = {t: v for t, v in scores.items() if t in ("walker2d-medium", "hopper-medium-replay")}
    assert table1.aggregate(current, reps=200, seed=0) == agg  # deterministic


def test_figure2_has_twelve_panels(results):
    fig = results["res"]["figure"]
    label = {t: f"{t} (superseded)" for t in ("walker2d-medium-replay", "halfcheetah-random")}
    assert [ax.get_title() for ax in fig.axes] == [label.get(t, t) for t in TASKS]
    empty = [ax.get_title() for ax in fig.axes if any(t.get_text() == "not run yet" for t in ax.texts)]
    assert sorted(empty) == sorted(set(TASKS) - {"hopper-medium-replay", "walker2d-medium", "walker2d-medium-replay",
                                                 "halfcheetah-random"})
    # a pretraining alone shows its CQL cell: mean +- sample std over the agents, the paper's beside it
    (note,) = [t.get_text() for ax in fig.axes if ax.get_title() == label["halfcheetah-random"] for t in ax.texts]
    agents = results["data"]["halfcheetah-random"][1]
    assert note == (f"CQL pretrained: {agents.mean():.0f} +- {agents.std(ddof=1):.0f} (n=4)\n"
                    f"[paper {paper_value('halfcheetah-random', 'CQL'):.0f}]\nfine-tuning not run yet")
    assert (results["out"] / "figure2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tidy_csv_and_jsonl_read_the_same(results, tmp_path):
    ret = results["data"]["hopper-medium-replay"][0]
    fake_folder(tmp_path / "a", "hopper-medium-replay", ret, [1.0], tidy=True)
    assert table1.read_evaluations(tmp_path / "a") == table1.read_evaluations(results["root"] / "hopper-medium-replay")


def test_runs_only_what_is_unfinished_and_publishes_it(results, monkeypatch, tmp_path):
    root, work = tmp_path / "results", tmp_path / "work"
    shutil.copytree(results["root"], root)
    ret, agents = np.full((3, 4, N_EVALS), 1234.0), np.ones(4)
    calls = []

    def call(cmd, env=None):  # stands for the pipeline: a finished folder where --out says
        calls.append(cmd)
        out = cmd[cmd.index("--out") + 1]
        fake_folder(Path(out), cmd[cmd.index("--task") + 1], ret, agents)
        return 0

    monkeypatch.setattr(table1.subprocess, "call", call)
    failed = table1.run_missing(["hopper-medium-replay", "walker2d-medium", "hopper-medium"], root, work, None,
                                "paper", 3, BETAS, ["--no-progress"])
    assert failed == []  # hopper-medium-replay has 3 seeds; walker2d-medium 2 of the 3 asked; hopper-medium none
    assert [c[c.index("--task") + 1] for c in calls] == ["walker2d-medium", "hopper-medium"]
    assert calls[0][1:] == ["-m", "upq_jax", "run", "--task", "walker2d-medium", "--preset", "paper",
                            "--finetune.seeds", "3", "--finetune.betas", "0.1", "0.01", "0.001", "0.0",
                            "--out", str(work / "walker2d-medium"), "--no-progress"]
    assert calls[1][calls[1].index("--out") + 1] == str(work / "hopper-medium")
    for task in ("walker2d-medium", "hopper-medium"):  # published: the tabulated folder is the new run's
        assert (root / task / "finetune" / "metrics.jsonl.gz").exists()
        assert {e["return"] for e in table1.read_evaluations(table1.task_folder(root, task, "paper"))} == {1234.0}
    calls.clear()
    assert table1.run_missing(["hopper-medium"], root, work, None, "paper", 3, BETAS, []) == [] and calls == []
    shutil.rmtree(root / "hopper-medium")  # run already, not published: published again without a run
    assert table1.run_missing(["hopper-medium"], root, work, None, "paper", 3, BETAS, []) == [] and calls == []
    assert (root / "hopper-medium" / "finetune" / "done.json").exists()
    monkeypatch.setattr(table1.subprocess, "call", lambda cmd, env=None: 1)
    assert table1.run_missing(["walker2d-random"], root, work, None, "paper", 3, BETAS, []) == ["walker2d-random"]
    assert not (root / "walker2d-random").exists()
    shutil.rmtree(root / "hopper-medium")  # finished, but nothing to ship to an ensembles folder: reported
    assert table1.run_missing(["hopper-medium"], root, work, tmp_path / "ens", "paper", 3, BETAS, []) == [
        "hopper-medium"]
    assert not (root / "hopper-medium").exists()


def test_jobs_run_tasks_at_once_each_with_its_memory_share_and_log(results, monkeypatch, tmp_path):
    root, work = tmp_path / "results", tmp_path / "work"
    ret, agents = np.full((3, 4, N_EVALS), 1234.0), np.ones(4)
    both_running = threading.Barrier(2, timeout=20)  # broken (the test fails) unless two runs overlap
    calls = []

    def call(cmd, env=None, stdout=None, stderr=None):
        calls.append((cmd[cmd.index("--task") + 1], env["XLA_PYTHON_CLIENT_MEM_FRACTION"]))
        both_running.wait()
        stdout.write("the run's output\n")
        fake_folder(Path(cmd[cmd.index("--out") + 1]), cmd[cmd.index("--task") + 1], ret, agents)
        return 0 if "hopper" in cmd[cmd.index("--task") + 1] else 1

    monkeypatch.setattr(table1.subprocess, "call", call)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    failed = table1.run_missing(["walker2d-medium", "hopper-medium"], root, work, None, "paper", 3, BETAS, [],
                                jobs=2)
    assert failed == ["walker2d-medium"] and sorted(calls) == [("hopper-medium", "0.450"), ("walker2d-medium", "0.450")]
    assert (root / "hopper-medium" / "finetune" / "done.json").exists() and not (root / "walker2d-medium").exists()
    assert (work / "hopper-medium.log").read_text() == "the run's output\n"
    with pytest.raises(SystemExit) as e:
        table1.main(["--jobs", "0", "--collect-only"])
    assert e.value.code == 2


def test_reads_the_pipelines_own_metrics_csv_as_its_jsonl(results, tmp_path):
    tracking = pytest.importorskip("upq_jax.tracking")
    shutil.copytree(results["root"] / "hopper-medium-replay", tmp_path / "f")
    jsonl = table1.read_evaluations(tmp_path / "f")
    tracking.write_tidy(tmp_path / "f")
    assert (tmp_path / "f" / "metrics.csv").exists() and table1.read_evaluations(tmp_path / "f") == jsonl


def test_a_folder_is_superseded_by_an_older_dataset_recipe_or_cql_estimator():
    from upq_jax.data.generate.cache import RECIPE
    from upq_jax.pipeline.report import superseded

    new = {"source": "generated", "metadata": {"recipe": RECIPE}}
    assert superseded({"pretrain": {"next_actions_at": "obs"}}, new) == []
    assert superseded({}, {"source": "d4rl"}) == []  # D4RL's own data has no recipe
    assert superseded({}, {"source": "generated", "metadata": {"recipe": RECIPE - 1}}) == [
        f"data generated by an older recipe ({RECIPE - 1}; now {RECIPE})"]
    assert superseded({"pretrain": {"next_actions_at": "next_obs"}}, new) == [
        "CQL's next actions scored at next_obs (now obs)"]


def test_fine_tuning_whose_episodes_ran_on_across_epochs_is_superseded_where_that_differs(tmp_path):
    from upq_jax.pipeline.report import finetune_superseded

    why = ["fine-tuning's episodes ran on across epochs (now each epoch starts fresh ones, as Off2OnRL's)"]
    assert finetune_superseded({"task": "hopper-medium", "finetune": {"reset_each_epoch": True}}) == []
    assert finetune_superseded({"task": "hopper-medium", "finetune": {}}) == why  # made before the field
    assert finetune_superseded({"task": "walker2d-random", "finetune": {"reset_each_epoch": False}}) == why
    # halfcheetah never terminates: 1000-step epochs start fresh episodes either way, 500-step ones do not
    assert finetune_superseded({"task": "halfcheetah-medium", "finetune": {}}) == []
    assert finetune_superseded({"task": "halfcheetah-medium", "finetune": {"env_steps_per_epoch": 500}}) == why
    rng = np.random.default_rng(1)
    fake_folder(tmp_path / "hopper-medium", "hopper-medium", rng.uniform(500, 3500, (2, 4, N_EVALS)),
                rng.uniform(500, 1500, 4), config={"finetune": {}})
    fake_folder(tmp_path / "hopper-medium-replay", "hopper-medium-replay", np.zeros((0, 4, N_EVALS)),
                rng.uniform(500, 1500, 4), config={"finetune": {}})  # its pretraining alone
    rows, _, _ = table1.collect(tmp_path, "paper")
    by = {(r["task"], r["method"]): r["protocol"] for r in rows}
    assert by[("hopper-medium", "CQL")] == "current" and by[("hopper-medium-replay", "Off2OnRL")] == "current"
    assert all(by[("hopper-medium", method_name(b))] == "superseded: " + why[0] for b in BETAS)
    md = table1.to_markdown(rows, {"tasks": [], "superseded_tasks": ["hopper-medium"]})
    assert "| hopper-medium (superseded) |" in md and "| hopper-medium-replay |" in md
    assert "own settings for one task (`upq_jax.config.TASK_SETTINGS`" in md
    assert "walker2d-medium-replay: pretrain.seed=1" in md
    assert "TASK_SETTINGS" not in table1.to_markdown(rows, {"tasks": [], "superseded_tasks": []}, "quick")
    assert "(superseded): made on" in md
    fake_folder(tmp_path / "alone" / "hopper-medium-replay", "hopper-medium-replay", np.zeros((0, 4, N_EVALS)),
                rng.uniform(500, 1500, 4), config={"finetune": {}})
    md = table1.to_markdown(table1.collect(tmp_path / "alone", "paper")[0], {"tasks": [], "superseded_tasks": []})
    assert "Tasks with results: 1 of 12 (1 pretrained, not yet fine-tuned: hopper-medium-replay);" in md
    assert "(superseded)" not in md  # no task is, so no note on what it means


def test_without_rliable_it_stops_before_running_anything(monkeypatch, tmp_path, capsys):
    def missing():
        raise ImportError("No module named 'rliable' (install the stats extra: pip install -e \".[stats]\")")

    ran = []
    monkeypatch.setattr(table1, "_rliable", missing)
    monkeypatch.setattr(table1, "run_missing", lambda *a, **k: ran.append(a) or [])
    with pytest.raises(SystemExit) as e:
        table1.main(["--tasks", "hopper-medium", "--results", str(tmp_path / "r"), "--work", str(tmp_path / "w"),
                     "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and not ran and not (tmp_path / "o").exists()
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "the aggregate needs rliable" in err and "pip install" in err and "--run-only" in err


def test_run_only_runs_and_publishes_without_rliable_and_tabulates_nothing(monkeypatch, tmp_path, capsys):
    def missing():
        raise ImportError("No module named 'rliable'")

    ran = []
    monkeypatch.setattr(table1, "_rliable", missing)
    monkeypatch.setattr(table1, "run_missing", lambda *a, **k: ran.append(a[0]) or a[0][1:])
    monkeypatch.setattr(table1, "write_outputs", lambda *a, **k: pytest.fail("--run-only tabulated"))
    argv = ["--tasks", "hopper-medium", "walker2d-medium", "--results", str(tmp_path / "r"),
            "--work", str(tmp_path / "w"), "--out", str(tmp_path / "o")]
    assert table1.main(["--run-only", *argv]) == 2  # walker2d-medium failed (above)
    assert ran == [["hopper-medium", "walker2d-medium"]]
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == {
        "ran": ["hopper-medium", "walker2d-medium"], "failed": ["walker2d-medium"]}
    with pytest.raises(SystemExit) as e:
        table1.main(["--run-only", "--collect-only", *argv])
    assert e.value.code == 2 and len(ran) == 1
    assert "exclude each other" in capsys.readouterr().err.strip().splitlines()[-1]


def test_last_evals_mean_averages_each_runs_own_last_ten():
    """The "last 10" of summaries and Table 1: per run, then over runs, runs of unequal length."""
    from upq_jax.pipeline.report import LAST_EVALS, last_evals_mean

    rng = np.random.default_rng(0)
    runs = [rng.normal(size=n) for n in (14, 12, 6)]  # the last has fewer than LAST_EVALS
    want = (runs[0][-10:].mean() + runs[1][-10:].mean() + runs[2].mean()) / 3
    assert LAST_EVALS == 10 and last_evals_mean(runs) == pytest.approx(want, rel=1e-12)
    assert last_evals_mean(np.stack([runs[0], runs[0] + 1.0])) == pytest.approx(runs[0][-10:].mean() + 0.5)
