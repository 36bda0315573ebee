#!/usr/bin/env bash
# Same-host A/B of the CQL epoch (4 agents, 1000 updates, unroll 4): this checkout, then an
# older `upq_jax/` in BASELINE_CHECKOUT (e.g. `git archive <rev> upq_jax | tar -x -C .base`).
#   source experiments/gpu/setup.sh; bash experiments/gpu/cql_ab.sh OUT.jsonl BASELINE_CHECKOUT
out=${1:?out jsonl}; base=${2:?baseline checkout}
py='import json; from upq_jax import bench; [print(json.dumps(r)) for r in bench.bench_pretrain(n_agents=(4,), unrolls=(4,))]'
python3 -c "$py" | sed 's/^{/{"code": "current", /' >> "$out"
# `python -c` imports from the working directory first, so run the baseline from inside it
( cd "$base" && PYTHONPATH=/tmp/site python3 -c "$py" | sed 's/^{/{"code": "baseline", /' >> "$out" )
grep -o '"code": "[a-z]*"\|"seconds_per_epoch": [0-9.]*\|"upq_jax_dir": "[^"]*"' "$out"
