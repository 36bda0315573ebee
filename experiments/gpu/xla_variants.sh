#!/usr/bin/env bash
# CQL pretraining speed (4 agents, 1000 updates per epoch, unroll 4) under XLA flag variants,
# each in its own process on the same machine, so the ratios compare like with like:
#   source experiments/gpu/setup.sh; bash experiments/gpu/xla_variants.sh OUT.jsonl [SECONDS_EACH]
# A variant that XLA rejects is recorded with its error instead of a time. Also writes the
# optimised HLO of the default epoch beside OUT (OUT minus .jsonl, -cql-epoch.hlo.txt.gz).
out=${1:?out.jsonl}; secs=${2:-90}
variants=(
  "baseline|"
  "while-in-command-buffer|--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
  "no-command-buffer|--xla_gpu_enable_command_buffer="
  "while-double-buffering|--xla_gpu_enable_while_loop_double_buffering=true"
  "cublaslt-epilogues|--xla_gpu_enable_cublaslt=true"
)
for v in "${variants[@]}"; do
  name=${v%%|*}; flags=${v#*|}
  XLA_FLAGS="$flags" timeout "$secs" python3 - "$name" "$flags" >> "$out" 2>/tmp/xla_variant.err <<'PY'
import json, sys
from upq_jax.bench import bench_pretrain
r = bench_pretrain(n_agents=(4,), unrolls=(4,))[0]
print(json.dumps({"variant": sys.argv[1], "xla_flags": sys.argv[2], **r}))
PY
  rc=$?
  if [ $rc -ne 0 ]; then
    err=$( (echo "exit $rc"; tail -c 300 /tmp/xla_variant.err) | tr -d '"\\' | tr '\n' ' ')
    echo "{\"variant\": \"$name\", \"xla_flags\": \"$flags\", \"error\": \"$err\"}" >> "$out"
  fi
  tail -n 1 "$out" | cut -c1-200
done
# The optimised HLO of the default CQL epoch (gzip text) beside OUT, to count its kernels here.
timeout "$secs" python3 - "${out%.jsonl}-cql-epoch.hlo.txt.gz" <<'PY' || echo "[xla_variants] HLO dump failed"
import gzip, sys
import jax
from upq_jax import cql, pretrain
from upq_jax.bench import random_dataset
from upq_jax.networks import AgentSpec
spec = AgentSpec(17, 6, (256, 256))
states = pretrain.init_agents(jax.random.key(1), cql.CQLConfig(spec), 4)
args = (states, jax.random.split(jax.random.key(2), 4), random_dataset(jax.random.key(0), 17, 6, 1_000_000),
        cql.CQLHParams.create(6))
text = pretrain.make_epoch_fn(1000, 256).lower(*args).compile().as_text()
with gzip.open(sys.argv[1], "wt") as f:
    f.write(text)
print("[xla_variants] wrote", sys.argv[1], len(text), "chars")
PY
