"""experiments/table1.py's Markdown table: the paper's values beside ours, and where each ran."""

from scripts import load_script

table1 = load_script("experiments/table1.py", "table1")


def _row(task, method, device, env_steps, ret=100.0):
    return {"task": task, "method": method, "return_mean": ret, "return_std": 5.0, "n": 2, "score": 1.0,
            "last5_mean": None, "comparable": True, "paper": None, "env_steps": env_steps, "device": device,
            "dataset_source": "generated"}


def test_markdown_names_one_device_line_when_every_task_shares_it():
    rows = [_row("walker2d-medium-replay", "CQL", "H100", 200000),
            _row("hopper-medium-replay", "Off2OnRL", "H100", 200000, ret=3000.0)]
    md = table1.to_markdown(rows, "paper")
    assert "| walker2d-medium-replay | 100.0 +- 5.0 (n=2) [3142.1] | - [4760.9] |" in md
    assert "| hopper-medium-replay | - [1698.8] | 3000.0 +- 5.0 (n=2) [3521.6] |" in md
    assert md.count("Device(s)") == 1 and "Device(s): H100; online env steps: 200000." in md
    assert "NOT comparable" not in md


def test_markdown_lists_each_task_where_devices_or_steps_differ():
    rows = [_row("walker2d-medium-replay", "CQL", "fine-tuning: H100; pretraining: H200", 200000),
            _row("hopper-medium-replay", "CQL", "pretraining: H100", 0)]
    rows[1]["comparable"] = False
    md = table1.to_markdown(rows, "paper")
    assert "- walker2d-medium-replay: fine-tuning: H100; pretraining: H200; online env steps: 200000." in md
    assert "- hopper-medium-replay: pretraining: H100; online env steps: 0." in md
    assert "NOT comparable" in md
