"""experiments/benchmarks/kernel_profile.py's trace summary: device kernels summed per name, busiest stream."""

import gzip
import json

from scripts import load_script

profile_gpu = load_script("experiments/benchmarks/kernel_profile.py", "profile_gpu")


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


HLO = """HloModule jit_epoch

%fused_computation.3 (param_0: f32[8,256], param_1: f32[8,256]) -> (f32[8,256], f32[8,256]) {
  %param_0 = f32[8,256]{1,0} parameter(0)
  %param_1 = f32[8,256]{1,0} parameter(1)
  %add.1 = f32[8,256]{1,0} add(%param_0, %param_1)
  %subtract.2 = f32[8,256]{1,0} subtract(%param_0, %param_1)
  %multiply.3 = f32[8,256]{1,0} multiply(%add.1, %subtract.2)
  ROOT %tuple.4 = (f32[8,256]{1,0}, f32[8,256]{1,0}) tuple(%multiply.3, %add.1)
}

ENTRY %main.9 (p0: f32[8,256], p1: f32[8,256]) -> (f32[8,256], f32[8,256]) {
  %p0 = f32[8,256]{1,0} parameter(0)
  %p1 = f32[8,256]{1,0} parameter(1)
""" + ("  ROOT %loop_add_subtract_fusion.2 = (f32[8,256]{1,0}, f32[8,256]{1,0}) fusion(%p0, %p1), kind=kLoop, "
       'calls=%fused_computation.3, metadata={op_name="jit(epoch)/adam/sub"}\n}\n')


def test_hlo_names_each_kernel_with_its_shape_fused_ops_and_origin():
    kernels = profile_gpu.hlo_kernels(HLO)
    k = kernels["loop_add_subtract_fusion_2"]  # the trace's spelling of the HLO name
    assert k["op"] == "fusion" and k["shape"].startswith("(f32[8,256]")
    assert k["fused_ops"] == {"add": 1, "subtract": 1, "multiply": 1, "tuple": 1}
    assert k["op_name"] == "jit(epoch)/adam/sub"
    record = {"processes": {"/device:GPU:0": {"top": [{"name": "loop_add_subtract_fusion_2"}, {"name": "other"}]}}}
    profile_gpu.annotate(record, HLO)
    top = record["processes"]["/device:GPU:0"]["top"]
    assert top[0]["hlo"] == k and "hlo" not in top[1]
