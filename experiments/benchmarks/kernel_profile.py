"""Where the learners' device time goes: jax.profiler traces of the fine-tuning learner (R runs
vmapped) and of the 4-agent CQL epoch, summed per kernel on the device's streams.

    python3 experiments/benchmarks/kernel_profile.py OUT.json [--runs 1 16] [--updates 200] [--keep-traces DIR]
                                                [--hlo DIR]

One JSON record per program: wall seconds of the traced calls, the device's busy time (the sum
of kernel durations on its busiest stream) and the top kernels by total time, with counts.
The traces themselves (tens of MB) stay on the machine unless --keep-traces names a folder.
--hlo writes each program's optimised HLO (<program>.hlo.txt.gz), where the kernels' names
(`gemm_fusion_dot_65`, `loop_add_subtract_fusion`, ...) are defined, and annotates each top
kernel with what the HLO says of it: output shape, the ops it fuses, the JAX op it came from.
On a CPU-only machine the same runs with host events instead of kernels (a smoke test).
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import shutil
import tempfile
import time
from pathlib import Path

import jax

from upq_jax import bench


def summarize_trace(path: Path, top: int = 30) -> dict:
    """perfetto_trace.json.gz -> {process: {busy_s, events, top: [{name, total_s, count}]}} for
    the device processes (every process when the trace has no device one)."""
    with gzip.open(path) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    device_pids = {p for p, n in names.items() if "device" in n.lower()} or set(names)
    per_proc: dict = collections.defaultdict(lambda: {"by_name": collections.Counter(),
                                                      "count": collections.Counter(),
                                                      "by_thread": collections.Counter()})
    for e in events:
        if e.get("ph") != "X" or e.get("pid") not in device_pids:
            continue
        p = per_proc[names[e["pid"]]]
        dur = float(e.get("dur", 0.0)) * 1e-6
        p["by_name"][e["name"]] += dur
        p["count"][e["name"]] += 1
        p["by_thread"][e.get("tid")] += dur
    return {
        proc: {
            "busy_s": max(p["by_thread"].values(), default=0.0),
            "events": sum(p["count"].values()),
            "top": [{"name": n[:160], "total_s": round(t, 6), "count": p["count"][n]}
                    for n, t in p["by_name"].most_common(top)],
        }
        for proc, p in per_proc.items()
    }


_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?(?P<name>[\w.\-]+)\s*=\s*(?P<type>\(.*?\)|\S+)\s+"
                    r"(?P<op>[\w\-]+)\((?P<rest>.*)$")
_COMP = re.compile(r"^(?:ENTRY\s+)?%?(?P<comp>[\w.\-]+)\s*\(.*\)\s*->\s*.*\{\s*$")


def hlo_kernels(text: str) -> dict[str, dict]:
    """Fusions and custom calls of an optimised HLO module, by the name a profiler trace gives
    their kernels ('.' -> '_'): {name: {shape, op, fused_ops {opcode: count}, op_name}}."""
    comps: dict[str, collections.Counter] = {}
    found, current = {}, None
    for line in text.splitlines():
        m = _COMP.match(line)
        if m:
            current = comps.setdefault(m["comp"], collections.Counter())
            continue
        if line.startswith("}"):
            current = None
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        if current is not None and m["op"] != "parameter":
            current[m["op"]] += 1
        if m["op"] in ("fusion", "custom-call"):
            calls = re.search(r"calls=%?([\w.\-]+)", m["rest"])
            op_name = re.search(r'op_name="([^"]*)"', m["rest"])
            found[m["name"].replace(".", "_")] = {"shape": m["type"], "op": m["op"],
                                                 "calls": calls[1] if calls else None,
                                                 "op_name": op_name[1] if op_name else None}
    for k in found.values():
        k["fused_ops"] = dict(comps.get(k.pop("calls"), collections.Counter()).most_common(8))
    return found


def annotate(record: dict, text: str) -> None:
    """Add each top kernel's `hlo_kernels` entry (where the HLO names it) to a profile record."""
    kernels = hlo_kernels(text)
    for proc in record["processes"].values():
        for t in proc["top"]:
            if t["name"] in kernels:
                t["hlo"] = kernels[t["name"]]


