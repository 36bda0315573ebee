"""experiments/datasets.py --merge: rebuilt tasks replace their rows, the others stay, in the usual order."""

from scripts import load_script

datasets = load_script("experiments/datasets.py", "datasets_script")


def test_merge_replaces_the_rebuilt_rows_and_keeps_the_others_in_order():
    old = [{"task": "walker2d-medium", "return_mean": 1.0}, {"task": "hopper-random", "return_mean": 2.0},
           {"task": "hopper-medium", "return_mean": 3.0}]
    new = [{"task": "hopper-medium-replay", "return_mean": 4.0}, {"task": "hopper-medium", "return_mean": 5.0}]
    rows = datasets.merge(old, new)
    assert [(r["task"], r["return_mean"]) for r in rows] == [
        ("hopper-random", 2.0), ("hopper-medium", 5.0), ("walker2d-medium", 1.0), ("hopper-medium-replay", 4.0)]
    assert [r["task"] for r in rows] == [t for t in datasets.ALL if t in {r["task"] for r in rows}]
