#!/usr/bin/env python3
"""`allfocus stack` builds against enfuse's focus-stacking recipe, in the same minutes.

    scripts/stack_vs_enfuse.py STACK ROUNDS 'BIN [ARGS]'...

Each round runs enfuse once on STACK's frame_*.png, then every BIN three
times (`BIN stack STACK --out TMP --backend cpu ARGS`; each 'BIN [ARGS]'
is split like a shell command line); with PAUSE=S in the environment each
run follows S seconds of idling (a lone run, as a user makes it, rather than
back-to-back ones whose memory is still warm); prints enfuse's
median and each build's median with its ratio to enfuse. Interleaving them
keeps the shared machine's load out of the ratios. Needs enfuse.
"""
import glob
import os
import shlex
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


pause = float(os.environ.get("PAUSE", "0"))


def run(cmd):
    time.sleep(pause)
    t = time.perf_counter()
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t


enfuse_times = []
times = [[] for _ in builds]  # by position: the same build may be given twice
with tempfile.TemporaryDirectory() as tmp:
    for _ in range(rounds):
        enfuse_times.append(run(["enfuse", "--exposure-weight=0", "--saturation-weight=0",
                                    "--contrast-weight=1", "--hard-mask", "-o", tmp + "/e.png"] + frames))
        for i, b in enumerate(builds):
            binary, *args = shlex.split(b)
            for _ in range(3):
                shutil.rmtree(tmp + "/out", ignore_errors=True)
                times[i].append(run([binary, "stack", stack, "--out", tmp + "/out", "--backend", "cpu"] + args))
enfuse = statistics.median(enfuse_times)
print(f"enfuse: median {enfuse * 1e3:.0f} ms")
for i, b in enumerate(builds):
    m = statistics.median(times[i])
    print(f"{b}: median {m * 1e3:.1f} ms, {enfuse / m:.1f}x faster than enfuse")
