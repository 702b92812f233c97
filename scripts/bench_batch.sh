#!/usr/bin/env bash
# Figures of `allfocus batch` (docs/batch.md, "Figures"): wall time of a batch
# of STACKS stacks against the per-stack work of `allfocus stack`, against
# enfuse's focus-stacking recipe, and peak memory with 10 vs STACKS stacks.
#
#   scripts/bench_batch.sh [WORKDIR]      (default /tmp/allfocus-bench-batch)
#
# Environment: STACKS (200), PLANES (30), RUNS (3, medians are reported),
# ENFUSE_STACKS (10: enfuse is timed on that many stacks and extrapolated).
# Needs: a release build (cargo build --release), python3 with Pillow (to
# make 512x512 frames from the demo's 512x384 ones), GNU time
# (/usr/bin/time), and enfuse for the comparison (skipped when missing).
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
bin=${ALLFOCUS:-$root/target/release/allfocus}
work=${1:-/tmp/allfocus-bench-batch}
stacks=${STACKS:-200}
planes=${PLANES:-30}
runs=${RUNS:-3}
enfuse_stacks=${ENFUSE_STACKS:-10}
cores=$(nproc)
[ -x "$bin" ] || { echo "build first: cargo build --release" >&2; exit 1; }
mkdir -p "$work"
cd "$work"

median() { sort -g | awk '{v[NR] = $1} END {print (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2}'; }

# --- Test data: the frames of one `allfocus demo` run (the first 60, in name
# order), cut or padded (rows and columns mirrored) to 512x512, then STACKS
# folders of PLANES hard-linked frames, stack i starting at frame
# i mod (pool - PLANES + 1), so neighbouring stacks differ.
if [ ! -f pool/.done ]; then
    rm -rf demo pool
    "$bin" demo --out demo --backend cpu >/dev/null
    mkdir -p pool
    python3 - demo/frames pool <<'PY'
import glob, sys
from PIL import Image, ImageOps
src, dst = sys.argv[1], sys.argv[2]
files = sorted(glob.glob(src + "/*.png"))[:60]
for k, f in enumerate(files):
    im = Image.open(f)
    while im.width < 512 or im.height < 512:
        big = Image.new(im.mode, (2 * im.width, 2 * im.height))
        big.paste(im, (0, 0))
        big.paste(ImageOps.mirror(im), (im.width, 0))
        big.paste(ImageOps.flip(im), (0, im.height))
        big.paste(ImageOps.flip(ImageOps.mirror(im)), (im.width, im.height))
        im = big
    im.crop((0, 0, 512, 512)).save(f"{dst}/plane_{k:03d}.png")
print(f"{len(files)} frames of mode {im.mode}", file=sys.stderr)
PY
    touch pool/.done
