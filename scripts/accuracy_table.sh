#!/usr/bin/env bash
# Depth/AIF accuracy of every focus measure and area on simulated scenes
# (SWING 80 µm, FRAME 2, 8-bit with noise), as in docs/accuracy.md.
# Usage: scripts/accuracy_table.sh [WORKDIR]   (needs python3 for the table)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
bin=target/release/allfocus
work=${1:-$(mktemp -d)}
scenes=${SCENES:-"surface:1 surface:2 spheres:1 microhand:3"}
combos=${COMBOS:-"iqm:1:2 iqm:1:4 iqm:1:7 mlap:1:2 mlap:1:4 mlap:1:7 tenengrad:1:2 tenengrad:1:4 variance:1:2 variance:1:4 variance:1:7"}
echo "| scene | measure | r | a | depth RMSE µm | RMSE planes | MAE µm | within 1 plane | RMSE top 80 % | RMSE top 50 % | AIF PSNR dB | compute s |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|"
for sc in $scenes; do
  scene=${sc%%:*}; seed=${sc##*:}
  sim="$work/sim-$scene-$seed"
  [ -f "$sim/truth.json" ] || $bin simulate --scene "$scene" --seed "$seed" --out "$sim" >/dev/null
  for c in $combos; do
    IFS=: read -r m r a <<<"$c"
    res="$work/res-$scene-$seed-$m-$r-$a"
    rm -rf "$res"
    $bin stack "$sim" --out "$res" --backend cpu --measure "$m" -r "$r" -a "$a" >/dev/null
    $bin eval --truth "$sim" --result "$res" --json | python3 -c "
import json,sys
e=json.load(sys.stdin); d=e['depth']; s=json.load(open('$res/summary.json'))
print(f\"| $scene/$seed | $m | $r | $a | {d['rmse_um']:.3f} | {d['rmse_planes']:.3f} | {d['mae_um']:.3f} | {100*d['within_one_plane']:.1f} % | {d['confident_80_rmse_um']:.3f} | {d['confident_50_rmse_um']:.3f} | {e['aif']['psnr_db']:.2f} | {s['timings']['compute_s']:.3f} |\")"
  done
done
