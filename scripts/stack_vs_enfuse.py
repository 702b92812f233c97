#!/usr/bin/env python3
"""`allfocus stack` builds against enfuse's focus-stacking recipe, in the same minutes.

    scripts/stack_vs_enfuse.py STACK ROUNDS 'BIN [ARGS]'...

Each round runs enfuse once on STACK's frame_*.png, then every BIN three
times (`BIN stack STACK --out TMP --backend cpu ARGS`); prints enfuse's
median and each build's median with its ratio to enfuse. Interleaving them
keeps the shared machine's load out of the ratios. Needs enfuse.
"""
import glob
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

stack, rounds, builds = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
frames = sorted(glob.glob(stack + "/frame_*.png"))
if not frames:
    sys.exit(f"no frame_*.png in {stack}")


def run(cmd):
    t = time.perf_counter()
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t


times = {b: [] for b in ["enfuse"] + builds}
with tempfile.TemporaryDirectory() as tmp:
    for _ in range(rounds):
        times["enfuse"].append(run(["enfuse", "--exposure-weight=0", "--saturation-weight=0",
                                    "--contrast-weight=1", "--hard-mask", "-o", tmp + "/e.png"] + frames))
        for b in builds:
            binary, *args = b.split()
            for _ in range(3):
                shutil.rmtree(tmp + "/out", ignore_errors=True)
                times[b].append(run([binary, "stack", stack, "--out", tmp + "/out", "--backend", "cpu"] + args))
enfuse = statistics.median(times["enfuse"])
print(f"enfuse: median {enfuse * 1e3:.0f} ms")
for b in builds:
    m = statistics.median(times[b])
    print(f"{b}: median {m * 1e3:.1f} ms, {enfuse / m:.1f}x faster than enfuse")
