#!/usr/bin/env bash
# Halos at depth edges (issue #20): the simulator's occlusion scene (a near,
# mostly opaque textured plate over a flat textured specimen) stacked by
# allfocus (defaults, and `--fusion select --depth-filter none` where the
# binary takes them), enfuse's focus-stacking recipe and focus-stack, each
# AIF scored by `allfocus eval --aif` (halo width and contrast loss beside
# the plate's edges, PSNR near them and far from them, PSNR overall).
# Needs python3; enfuse and focus-stack rows are skipped when they are
# missing. Usage: scripts/halo_figures.sh [WORKDIR]
#   SEED=1  FRAME=1 (30 planes)  SIZE=512x512
#   FOCUS_STACK=path/to/focus-stack (else built by
#   ../shared/peers/build-focus-stack.sh into WORKDIR/focus-stack, if present)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
bin=$PWD/target/release/allfocus
work=${1:-$(mktemp -d)}
mkdir -p "$work"
seed=${SEED:-1}
frame=${FRAME:-1}
size=${SIZE:-512x512}
sim="$work/sim-occlusion-$seed"
[ -f "$sim/truth.json" ] || $bin simulate --scene occlusion --seed "$seed" --frame "$frame" \
  --size "$size" --out "$sim" >/dev/null
frames=("$sim"/frame_*.png)

read -r -d '' table_row <<'PY' || true
import json, sys
name, r = sys.argv[1], json.load(sys.stdin)
f = lambda v: "inf" if v is None else "%.2f" % v
h = r.get("halo")
cells = ["-"] * 5 if h is None else [
    str(h["halo_width_px"]), "%.1f %%" % (100 * h["contrast_loss"]),
    "%.1f %%" % (100 * h["far_contrast_loss"]),
    f(h["near_psnr_db"]), f(h["far_psnr_db"])]
print("| " + " | ".join([name] + cells + [f(r["aif"]["psnr_db"])]) + " |")
PY
row() { # row NAME IMAGE
  $bin eval --truth "$sim" --aif "$2" --json | python3 -c "$table_row" "$1"
}

echo "occlusion scene, seed $seed, ${#frames[@]} frames of $size ($sim)"
echo
echo "| tool | halo width px | contrast loss (1-10 px) | contrast loss (30-40 px) | near PSNR dB (1-10 px) | far PSNR dB (30-40 px) | AIF PSNR dB |"
echo "|---|---|---|---|---|---|---|"
row "truth AIF" "$sim/truth_aif.png"
rm -rf "$work/af-default"
$bin stack "$sim" --out "$work/af-default" >/dev/null
row "allfocus (defaults)" "$work/af-default/aif.png"
rm -rf "$work/af-select"
if $bin stack "$sim" --out "$work/af-select" --fusion select --depth-filter none >/dev/null 2>&1; then
  row "allfocus --fusion select --depth-filter none" "$work/af-select/aif.png"
else
  echo "(allfocus --fusion select --depth-filter none: not accepted by this binary, row skipped)" >&2
fi
if command -v enfuse >/dev/null; then
  enfuse --exposure-weight=0 --saturation-weight=0 --contrast-weight=1 --hard-mask \
    -o "$work/enfuse.png" "${frames[@]}" >/dev/null 2>&1
  row "enfuse (contrast, hard mask)" "$work/enfuse.png"
else
  echo "(enfuse not found: row skipped)" >&2
fi
fs=${FOCUS_STACK:-}
if [ -z "$fs" ] && [ -f ../shared/peers/build-focus-stack.sh ]; then
  fs=$(bash ../shared/peers/build-focus-stack.sh "$work/focus-stack" 2>/dev/null) || fs=""
fi
if [ -n "$fs" ] && [ -x "$fs" ]; then
  # Its defaults (it aligns; there is no switch to skip that), full frame kept.
  "$fs" --nocrop --output="$work/focus-stack.png" "${frames[@]}" >/dev/null 2>&1
  row "focus-stack (defaults, --nocrop)" "$work/focus-stack.png"
else
  echo "(focus-stack not available: row skipped)" >&2
fi
