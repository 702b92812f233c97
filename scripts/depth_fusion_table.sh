#!/usr/bin/env bash
# Depth regularisation and fusion against the paper's selection and enfuse's
# focus-stacking recipe on simulated scenes (docs/accuracy.md, "Depth
# regularisation and fusion"). Needs python3; enfuse is used when installed.
# Usage: scripts/depth_fusion_table.sh [WORKDIR]
#   SCENES="microhand:3 spheres:1 surface:1 occlusion:1"  FRAME=2 (60 planes; 1 = 30)
set -euo pipefail
cd "$(dirname "$0")/.."
[ -n "${ALLFOCUS_BIN:-}" ] || cargo build --release --quiet
bin=${ALLFOCUS_BIN:-$PWD/target/release/allfocus}
work=${1:-$(mktemp -d)}
scenes=${SCENES:-"microhand:3 spheres:1 surface:1 occlusion:1"}
frame=${FRAME:-2}
js() { python3 -c "import json,sys; v=json.load(sys.stdin); print($1)"; }
echo "| scene | planes | depth RMSE µm, paper (select, none) | depth RMSE µm, defaults | within 1 plane, paper → defaults | trusted (mask) | RMSE on mask µm | AIF PSNR dB: select | defaults | enfuse |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for sc in $scenes; do
  scene=${sc%%:*}; seed=${sc##*:}
  sim="$work/sim-$scene-$seed-f$frame"
  [ -f "$sim/truth.json" ] || $bin simulate --scene "$scene" --seed "$seed" --frame "$frame" --out "$sim" >/dev/null
  rm -rf "$work/sel-$scene" "$work/def-$scene"
  $bin stack "$sim" --out "$work/sel-$scene" --backend cpu --fusion select --depth-filter none >/dev/null 2>&1
  $bin stack "$sim" --out "$work/def-$scene" --backend cpu >/dev/null 2>&1
  sel=$($bin eval --truth "$sim" --result "$work/sel-$scene" --json)
  def=$($bin eval --truth "$sim" --result "$work/def-$scene" --json)
  en="–"
  if command -v enfuse >/dev/null; then
    enfuse --exposure-weight=0 --saturation-weight=0 --contrast-weight=1 --hard-mask \
      -o "$work/enfuse-$scene.png" "$sim"/frame_*.png >/dev/null 2>&1
    en=$($bin eval --truth "$sim" --aif "$work/enfuse-$scene.png" --json | js "f\"{v['aif']['psnr_db']:.2f}\"")
  fi
  planes=$(echo "$sel" | js "v['planes']")
  echo "| $scene/$seed | $planes | $(echo "$sel" | js "f\"{v['depth']['rmse_um']:.3f}\"") | $(echo "$def" | js "f\"{v['depth']['rmse_um']:.3f}\"") | $(echo "$sel" | js "f\"{100*v['depth']['within_one_plane']:.1f} %\"") → $(echo "$def" | js "f\"{100*v['depth']['within_one_plane']:.1f} %\"") | $(echo "$def" | js "f\"{100*v['trusted_fraction']:.1f} %\"") | $(echo "$def" | js "f\"{v['depth_trusted']['rmse_um']:.3f}\"") | $(echo "$sel" | js "f\"{v['aif']['psnr_db']:.2f}\"") | $(echo "$def" | js "f\"{v['aif']['psnr_db']:.2f}\"") | $en |"
done
