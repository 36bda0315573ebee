#!/usr/bin/env bash
# Speed figures of the README on the GPU machine, most important first, each section bounded:
#   source experiments/gpu/setup.sh; bash experiments/gpu/speed.sh OUTDIR [BASELINE_CHECKOUT]
# BASELINE_CHECKOUT: a folder holding an older `upq_jax/` (e.g. `git archive <rev> upq_jax`),
# benchmarked on the same machine for a same-machine ratio of the CQL update.
out=${1:?out dir}; base=$2
mkdir -p "$out"; out=$(cd "$out" && pwd)
b() { timeout "$1" python3 -m upq_jax bench "$2" --out "$out/$3.json" 2>&1 | tail -n 3; }

echo "=== pretrain (4 and 12 agents)"; b 220 pretrain bench_pretrain
if [ -n "$base" ]; then
  echo "=== pretrain, baseline checkout $base"
  # `python -m` imports from the working directory first, so run it from inside $base
  ( cd "$base" && PYTHONPATH=/tmp/site b 90 pretrain bench_pretrain_baseline )
fi
echo "=== finetune (1 and 16 runs)"; b 300 finetune bench_finetune
echo "=== env: C MuJoCo batch 1 / 16 / 256 (beside gymnasium), then walker2d MJX"
timeout 360 python3 experiments/gpu/env_rows.py "$out/bench_env.jsonl"
echo "=== data --all"
( time timeout 300 python3 -m upq_jax data --all --json-out "$out/datasets_gpu.json" ) > "$out/data_all.log" 2>&1; tail -n 20 "$out/data_all.log"
