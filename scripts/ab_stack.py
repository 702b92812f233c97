#!/usr/bin/env python3
"""Whole-process A/B timing of `allfocus stack` builds, alternately.

    scripts/ab_stack.py STACK ROUNDS VARIANT...

VARIANT is a binary, optionally followed by `;` and environment settings
separated by `|`, e.g. `target/release/allfocus;_RJEM_MALLOC_CONF=thp:never`
(the same build with the huge pages off). Runs `BIN stack STACK --out TMP
--backend cpu` (plus the words of $EXTRA, e.g. EXTRA="--area-radius 2") for
every variant in turn, ROUNDS times, so that the load of the shared machine
weighs on all alike (with PAUSE=S in the environment, each run follows S
seconds of idling: a lone run, as a user makes it, rather than back-to-back
ones whose memory is still warm), and prints for each the median, quartiles and minimum
wall time (process spawn included, about 1 ms here) and the median CPU time
(user + system, from wait4). STACK is anything `allfocus stack` takes: a
folder of frames or an `allfocus simulate` folder.
"""
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

stack, rounds, variants = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
extra = os.environ.get("EXTRA", "").split()
pause = float(os.environ.get("PAUSE", "0"))
# By position, so that the same variant may be given twice (an A/A run).
wall = [[] for _ in variants]
cpu = [[] for _ in variants]
with tempfile.TemporaryDirectory() as tmp:
    out = os.path.join(tmp, "out")
    for _ in range(rounds):
        for i, v in enumerate(variants):
            binary, _, settings = v.partition(";")
            env = dict(os.environ)
            for kv in filter(None, settings.split("|")):
                key, value = kv.split("=", 1)
                env[key] = value
            shutil.rmtree(out, ignore_errors=True)
            time.sleep(pause)
            t = time.perf_counter()
            p = subprocess.Popen([binary, "stack", stack, "--out", out, "--backend", "cpu"] + extra,
                                 env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            _, status, usage = os.wait4(p.pid, 0)
            p.returncode = os.waitstatus_to_exitcode(status)
            wall[i].append(time.perf_counter() - t)
            cpu[i].append(usage.ru_utime + usage.ru_stime)
            if p.returncode != 0:
                sys.exit(f"{v}: allfocus stack failed")
for i, v in enumerate(variants):
    w = wall[i]
    q = statistics.quantiles(w, n=4) if len(w) > 1 else [w[0]] * 3
    print(f"{v}: median {statistics.median(w) * 1e3:.1f} ms (q1 {q[0] * 1e3:.1f}, q3 {q[2] * 1e3:.1f}), "
          f"min {min(w) * 1e3:.1f} ms, CPU median {statistics.median(cpu[i]) * 1e3:.1f} ms")
