#!/usr/bin/env bash
# The benchmark figures of the README, on the GPU machine: bash experiments/gpu/bench.sh OUTDIR [what...]
out=${1:?out dir}; shift
[ $# -eq 0 ] && set -- update pretrain finetune env data
for what in "$@"; do
  echo "=== bench $what"; python3 -m upq_jax bench "$what" --out "$out/bench_$what.json" 2>&1 | tail -n 40
done
