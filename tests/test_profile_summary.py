"""experiments/gpu/profile.py's trace summary: device kernels summed per name, busiest stream."""

import gzip
import json

from scripts import load_script

profile_gpu = load_script("experiments/gpu/profile.py", "profile_gpu")


def test_summary_sums_device_kernels_per_name_and_takes_the_busiest_stream(tmp_path):
    events = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
        {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/device:GPU:0"}},
        {"ph": "X", "pid": 1, "tid": 1, "name": "python", "ts": 0, "dur": 9e6},  # host: left out
        {"ph": "X", "pid": 2, "tid": 7, "name": "gemm", "ts": 0, "dur": 300.0},
        {"ph": "X", "pid": 2, "tid": 7, "name": "gemm", "ts": 400, "dur": 200.0},
        {"ph": "X", "pid": 2, "tid": 7, "name": "fusion", "ts": 700, "dur": 100.0},
        {"ph": "X", "pid": 2, "tid": 8, "name": "memcpy", "ts": 0, "dur": 50.0},
        {"ph": "i", "pid": 2, "tid": 7, "name": "marker", "ts": 5},
    ]
    path = tmp_path / "perfetto_trace.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)
    (proc,) = profile_gpu.summarize_trace(path).items()
    name, s = proc
    assert name == "/device:GPU:0" and s["events"] == 4
    assert abs(s["busy_s"] - 600e-6) < 1e-12  # stream 7: 300 + 200 + 100 us
    assert [(t["name"], t["count"]) for t in s["top"]] == [("gemm", 2), ("fusion", 1), ("memcpy", 1)]
    assert abs(s["top"][0]["total_s"] - 500e-6) < 1e-9