fi
pool=$(ls pool/*.png | wc -l)
[ "$pool" -ge "$planes" ] || { echo "the demo gave $pool frames, fewer than PLANES=$planes" >&2; exit 1; }
mode=$(python3 -c "from PIL import Image; print(Image.open('pool/plane_000.png').mode)")
make_root() { # DIR COUNT
    [ -f "$1/.done" ] && return
    rm -rf "$1"
    for ((i = 0; i < $2; i++)); do
        d=$(printf '%s/s%03d' "$1" "$i")
        mkdir -p "$d"
        o=$((i % (pool - planes + 1)))
        for ((k = 0; k < planes; k++)); do
            ln pool/$(printf 'plane_%03d.png' $((o + k))) "$d/$(printf 'plane_%03d.png' "$k")"
        done
    done
    touch "$1/.done"
}
make_root stacks "$stacks"
make_root stacks10 10
cat stacks/*/*.png >/dev/null # warm the page cache

# Each round runs every measurement once, so that the load of other work on
# the machine weighs on all of them alike; medians over RUNS rounds.

# Per-stack work: the CPU time (user + system) of `allfocus stack` on one
# rayon thread (RAYON_NUM_THREADS=1), one process per stack, summed over the
# stacks: the whole process (start, decode, setup, compute, encode, exit).
# (The summary's decode_s is the time the stacker waited for frames: the
# frames are decoded ahead on the pool, overlapping the rest, so it is no
# measure of the decoding work.)
stack_work() {
    rm -rf base
    python3 - "$bin" <<'PY'
import glob, os, resource, subprocess, sys
env = dict(os.environ, RAYON_NUM_THREADS="1")
before = resource.getrusage(resource.RUSAGE_CHILDREN)
for d in sorted(glob.glob("stacks/s*")):
    out = "base/" + os.path.basename(d)
    subprocess.run([sys.argv[1], "stack", d, "--out", out, "--backend", "cpu"],
                   stdout=subprocess.DEVNULL, env=env, check=True)
after = resource.getrusage(resource.RUSAGE_CHILDREN)
cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
print(f"{cpu:.3f}")
PY
}

# The batch as a whole process: "wall_s max_rss_kib cpu_percent".
time_batch() {
    rm -rf out
    /usr/bin/time -f '%e %M %P' -o time.txt "$bin" batch "$1" --out out --backend cpu >/dev/null
    cat time.txt
}

# enfuse's focus-stacking recipe on the first ENFUSE_STACKS stacks, one
# after the other, extrapolated to STACKS.
time_enfuse() {
    rm -rf enf && mkdir enf
    local t0 t1
    t0=$(date +%s.%N)
    for ((i = 0; i < enfuse_stacks; i++)); do
        d=$(printf 'stacks/s%03d' "$i")
        enfuse --exposure-weight=0 --saturation-weight=0 --contrast-weight=1 --hard-mask \
            -o "enf/$i.tif" "$d"/*.png >/dev/null 2>&1
    done
    t1=$(date +%s.%N)
    echo "($t1 - $t0) * $stacks / $enfuse_stacks" | bc -l | xargs printf '%.1f'
}

have_enfuse=$(command -v enfuse >/dev/null && echo 1 || true)
work_s=() wall=() ratio=() rss=() rss10=() en=()
for ((r = 0; r < runs; r++)); do
    work_s+=("$(stack_work)")
    read -r w m p < <(time_batch stacks)
    wall+=("$w")
    ratio+=("$(echo "$w * $cores / ${work_s[-1]}" | bc -l | xargs printf '%.3f')")
    rss+=("$m")
    read -r _ m _ < <(time_batch stacks10)
    rss10+=("$m")
    [ -n "$have_enfuse" ] && en+=("$(time_enfuse)")
    echo "round $((r + 1)): work ${work_s[-1]} s, batch ${wall[-1]} s at $p CPU (ratio ${ratio[-1]}), rss ${rss[-1]} / ${rss10[-1]} KiB${have_enfuse:+, enfuse ${en[-1]} s}; load $(cut -d' ' -f1-3 /proc/loadavg)" >&2
done
work_med=$(printf '%s\n' "${work_s[@]}" | median)
wall_med=$(printf '%s\n' "${wall[@]}" | median)
ratio_med=$(printf '%s\n' "${ratio[@]}" | median)
rss_med=$(printf '%s\n' "${rss[@]}" | median)
rss10_med=$(printf '%s\n' "${rss10[@]}" | median)
enfuse_med=
[ -n "$have_enfuse" ] && enfuse_med=$(printf '%s\n' "${en[@]}" | median)

{
    echo "allfocus batch figures: $stacks stacks of $planes x 512x512 PNG (mode $mode), $cores cores, medians of $runs runs"
    echo "per-stack work (CPU time of allfocus stack, 1 thread, whole process), summed: ${work_s[*]} -> $work_med s"
    echo "ideal batch wall = work / $cores cores: $(echo "$work_med / $cores" | bc -l | xargs printf '%.2f') s"
    echo "allfocus batch wall (whole process): ${wall[*]} -> $wall_med s"
    echo "batch wall / ideal, per round: ${ratio[*]} -> median ${ratio_med}x (target <= 1.2)"
    if [ -n "$enfuse_med" ]; then
        echo "enfuse ($enfuse_stacks stacks, extrapolated to $stacks): ${en[*]} -> $enfuse_med s, batch is $(echo "$enfuse_med / $wall_med" | bc -l | xargs printf '%.1f')x faster (target >= 20)"
    fi
    echo "peak RSS: 10 stacks ${rss10[*]} -> $rss10_med KiB; $stacks stacks ${rss[*]} -> $rss_med KiB; ratio $(echo "$rss_med / $rss10_med" | bc -l | xargs printf '%.2f') (target <= 1.2)"
} | tee results.txt
