#!/usr/bin/env bash
# Pack warp-lang (MJX's "warp" implementation) for the device, run here, not there: the wheel
# (149 MB) exceeds what one call can carry (64 MiB, the tree included), so this keeps what a GPU
# run needs (warp.so and the Python package: no warp-clang.so, the CPU JIT; no examples or
# tests), xz-compresses it (-9e: 80 MB) and splits it into pieces in .whl-warp/ (ignored by git):
# of the byte sizes given, then the rest (default: 28 MiB each). Carry one piece per call, each
# call moving its piece to /tmp/warp-parts; then `bash experiments/gpu/warp_install.sh N` joins
# the N pieces into /tmp/site. Size the pieces with carry_size.sh: the first call's wheels leave
# less room. Usage: bash experiments/gpu/warp_pack.sh [PIECE_BYTES ...]
set -euo pipefail
ver=${WARP_VERSION:-1.18.0}  # mujoco-mjx 3.17 pins warp-lang==1.18.0
tmp=$(mktemp -d)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux_2_28_x86_64 -d "$tmp" "warp-lang==$ver"
python3 -m pip install -q --no-deps --no-compile --target "$tmp/site" "$tmp"/warp_lang-*.whl
rm -rf .whl-warp && mkdir -p .whl-warp
tar -C "$tmp/site" -cf - --exclude=warp/bin/warp-clang.so --exclude=warp/examples --exclude=warp/tests \
  warp "warp_lang-$ver.dist-info" | xz -T0 -9e > "$tmp/warp.tar.xz"
if [ $# -eq 0 ]; then
  split -b 28M -d "$tmp/warp.tar.xz" .whl-warp/warp-gpu.tar.xz.part-
else
  total=$(stat -c %s "$tmp/warp.tar.xz"); off=0; i=0
  for size in "$@" $((total)); do  # the given sizes, then what is left
    [ "$off" -lt "$total" ] || break
    dd if="$tmp/warp.tar.xz" of="$(printf '.whl-warp/warp-gpu.tar.xz.part-%02d' $i)" bs=1M status=none \
      iflag=skip_bytes,count_bytes skip="$off" count="$size"
    off=$((off + size)); i=$((i + 1))
  done
fi
rm -rf "$tmp"
ls -l .whl-warp
