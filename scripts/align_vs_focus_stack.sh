#!/usr/bin/env bash
# Whole-process time of `allfocus stack` (aligning, default) and of
# focus-stack (aligning, its defaults) on the pcb frames, interleaved runs,
# medians; and `allfocus stack --align none` beside them. Not for CI.
#   scripts/align_vs_focus_stack.sh [RUNS]        (default 5)
set -euo pipefail
cd "$(dirname "$0")/.."
runs="${1:-5}"
fs="$(bash ../shared/peers/build-focus-stack.sh "${FOCUS_STACK_DIR:-/tmp/focus-stack-build}")"
cargo build --release -q
af=target/release/allfocus
frames=(../shared/data/pcb/pcb_*.jpg)
tmp="$(mktemp -d)"; trap 'rm -rf "$tmp"' EXIT
t() { local s e; s=$(date +%s.%N); "$@" >/dev/null 2>&1; e=$(date +%s.%N); echo "$e - $s" | bc; }
declare -a A N F
for i in $(seq "$runs"); do
  A+=("$(t "$af" stack "${frames[@]}" --out "$tmp/a")")
  N+=("$(t "$af" stack "${frames[@]}" --align none --out "$tmp/n")")
  F+=("$(t "$fs" --output="$tmp/fs.png" "${frames[@]}")")
done
median() { printf '%s\n' "$@" | sort -g | awk '{v[NR]=$1} END {print (NR%2) ? v[(NR+1)/2] : (v[NR/2]+v[NR/2+1])/2}'; }
ma=$(median "${A[@]}"); mn=$(median "${N[@]}"); mf=$(median "${F[@]}")
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //')"
echo "allfocus stack (align auto): median ${ma} s  [${A[*]}]"
echo "allfocus stack --align none: median ${mn} s  [${N[*]}]"
echo "focus-stack (aligning):      median ${mf} s  [${F[*]}]"
echo "focus-stack / allfocus: $(echo "scale=2; $mf / $ma" | bc)x"

# `--align auto` on a still 30 × 512² stack against `--align none`.
"$af" simulate --scene surface --seed 3 --frame 1 --out "$tmp/sim" >/dev/null
declare -a SA SN
for i in $(seq "$runs"); do
  SA+=("$(t "$af" stack "$tmp/sim" --out "$tmp/sa")")
  SN+=("$(t "$af" stack "$tmp/sim" --align none --out "$tmp/sn")")
done
msa=$(median "${SA[@]}"); msn=$(median "${SN[@]}")
echo "still 30x512²: auto median ${msa} s, none median ${msn} s, ratio $(echo "scale=2; $msa / $msn" | bc)  [${SA[*]}] [${SN[*]}]"
