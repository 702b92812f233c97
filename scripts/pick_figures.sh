#!/usr/bin/env bash
# Pick-and-place figures of docs/accuracy.md, "Pick-and-place (issue #6)":
# paper B Table 3's three sphere sizes, 20 trials each, on the simulated rig
# (336x256 px at 0.8 µm/px, SWING 80 µm, FRAME 2), measured by the real AIF
# sensor (CPU stack + LTPM + sphere search), with the default vibration and
# adhesion, with both doubled, and with adaptive SWING.
# Usage: scripts/pick_figures.sh [OUTDIR]
#   TRIALS=N (default 20), SENSOR=--truth-sensor for the fast test double,
#   TABLES="default harsh adaptive adaptive-harsh" to pick the tables.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
bin=target/release/allfocus
out=${1:-$(mktemp -d)}
mkdir -p "$out"
trials=${TRIALS:-20}
sensor=${SENSOR:-}
tables=${TABLES:-"default harsh adaptive adaptive-harsh"}
for t in $tables; do
  case $t in
    default) flags="" ;;
    harsh) flags="--harsh 2" ;;
    adaptive) flags="--adaptive-swing" ;;
    adaptive-harsh) flags="--adaptive-swing --harsh 2" ;;
    *) echo "unknown table $t" >&2; exit 2 ;;
  esac
  # shellcheck disable=SC2086
  $bin pick --sim --trials "$trials" --seed 1 --json $flags $sensor >"$out/$t.jsonl.tmp"
  mv "$out/$t.jsonl.tmp" "$out/$t.jsonl"
done
echo "| table | sphere | success | failures | cycle s mean / max | sweeps mean | push-offs mean | sense ms mean / max | control µs mean / max | render ms mean |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for t in $tables; do
  jq -r --arg t "$t" '"| \($t) | \(.diameter_um) µm | \(.successes)/\(.trials) = \(.success_rate*100|round) % | \(.failures|to_entries|map("\(.key) \(.value)")|join(", ")) | \(.cycle_s.mean*10|round/10) / \(.cycle_s.max*10|round/10) | \(.steps.mean|round) | \(.pushes.mean*100|round/100) | \(.sense_ms.mean*10|round/10) / \(.sense_ms.max*10|round/10) | \(.control_ms.mean*1e4|round/10) / \(.control_ms.max*1e4|round/10) | \(.render_ms.mean|round) |"' "$out/$t.jsonl"
done