def profile(name: str, jitted, args: tuple, calls: int, keep: Path | None, hlo: Path | None = None) -> dict:
    """Trace `calls` calls of the compiled-and-warmed ``jitted(*args)`` and summarise the trace;
    with `hlo`, also write the optimised HLO of that program there."""
    fn = lambda: jitted(*args)  # noqa: E731
    jax.block_until_ready(fn())
    jax.block_until_ready(fn())
    text = None
    if hlo is not None:
        hlo.mkdir(parents=True, exist_ok=True)
        text = jitted.lower(*args).compile().as_text()
        with gzip.open(hlo / f"{name}.hlo.txt.gz", "wt") as f:
            f.write(text)
    tmp = Path(tempfile.mkdtemp(prefix=f"trace_{name}_"))
    t0 = time.perf_counter()
    with jax.profiler.trace(str(tmp), create_perfetto_trace=True):
        for _ in range(calls):
            jax.block_until_ready(fn())
    wall = time.perf_counter() - t0
    (path,) = tmp.rglob("perfetto_trace.json.gz")
    rec = {"program": name, "calls": calls, "wall_s": wall, "processes": summarize_trace(path)}
    if text is not None:
        annotate(rec, text)
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, keep / f"{name}.perfetto_trace.json.gz")
    shutil.rmtree(tmp, ignore_errors=True)
    return rec


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", help="JSON lines file to append the records to")
    ap.add_argument("--runs", type=int, nargs="+", default=[1, 16], help="fine-tuning runs vmapped")
    ap.add_argument("--updates", type=int, default=200, help="updates per traced call (a short epoch)")
    ap.add_argument("--calls", type=int, default=2)
    ap.add_argument("--size", type=int, default=1_000_000, help="offline dataset size")
    ap.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    ap.add_argument("--keep-traces", type=Path, default=None)
    ap.add_argument("--hlo", type=Path, default=None, help="folder for each program's optimised HLO")
    a = ap.parse_args(argv)

    from upq_jax.agents import cql
    from upq_jax.data import Dataset
    from upq_jax.training import finetune as F
    from upq_jax.training import pretrain

    records = []
    loop = F.LoopConfig(env_steps=a.updates, updates=a.updates, eval_episodes=1)
    for r in a.runs:
        env, spec, offline, states, hps = bench.finetune_inputs(r, loop, hidden=tuple(a.hidden), size=a.size)
        train = F.make_epoch_fn(env, loop, "train")
        records.append(profile(f"finetune_train_{r}runs", train, (states, hps, offline, 1), a.calls,
                               a.keep_traces, a.hlo))
    data = Dataset(offline)  # the sweeps' random dataset, already on the device
    hp = cql.CQLHParams.create(env.action_dim)
    agents = pretrain.init_agents(jax.random.key(1), cql.CQLConfig(spec), 4)
    keys = jax.random.split(jax.random.key(2), 4)
    epoch = pretrain.make_epoch_fn(a.updates, 256)
    records.append(profile("cql_epoch_4agents", epoch, (agents, keys, data, hp), a.calls, a.keep_traces, a.hlo))
    with open(a.out, "a") as f:
        for rec in records:
            rec.update(updates=a.updates, **bench.device_info())
            f.write(json.dumps(rec) + "\n")
    for rec in records:
        for proc, p in rec["processes"].items():
            print(f"{rec['program']}: wall {rec['wall_s']:.3f} s for {rec['calls']} calls; {proc}: busy "
                  f"{p['busy_s']:.3f} s, {p['events']} events; top: "
                  + ", ".join(f"{t['name'][:40]} {t['total_s']:.3f}" for t in p["top"][:5]))


if __name__ == "__main__":
    main()
