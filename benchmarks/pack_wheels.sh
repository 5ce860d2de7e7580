#!/usr/bin/env bash
# The device machine's missing packages in 3 pieces instead of 4: runs ../shared/device/make_wheels.sh
# (wheels as .carry/1..4 + .gl), then repacks them as ONE xz tar of the unpacked wheels (warp's
# examples dropped), split into .carry/1..3 of <= 56 MB. benchmarks/gpu_campaign.sh's `unpack`
# step reads that format. Calls: .carry/1 and .carry/2 with `mkdir -p /tmp/carry && cp .carry/K/* /tmp/carry/`,
# then .carry/3 + .gl + .warpcache with `cp .carry/3/* /tmp/carry/ && bash benchmarks/gpu_campaign.sh unpack ...`.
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
split -b 56m -d -a 1 "$work/site.tar.xz" .carry/piece.
n=0; for p in .carry/piece.*; do n=$((n+1)); mkdir -p ".carry/$n"; mv "$p" ".carry/$n/"; done
rm -rf "$work"; du -sh .carry/*
echo "$n pieces (xz): send .carry/1 .. .carry/$((n-1)) by cp, then .carry/$n with gpu_campaign.sh unpack"
