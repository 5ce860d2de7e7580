#!/usr/bin/env bash
# The device machine's missing packages as xz pieces: ONE xz tar of the unpacked wheels, split into
# .carry/1..N of $PIECE_MIB (default 48) MiB, N = 3 for the pinned set (138 MiB). Source: the
# wheels of ../shared/device/make_wheels.sh (run when .carry is empty), or .carry's own xz pieces
# (repacked, so a change here needs no download). Dropped, as the device never runs them: warp's
# examples, MuJoCo's Studio viewer (mujoco/experimental) and MJX's test models (mujoco/mjx/test_data),
# 12 MB of xz together; xz -9 saves 3 MB more on warp.so. That makes 3 calls instead of 4: a call
# carries 64 MiB with the working tree (12.6 MiB in session 40), so 3 x 40 MiB did not hold the 152 MiB of before.
# benchmarks/gpu_campaign.sh's `unpack` step reads this format. Calls: .carry/1 .. .carry/N-1
# with `mkdir -p /tmp/carry && cp .carry/K/* /tmp/carry/`, then the last piece + .gl + .warpcache
# with `cp .carry/N/* /tmp/carry/ && bash benchmarks/gpu_campaign.sh unpack ...`.
set -euo pipefail
root=$(git rev-parse --show-toplevel); cd "$root"
piece_mib=${PIECE_MIB:-48}
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT; mkdir -p "$work/whl" "$work/site"
first_piece=$(ls .carry/*/piece.* 2>/dev/null | head -1 || true)   # || true: no .carry yet is not an error
if [ -n "$first_piece" ] && [ "$(head -c 6 "$first_piece" | od -An -tx1 | tr -d ' \n')" = fd377a585a00 ]; then
  echo "repacking .carry's xz pieces"
  cat .carry/*/piece.* | xz -d | tar -x -C "$work/site"
else
  [ -n "$first_piece" ] || bash ../shared/device/make_wheels.sh tensorboardx==2.6.5
  if ! cat .carry/*/piece.* | tar -x -C "$work/whl" 2>/dev/null; then
    echo ".carry holds neither wheel pieces nor xz pieces: rm -rf .carry and rerun"; exit 1
  fi
  for w in "$work"/whl/*.whl; do unzip -q -o "$w" -d "$work/site"; done
fi
rm -rf "$work/site/warp/examples" "$work/site/mujoco/experimental" "$work/site/mujoco/mjx/test_data"
tar -C "$work/site" -cf - . | xz -T0 -9 > "$work/site.tar.xz"
rm -rf .carry && mkdir -p .carry
split -b "${piece_mib}m" -d -a 1 "$work/site.tar.xz" .carry/piece.
n=0; for p in .carry/piece.*; do n=$((n+1)); mkdir -p ".carry/$n"; mv "$p" ".carry/$n/"; done
du -sh .carry/*
# what each call would carry: the working tree (tracked + untracked, not ignored) and its pieces
mib() { awk '$2 == "total" {s += $1} END {printf "%.1f", s / 1048576}'; }   # du -cb's totals
tree=$( (git ls-files -z; git ls-files -z --others --exclude-standard) | xargs -0 du -cb 2>/dev/null | mib)
last_paths=(".carry/$n" .gl)
if [ -d .warpcache ]; then last_paths+=(.warpcache)
else echo "note: no .warpcache yet, so call $n's size below leaves it out (~9 MiB): build it with benchmarks.warp_aot and check again"; fi
first=$(du -cb .carry/1 | mib); last=$(du -cb "${last_paths[@]}" | mib)
awk -v t="$tree" -v f="$first" -v l="$last" -v n="$n" 'BEGIN {
  printf "working tree %s MiB; call 1 carries %.1f MiB, call %d %.1f MiB (limit 64)\n", t, t + f, n, t + l
  if (t + f > 63 || t + l > 63) { print "a call would pass 64 MiB: rerun with a smaller PIECE_MIB"; exit 1 } }'
echo "$n pieces (xz): send .carry/1 .. .carry/$((n-1)) by cp, then .carry/$n with gpu_campaign.sh unpack"
