#!/usr/bin/env bash
# Reproduces the figures of docs/accuracy.md, "Initial setup: fine adjustment
# and calibration (issue #5)":
#   1. fine adjustment on RIGS seeded simulated rigs (default 20): the true and
#      measured residual per axis, and the rigs where Eq. (3) failed;
#   2. calibration errors (re-projection, instruction; mean ± SD, µm) against
#      piezo hysteresis and mount play, closed loop (strain gauges) and open
#      loop (nominal voltages, as paper A), over TABLE_SEEDS seeds each.
# Usage: scripts/setup_figures.sh [OUT_DIR]   (env: RIGS, TABLE_SEEDS, SENSOR=truth)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-target/setup_figures}
RIGS=${RIGS:-20}
TABLE_SEEDS=${TABLE_SEEDS:-3}
EXTRA=()
[[ "${SENSOR:-locate}" == truth ]] && EXTRA+=(--truth-sensor)
cargo build --release --quiet
BIN=target/release/allfocus
mkdir -p "$OUT"

echo "== fine adjustment over $RIGS rigs =="
: > "$OUT/fine.jsonl"
for s in $(seq 1 "$RIGS"); do
  "$BIN" setup --sim --seed "$s" --no-calibration "${EXTRA[@]}" --out "$OUT/fine_$s" > "$OUT/fine_$s.log" \
    || { echo "seed $s: $(tail -1 "$OUT/fine_$s.log")"; continue; }
  jq -c --argjson s "$s" '{seed: $s} + (.fine_adjustment | {feasible, alpha, beta, gamma, residual_um, true_residual_um, message})' \
    "$OUT/fine_$s/setup.json" >> "$OUT/fine.jsonl"
done
[[ "$RIGS" -gt 0 ]] && jq -s -r '
  def r: (. * 100 | round) / 100;
  (map(select(.feasible))) as $ok |
  "rigs: \(length), Eq. (3) failed: \(map(select(.feasible | not)) | length)",
  "feasible rigs, true residual |x|,|y|,|z| max: \([0,1,2] | map(. as $i | $ok | map(.true_residual_um[$i] | fabs) | max | r))",
  "feasible rigs, true residual |x|,|y|,|z| mean: \([0,1,2] | map(. as $i | $ok | map(.true_residual_um[$i] | fabs) | add / length | r))",
  "feasible rigs, measured residual |x|,|y|,|z| max: \([0,1,2] | map(. as $i | $ok | map(.residual_um[$i] | fabs) | max | r))",
  (map(select(.feasible | not))[] | "seed \(.seed): \(.message)")
' "$OUT/fine.jsonl" | tee "$OUT/fine_summary.txt"

[[ "${TABLE_SEEDS}" -gt 0 ]] || exit 0
echo "== calibration errors vs hysteresis and mount play =="
printf "| hysteresis h | mount play ±µm | loop | re-projection mean ± SD µm | instruction mean ± SD µm |\n|---|---|---|---|---|\n" | tee "$OUT/calibration_table.md"
for h in 0 0.15 0.3; do
  for b in 0 0.3 1; do
    for loop in closed open; do
      flag=(); [[ $loop == open ]] && flag=(--open-loop)
      : > "$OUT/cal.jsonl"
      for s in $(seq 1 "$TABLE_SEEDS"); do
        d="$OUT/cal_${h}_${b}_${loop}_$s"
        "$BIN" setup --sim --seed "$s" --calibration-only --hysteresis "$h" --mount-play "$b" "${flag[@]}" "${EXTRA[@]}" --out "$d" > "$d.log" \
          || { echo "h $h b $b $loop seed $s: $(tail -1 "$d.log")"; continue; }
        jq -c '.calibration | {r: .reprojection_error_um, i: .instruction_error_um}' "$d/setup.json" >> "$OUT/cal.jsonl"
      done
      [[ -s "$OUT/cal.jsonl" ]] || { echo "| $h | $b | $loop | (all seeds failed) | |" | tee -a "$OUT/calibration_table.md"; continue; }
      jq -s -r --arg h "$h" --arg b "$b" --arg l "$loop" '
        def r: (. * 100 | round) / 100;
        "| \($h) | \($b) | \($l) | \(map(.r.mean) | add / length | r) ± \(map(.r.sd) | add / length | r) | \(map(.i.mean) | add / length | r) ± \(map(.i.sd) | add / length | r) |"
      ' "$OUT/cal.jsonl" | tee -a "$OUT/calibration_table.md"
    done
  done
done
