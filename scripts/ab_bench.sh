#!/usr/bin/env bash
# Side-by-side sweep throughput of `allfocus` builds: `allfocus bench` (512²,
# 30 planes, CPU) for every BIN in turn, ROUNDS times, so that the load of the
# shared machine weighs on all builds alike; prints the median and the range
# of each build's frames/s.
#
#   scripts/ab_bench.sh ROUNDS AREA_RADIUS BIN...    e.g. 6 7 /tmp/old /tmp/new
set -euo pipefail
rounds=$1 a=$2
shift 2
out=$(mktemp)
trap 'rm -f "$out"' EXIT
for _ in $(seq "$rounds"); do
    for bin in "$@"; do
        fps=$("$bin" bench --size 512 --planes 30 --backend cpu --area-radius "$a" --min-time 1.5 --json |
            python3 -c 'import json, sys; print(json.load(sys.stdin)["results"][0]["frames_per_s"])')
        echo "$bin $fps" >>"$out"
    done
done
python3 - "$out" <<'PY'
import collections, statistics, sys
runs = collections.defaultdict(list)
for line in open(sys.argv[1]):
    b, v = line.split()
    runs[b].append(float(v))
for b, v in runs.items():
    print(f"{b}: median {statistics.median(v):.0f} frames/s ({min(v):.0f}-{max(v):.0f}, {len(v)} runs)")
PY
