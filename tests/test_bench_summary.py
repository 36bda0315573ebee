"""experiments/benchmarks/summary.py: the headline figures come from the newest GPU record of each,
at the pipeline's evaluation sites, and the committed summary.json is what the records give."""

import json

from scripts import ROOT, load_script

from upq_jax.config import FinetuneConfig, PretrainConfig

summary = load_script("experiments/benchmarks/summary.py", "bench_summary")

GPU = {"platform": "gpu", "device": "GPU-A"}
CQL_DEFAULT, FT_DEFAULT = PretrainConfig().precision, FinetuneConfig().precision  # what the figures follow


def _write(d, name, rec):
    (d / name).write_text(json.dumps(rec))


def _old_records(d):
    _write(d, "pretrain.json", {"measurements": [
        {"date": "d0", "commit": "c0", "records": [  # an older GPU measurement: superseded
            {"code": "current", "n_agents": 4, "minutes_per_1M_updates_all_agents": 12.0, **GPU}]},
        {"date": "d1", "commit": "c1", "records": [
            {"code": "baseline", "n_agents": 4, "minutes_per_1M_updates_all_agents": 11.0, **GPU},
            {"code": "current", "n_agents": 4, "minutes_per_1M_updates_all_agents": 10.0, **GPU},
            {"code": "current", "n_agents": 12, "minutes_per_1M_updates_all_agents": 25.0, **GPU}]}]})
    _write(d, "finetune.json", {"measurements": [
        {"date": "d0", "commit": "c0", "records": [  # a CPU measurement: not a headline
            {"bench": "sweep_ratio", "runs": 1, "eval_site": "collect", "epoch_s": 30.0, "platform": "cpu",
             "device": "cpu"}]},
        {"date": "d1", "commit": "c1", "records": [
            {"bench": "sweep_ratio", "runs": 1, "eval_site": "collect", "epoch_s": 1.0, **GPU},
            {"bench": "sweep_ratio", "runs": 1, "eval_site": "train", "epoch_s": 1.5, **GPU},
            {"bench": "sweep_ratio", "runs": 16, "eval_site": "collect", "epoch_s": 3.3, **GPU},
            {"bench": "sweep_ratio", "runs": 16, "eval_site": "train", "epoch_s": 3.0, **GPU}]}]})


def test_figures_from_the_older_records_use_the_pipelines_evaluation_sites(tmp_path):
    _old_records(tmp_path)
    s = summary.summarise(tmp_path)
    assert s["device"] == "GPU-A"
    assert s["cql_4x1M_min"] == 10.0 and "current code, 4 agents" in s["cql_4x1M_min_source"]
    assert s["finetune_16x200_min"] == 10.0  # 200 epochs of 3.0 s (16 runs evaluate in the training scan)
    assert s["finetune_16_over_1"] == 3.0  # over the 1-run epoch evaluated in the collection scan
    assert s["row_end_to_end_min"] is None and s["row_end_to_end_min_source"] is None


def test_a_full_size_gpu_precision_ab_and_a_paper_row_take_over(tmp_path):
    _old_records(tmp_path)
    rows = [{"stage": "cql", "precision": p, "agents": 4, "minutes_4x1M": m, "seconds_per_epoch": 0.0}
            for p, m in ((CQL_DEFAULT, 8.0), ("bfloat16", 5.0))]
    rows += [{"stage": "finetune", "precision": FT_DEFAULT, "runs": r, "seconds_per_epoch": e,
              "minutes_200_epochs": m, "eval_episodes": 5} for r, e, m in ((1, 1.0, 3.5), (16, 1.8, 6.1))]
    header = {"date": "d2", "commit": "c2", **GPU, "device": "GPU-B"}
    _write(tmp_path, "precision_ab.json", {**header, "small": True, "rows": rows})
    assert summary.summarise(tmp_path)["cql_4x1M_min"] == 10.0  # a --small run is not a headline
    _write(tmp_path, "precision_ab.json", {**header, "small": False, "rows": rows})
    _write(tmp_path, "row.json", {**header, "preset": "test", "task": "hopper-medium", "wall_s": 60.0})
    s = summary.summarise(tmp_path)
    assert (s["cql_4x1M_min"], s["finetune_16x200_min"], s["finetune_16_over_1"]) == (8.0, 6.1, 1.8)
    assert all("precision_ab.json (d2, c2)" in s[f"{k}_source"]
               for k in ("cql_4x1M_min", "finetune_16x200_min", "finetune_16_over_1"))
    assert s["row_end_to_end_min"] is None  # the test preset's row is not the paper's
    _write(tmp_path, "row.json", {**header, "preset": "paper", "task": "hopper-medium", "wall_s": 780.0})
    s = summary.summarise(tmp_path)
    assert s["row_end_to_end_min"] == 13.0 and "hopper-medium" in s["row_end_to_end_min_source"]
    assert s["device"] == "GPU-B"
    assert s["cql_4x1M_min"] == 8.0  # a row that does not say its stages' precisions times only itself
    # a row's stages at today's default precisions are the whole-stage figures; the ratio stays the A/B's
    stages = {"pretrain_s": 420.0, "finetune_s": 540.0}
    _write(tmp_path, "row.json", {**header, "preset": "paper", "task": "hopper-medium", "wall_s": 1000.0, **stages,
                                  "pretrain_precision": CQL_DEFAULT, "finetune_precision": FT_DEFAULT})
    s = summary.summarise(tmp_path)
    assert (s["cql_4x1M_min"], s["finetune_16x200_min"], s["finetune_16_over_1"]) == (7.0, 9.0, 1.8)
    assert s["cql_4x1M_min_source"].endswith("its pretraining stage")
    assert s["finetune_16x200_min_source"].endswith("its fine-tuning stage")
    other = "bfloat16-activations" if CQL_DEFAULT != "bfloat16-activations" else "default"
    _write(tmp_path, "row.json", {**header, "preset": "paper", "task": "hopper-medium", "wall_s": 1000.0, **stages,
                                  "pretrain_precision": other, "finetune_precision": FT_DEFAULT})
    s = summary.summarise(tmp_path)
    assert (s["cql_4x1M_min"], s["finetune_16x200_min"]) == (8.0, 9.0)  # not at the default: the A/B's


