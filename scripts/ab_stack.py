#!/usr/bin/env python3
"""Whole-process A/B timing of `allfocus stack` builds, alternately.

    scripts/ab_stack.py STACK ROUNDS BIN...

Runs `BIN stack STACK --out TMP --backend cpu` for every BIN in turn, ROUNDS
times, so that the load of the shared machine weighs on all builds alike, and
prints the median and minimum wall time of each (process spawn included,
about 1 ms here). STACK is anything `allfocus stack` takes: a folder of
frames or an `allfocus simulate` folder.
"""
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

stack, rounds, bins = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
times = {b: [] for b in bins}
with tempfile.TemporaryDirectory() as tmp:
    out = os.path.join(tmp, "out")
    for _ in range(rounds):
        for b in bins:
            shutil.rmtree(out, ignore_errors=True)
            t = time.perf_counter()
            subprocess.run([b, "stack", stack, "--out", out, "--backend", "cpu"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
            times[b].append(time.perf_counter() - t)
for b in bins:
    v = times[b]
    print(f"{b}: median {statistics.median(v) * 1e3:.1f} ms, min {min(v) * 1e3:.1f} ms")
