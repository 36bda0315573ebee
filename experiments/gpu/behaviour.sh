#!/usr/bin/env bash
# Train the behaviour policies of all three environments at once (one process each, sharing the
# GPU): bash experiments/gpu/behaviour.sh OUTDIR MINUTES [extra train_behaviour.py args]
out=${1:?out dir}; minutes=${2:?minutes}; shift 2
mkdir -p "$out/policies"
for env in hopper walker2d halfcheetah; do
  python3 experiments/train_behaviour.py --env "$env" --minutes "$minutes" --out "$out/policies" \
    --log "$out/sac_$env.jsonl" "$@" > "$out/train_$env.log" 2>&1 &
done
wait
for env in hopper walker2d halfcheetah; do echo "== $env"; tail -n 2 "$out/train_$env.log"; done
