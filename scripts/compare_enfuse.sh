#!/usr/bin/env bash
# Side by side with enfuse's documented focus-stacking recipe on the same
# simulated stacks: wall time of each whole process and AIF PSNR of each
# against the simulator's truth. Needs `enfuse` (Debian package enfuse) and
# python3. Usage: scripts/compare_enfuse.sh [WORKDIR]
#   SCENES="surface:1 surface:2 microhand:3"  FRAME=1 (30 planes)  SIZE=512x512
set -euo pipefail
cd "$(dirname "$0")/.."
command -v enfuse >/dev/null || { echo "enfuse not found: apt-get install -y enfuse" >&2; exit 1; }
cargo build --release --quiet
bin=$PWD/target/release/allfocus
work=${1:-$(mktemp -d)}
scenes=${SCENES:-"surface:1 surface:2 microhand:3 spheres:1"}
frame=${FRAME:-1}
size=${SIZE:-512x512}
wall() { local t0 t1; t0=$(date +%s.%N); "$@" >/dev/null 2>&1; t1=$(date +%s.%N); python3 -c "print(f'{$t1-$t0:.3f}')"; }
psnr() { $bin eval --truth "$1" --aif "$2" --json | python3 -c "import json,sys; print(f\"{json.load(sys.stdin)['aif']['psnr_db']:.2f}\")"; }
echo "| scene | frames | allfocus s | enfuse s | speed-up | allfocus PSNR dB | enfuse PSNR dB | ΔPSNR dB |"
echo "|---|---|---|---|---|---|---|---|"
for sc in $scenes; do
  scene=${sc%%:*}; seed=${sc##*:}
  sim="$work/sim-$scene-$seed"
  [ -f "$sim/truth.json" ] || $bin simulate --scene "$scene" --seed "$seed" --frame "$frame" --size "$size" --out "$sim" >/dev/null
  frames=("$sim"/frame_*.png)
  rm -rf "$work/af-$scene-$seed"
  t_af=$(wall "$bin" stack "$sim" --out "$work/af-$scene-$seed")
  t_en=$(wall enfuse --exposure-weight=0 --saturation-weight=0 --contrast-weight=1 --hard-mask \
    -o "$work/enfuse-$scene-$seed.png" "${frames[@]}")
  p_af=$(psnr "$sim" "$work/af-$scene-$seed/aif.png")
  p_en=$(psnr "$sim" "$work/enfuse-$scene-$seed.png")
  python3 -c "print(f'| $scene/$seed | ${#frames[@]} | $t_af | $t_en | {$t_en/$t_af:.1f}× | $p_af | $p_en | {$p_af-$p_en:+.2f} |')"
done
