#!/usr/bin/env bash
# Fine-tuning epoch with its evaluation played during collection (eval_on "collect"), during
# training (eval_on "train": the physics on the host beside the updates) and on the host CPU in a
# worker thread beside it (eval_on "host"), 1 and 16 runs, hopper,
# full sizes: source experiments/gpu/setup.sh; bash experiments/gpu/eval_on.sh OUT.jsonl [RUNS ...]
out=${1:?out jsonl}; shift
python3 - "$out" "${@:-1 16}" <<'PY'
import json, sys
from upq_jax import bench
for runs in map(int, " ".join(sys.argv[2:]).split()):  # one JSON line per run count, as soon as measured
    r = bench.bench_finetune(runs=(runs,), phases=())[0]
    with open(sys.argv[1], "a") as f:
        f.write(json.dumps(r) + "\n")
    print(r["runs"], "runs: epoch", round(r["epoch_s"], 3), "| + eval in collection", round(r["epoch_eval_s"], 3),
          "| + eval in training", round(r["epoch_train_eval_s"], 3),
          "| + host eval beside", round(r["epoch_host_eval_s"], 3), "| host eval alone", round(r["host_eval_s"], 3),
          "| device eval alone", round(r["eval_s"], 3))
PY