def test_precision_ab_measurements_give_the_newest_full_size_gpu_figures(tmp_path):
    def measurement(date, cql_min, sweep_min, **kw):
        rows = [{"stage": "cql", "precision": p, "agents": 4, "minutes_4x1M": m, "seconds_per_epoch": 0.0}
                for p, m in ((CQL_DEFAULT, cql_min), ("bfloat16", 1.0))]
        rows += [{"stage": "finetune", "precision": FT_DEFAULT, "runs": r, "seconds_per_epoch": e,
                  "minutes_200_epochs": m, "eval_episodes": 5} for r, e, m in ((1, 1.0, 3.0), (16, 2.5, sweep_min))]
        return {"date": date, "commit": "c" + date, **GPU, "small": False, "rows": rows, **kw}

    newest_cpu = measurement("d9", 50.0, 90.0, platform="cpu")
    _write(tmp_path, "precision_ab.json", {"measurements": [measurement("d4", 9.0, 9.5), measurement("d5", 8.5, 9.0),
                                                            newest_cpu]})
    s = summary.summarise(tmp_path)
    assert (s["cql_4x1M_min"], s["finetune_16x200_min"], s["finetune_16_over_1"]) == (8.5, 9.0, 2.5)
    assert "precision_ab.json (d5, cd5)" in s["finetune_16x200_min_source"]


def test_a_paper_precision_learning_record_gives_the_cql_figure_of_the_default_precision(tmp_path):
    _old_records(tmp_path)
    runs = [{"precision": p, "agents": 4, "minutes_4x1M": m} for p, m in ((CQL_DEFAULT, 11.5), ("bfloat16", 7.0))]
    head = {"date": "d3", "commit": "c3", **GPU, "task": "walker2d-medium", "runs": runs}
    for off in ({"preset": "test", "extra_args": []}, {"preset": "paper", "extra_args": ["--pretrain.epochs", "5"]},
                {"preset": "paper", "extra_args": [], "platform": "cpu"}):
        _write(tmp_path, "precision_learning.json", {**head, **off})
        assert summary.summarise(tmp_path)["cql_4x1M_min"] == 10.0  # not a whole paper-setting GPU run
    _write(tmp_path, "precision_learning.json", {**head, "preset": "paper", "extra_args": []})
    s = summary.summarise(tmp_path)
    assert s["cql_4x1M_min"] == 11.5 and "precision_learning.json (d3, c3)" in s["cql_4x1M_min_source"]
    assert s["finetune_16x200_min"] == 10.0  # the fine-tuning figures stay finetune.json's
    # fine-tuning options passed on to `pretrain` leave its run the paper's; any other does not
    finetune_only = ["--finetune.seeds", "4", "--finetune.betas", "0.1", "0", "--no-progress"]
    _write(tmp_path, "precision_learning.json", {**head, "preset": "paper", "extra_args": finetune_only})
    assert summary.summarise(tmp_path)["cql_4x1M_min"] == 11.5
    _write(tmp_path, "precision_learning.json", {**head, "preset": "paper", "extra_args": finetune_only + ["1"]})
    assert summary.summarise(tmp_path)["cql_4x1M_min"] == 10.0
    ft_runs = [{"precision": CQL_DEFAULT, "minutes_200_epochs": 6.0, "runs": []}]  # a fine-tuning comparison
    _write(tmp_path, "precision_learning.json", {**head, "preset": "paper", "extra_args": [], "stage": "finetune",
                                                 "runs": ft_runs})
    assert summary.summarise(tmp_path)["cql_4x1M_min"] == 10.0


def test_the_committed_summary_is_what_the_committed_records_give():
    d = ROOT / "experiments" / "results" / "benchmarks"
    assert json.loads((d / "summary.json").read_text()) == summary.summarise(d)


def test_the_readmes_speed_figures_are_the_committed_summarys():
    s = json.loads((ROOT / "experiments" / "results" / "benchmarks" / "summary.json").read_text())
    text = (ROOT / "README.md").read_text().split("## Speed on one GPU", 1)[1].split("\n## ", 1)[0]
    flat = " ".join(text.split())
    assert f"on an {s['device']} " in flat or f"on a {s['device']} " in flat
    assert f"1M updates {s['cql_4x1M_min']:.1f} min" in flat
    sweep, ratio = s["finetune_16x200_min"], s["finetune_16_over_1"]
    assert f"200 epochs {sweep:.1f} min, each epoch {ratio:.1f}x a one-run epoch" in flat
    if s["row_end_to_end_min"] is not None:
        assert f"{s['row_end_to_end_min']:.1f} min" in flat
