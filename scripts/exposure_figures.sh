#!/usr/bin/env bash
# Flicker (issue #19, `--align-exposure`): the simulator's surface scene with
# every plane's light scaled by a random gain within ±FLICKER % (the middle
# plane steady), with and without motion, stacked with the defaults and with
# `--align-exposure`, each scored by `allfocus eval` against the truth; the
# same stacks without flicker as the bar. Prints one table row per stack.
# Usage: scripts/exposure_figures.sh [WORKDIR]   (FLICKER=10 SEED=1 SIZE=512x512)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
bin=$PWD/target/release/allfocus
work=${1:-$(mktemp -d)}
mkdir -p "$work"
flicker=${FLICKER:-10}
seed=${SEED:-1}
size=${SIZE:-512x512}
motion=(--breathing 0.5 --drift 1 --rotation 0.02)
row() { # NAME SIM RESULT
  $bin eval --truth "$2" --result "$3" --json | python3 -c '
import json, sys
r = json.load(sys.stdin)
print("| %s | %.2f dB | %.3f µm |" % (sys.argv[1], r["aif"]["psnr_db"], r["depth"]["rmse_um"]))' "$1"
}
echo "| 30 × $size surface | AIF PSNR | depth RMSE |"
echo "|---|---|---|"
for m in still moving; do
  extra=(); [ $m = moving ] && extra=("${motion[@]}")
  steady="$work/$m-steady"; flick="$work/$m-flicker"
  $bin simulate --scene surface --frame 1 --seed "$seed" --size "$size" "${extra[@]}" --out "$steady" >/dev/null
  $bin simulate --scene surface --frame 1 --seed "$seed" --size "$size" "${extra[@]}" --flicker "$flicker" --out "$flick" >/dev/null
  $bin stack "$steady" --out "$steady-r" >/dev/null 2>&1
  $bin stack "$flick" --out "$flick-r" >/dev/null 2>&1
  $bin stack "$flick" --align-exposure --out "$flick-e" >/dev/null 2>&1
  row "$m, steady light, defaults" "$steady" "$steady-r"
  row "$m, flicker ±$flicker %, defaults" "$flick" "$flick-r"
  row "$m, flicker ±$flicker %, \`--align-exposure\`" "$flick" "$flick-e"
done
