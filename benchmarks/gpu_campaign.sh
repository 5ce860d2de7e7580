#!/usr/bin/env bash
# The GPU measurement campaign in one call, on a device machine where the wheels are installed
# (../shared/device/README.md: pieces 1..N-1, then piece N + install). Writes under $OUT (or ./out):
#   render.json physics.json train.json and runs/<name>/metrics.csv of a drawer-close fast run.
# Usage: bash benchmarks/gpu_campaign.sh [render] [physics] [train] [learn]   (default: all four)
# Each step has its own time limit so one slow compile cannot eat the whole call.
set -u
out=${OUT:-out}; mkdir -p "$out"
steps=${*:-render physics train learn}
quiet() { grep -v -e '^Module ' -e 'load on device' ; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/device.txt"
for s in $steps; do
  case $s in
    render)  timeout 150 python3 -m benchmarks.render --batch 256 1024 4096 --size 64 128 \
               --out "$out/render.json" 2>&1 | quiet | tail -20 ;;
    physics) timeout 240 python3 -m benchmarks.physics --num-envs 1024 4096 --native-steps 500 \
               --out "$out/physics.json" 2>&1 | quiet | tail -20 ;;
    train)   timeout 240 python3 -m benchmarks.train --presets fast,paper --repeats 2 \
               --out "$out/train.json" 2>&1 | quiet | tail -20 ;;
    learn)   timeout 420 python3 -m experiments.ppo_metaworld --task drawer-close --preset fast \
               --seeds 2 --name gpu_drawer_close --no-progress 2>&1 | quiet | tail -20
             cp runs/gpu_drawer_close/metrics.csv "$out/" 2>/dev/null ;;
    *) echo "unknown step $s (render physics train learn)"; exit 2 ;;
  esac
done
