#!/usr/bin/env bash
# The figures of docs/performance.md, in one run: sweep throughput per backend
# (allfocus bench), peak memory at N = 30 and 300, and `allfocus stack` against
# enfuse's focus-stacking recipe on a 30-frame 512×512 PNG stack (median of
# REPEAT whole-process runs each). Needs enfuse and python3.
# Usage: scripts/perf_figures.sh [WORKDIR]
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
bin=$PWD/target/release/allfocus
work=${1:-$(mktemp -d)}
repeat=${REPEAT:-5}
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-$(mktemp -d)}
chmod 0700 "$XDG_RUNTIME_DIR"

echo "## allfocus bench (median sweep; 30 planes, Gray8, r=1, a=2 unless noted)"
for s in 512 1024 2048; do
  $bin bench --size "$s" --planes 30 --backend all --min-time 3 --json
done
$bin bench --size 512 --planes 30 --backend cpu --area-radius 7 --min-time 3 --json
$bin bench --size 512 --planes 30 --backend cpu --format rgb8 --min-time 3 --json
$bin bench --size 512 --planes 30 --backend cpu --format gray16 --min-time 3 --json

echo "## peak memory, 1024², CPU (maximum resident set size, KiB)"
for n in 30 300; do
  /usr/bin/time -f "N=$n %M" $bin bench --size 1024 --planes "$n" --backend cpu --min-time 1 >/dev/null
done 2>&1 | grep '^N='

echo "## allfocus stack vs enfuse, 30 × 512×512 8-bit PNG (whole process, median of $repeat)"
sim="$work/sim"
[ -f "$sim/truth.json" ] || $bin simulate --scene surface --frame 1 --size 512x512 --out "$sim" >/dev/null
frames=("$sim"/frame_*.png)
median() { python3 -c "import sys,statistics; print(f'{statistics.median(map(float, sys.argv[1:])):.3f}')" "$@"; }
run() { local t0 t1; t0=$(date +%s.%N); "$@" >/dev/null 2>&1; t1=$(date +%s.%N); python3 -c "print($t1-$t0)"; }
for backend in auto cpu; do
  ts=(); for _ in $(seq "$repeat"); do rm -rf "$work/out"; ts+=("$(run $bin stack "$sim" --out "$work/out" --backend $backend)"); done
  echo "allfocus stack --backend $backend: $(median "${ts[@]}") s"
done
ts=(); for _ in $(seq "$repeat"); do
  ts+=("$(run enfuse --exposure-weight=0 --saturation-weight=0 --contrast-weight=1 --hard-mask -o "$work/enfuse.png" "${frames[@]}")")
done
echo "enfuse: $(median "${ts[@]}") s"
