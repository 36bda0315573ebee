#!/usr/bin/env bash
# On the device, after warp_pack.sh's pieces came over in several calls (each call: `mkdir -p
# /tmp/warp-parts; mv .whl-warp/warp-gpu.tar.xz.part-* /tmp/warp-parts/`): check that all are
# there, join them and unpack warp-lang into /tmp/site (setup.sh's install folder; after
# `source experiments/gpu/setup.sh`, whose PYTHONPATH the import check uses).
#   bash experiments/gpu/warp_install.sh [NUMBER_OF_PIECES, default 3]
# UPQ_JAX_WARP_PARTS and UPQ_JAX_SITE override the two folders.
set -euo pipefail
n=${1:-3}; parts=${UPQ_JAX_WARP_PARTS:-/tmp/warp-parts}; site=${UPQ_JAX_SITE:-/tmp/site}
have=$(ls "$parts"/warp-gpu.tar.xz.part-* 2>/dev/null | wc -l)
[ "$have" -eq "$n" ] || { echo "warp_install: $have of $n pieces in $parts" >&2; exit 2; }
mkdir -p "$site"
cat "$parts"/warp-gpu.tar.xz.part-* | xz -d | tar -x -C "$site"
python3 -c "import warp; print('warp', warp.__version__, 'from', warp.__file__)"
