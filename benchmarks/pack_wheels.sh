#!/usr/bin/env bash
# The device machine's missing packages as xz pieces: runs ../shared/device/make_wheels.sh
# (wheels as .carry/1..4 + .gl), then repacks them as ONE xz tar of the unpacked wheels (warp's
# examples dropped, 153 MiB), split into .carry/1..4 of <= 40 MiB: one call carries 64 MiB with
# the working tree (8 MiB since session 35's result folders), so a 56 MiB piece no longer fits.
# benchmarks/gpu_campaign.sh's `unpack` step reads that format. Calls: .carry/1 .. .carry/N-1
# with `mkdir -p /tmp/carry && cp .carry/K/* /tmp/carry/`, then the last piece + .gl + .warpcache
# with `cp .carry/N/* /tmp/carry/ && bash benchmarks/gpu_campaign.sh unpack ...`.
set -euo pipefail
root=$(git rev-parse --show-toplevel); cd "$root"
[ -d .carry ] && ls .carry/*/piece.* >/dev/null 2>&1 || bash ../shared/device/make_wheels.sh tensorboardx==2.6.5
work=$(mktemp -d); mkdir -p "$work/whl" "$work/site"
if ! cat .carry/*/piece.* | tar -x -C "$work/whl" 2>/dev/null; then
  echo ".carry already holds xz pieces (or is broken): rerun after rm -rf .carry"; exit 1
fi
for w in "$work"/whl/*.whl; do unzip -q -o "$w" -d "$work/site"; done
rm -rf "$work/site/warp/examples"
tar -C "$work/site" -cf - . | xz -T0 -6 > "$work/site.tar.xz"
rm -rf .carry && mkdir -p .carry
split -b 40m -d -a 1 "$work/site.tar.xz" .carry/piece.
n=0; for p in .carry/piece.*; do n=$((n+1)); mkdir -p ".carry/$n"; mv "$p" ".carry/$n/"; done
rm -rf "$work"; du -sh .carry/*
echo "$n pieces (xz): send .carry/1 .. .carry/$((n-1)) by cp, then .carry/$n with gpu_campaign.sh unpack"
