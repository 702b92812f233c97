#!/usr/bin/env bash
# Side-by-side throughput of two or more builds of examples/throughput, run
# alternately so that the shared machine's noise falls on all of them alike.
#   scripts/ab_throughput.sh SIZE PLANES THREADS ROUNDS BIN...
# e.g. after `git worktree add /tmp/old OLD && (cd /tmp/old && cargo build
# --release --example throughput)`:
#   scripts/ab_throughput.sh 512 30 2 6 /tmp/old/target/release/examples/throughput target/release/examples/throughput
# Prints, per build, the median of the rounds' median sweeps (with their range)
# and the fastest single sweep.
set -euo pipefail
size=$1 planes=$2 threads=$3 rounds=$4
shift 4
declare -A meds mins
for _ in $(seq "$rounds"); do
  for b in "$@"; do
    out=$(RAYON_NUM_THREADS=$threads "$b" "$size" "$planes" 2>&1)
    meds[$b]+="$(echo "$out" | awk '/median sweep/{print $5}') "
    mins[$b]+="$(echo "$out" | awk '/min sweep/{print $3}') "
  done
done
for b in "$@"; do
  python3 - "$b" "$size" "$planes" "${meds[$b]}" "${mins[$b]}" <<'PY'
import sys, statistics as st
b, size, planes = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
med = [float(x) for x in sys.argv[4].split()]
mn = [float(x) for x in sys.argv[5].split()]
m = st.median(med)
fps = lambda t: planes / t * 1e3
print(f"{b}: median sweep {m:.3f} ms = {fps(m):.0f} frames/s, {m*1e6/(size*size*planes):.3f} ns/px "
      f"(round medians {fps(max(med)):.0f}-{fps(min(med)):.0f}); fastest sweep {fps(min(mn)):.0f} frames/s; {len(med)} rounds")
PY
done
