#!/usr/bin/env bash
# What a device call would carry, against its 64 MiB limit: the tracked and untracked-not-ignored
# files of this checkout plus the ignored paths named as arguments (the call's `carry` list).
#   bash experiments/gpu/carry_size.sh .whl .runs/runs.tgz .runs/ckpt-hopper-medium-replay.tgz
limit=$((64 * 1024 * 1024))
tree=$(git ls-files -co --exclude-standard -z | xargs -0 du -cb 2>/dev/null | tail -n 1 | cut -f1)
extra=0
for p in "$@"; do
  [ -e "$p" ] || { echo "carry_size: $p does not exist" >&2; exit 2; }
  extra=$((extra + $(du -sb "$p" | cut -f1)))
done
total=$((tree + extra))
awk -v t="$tree" -v e="$extra" -v l="$limit" \
  'BEGIN { printf "working tree %.1f MB + carry %.1f MB = %.1f MB of %.1f MB\n", t / 1e6, e / 1e6, (t + e) / 1e6, l / 1e6 }'
[ "$total" -le "$limit" ] || { echo "carry_size: over the limit; carry fewer paths" >&2; exit 1; }
