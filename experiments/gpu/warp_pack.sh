#!/usr/bin/env bash
# Pack warp-lang (MJX's "warp" implementation) for the device, run here, not there: the wheel
# (149 MB) exceeds what one call can carry (64 MiB, the tree included), so this keeps what a GPU
# run needs (warp.so and the Python package: no warp-clang.so, the CPU JIT; no examples or
# tests), xz-compresses it (83 MB) and splits it into pieces of 28 MB in .whl-warp/ (ignored by
# git). Carry one piece per call, each call moving its piece to /tmp/warp-parts; then
# `bash experiments/gpu/warp_install.sh` joins them into /tmp/site. Usage: bash experiments/gpu/warp_pack.sh
set -euo pipefail
ver=${WARP_VERSION:-1.18.0}  # mujoco-mjx 3.17 pins warp-lang==1.18.0
tmp=$(mktemp -d)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux_2_28_x86_64 -d "$tmp" "warp-lang==$ver"
python3 -m pip install -q --no-deps --no-compile --target "$tmp/site" "$tmp"/warp_lang-*.whl
rm -rf .whl-warp && mkdir -p .whl-warp
tar -C "$tmp/site" -cf - --exclude=warp/bin/warp-clang.so --exclude=warp/examples --exclude=warp/tests \
  warp "warp_lang-$ver.dist-info" | xz -T0 -6 | split -b 28M -d - .whl-warp/warp-gpu.tar.xz.part-
rm -rf "$tmp"
ls -l .whl-warp
