"""docs/python.md's figure: `allfocus.stack` on a (30, 512, 512) uint8 array
(median of repeated runs), its peak memory, and the sizes to compare with.

    python python/bench/figure.py            # time and memory
    cargo run --release --example stack_frames_time -- 30 512 15   # the Rust library

The frames are allfocus.simulate("surface", 1, width=512, height=512,
frame=1): the same as the Rust example's.
"""

import json
import resource
import subprocess
import sys
import time

import numpy as np

import allfocus

MEMORY = r"""
import resource, sys, numpy as np, allfocus
frames = np.load(sys.argv[1])
# Warm the pool and the library, so that the peak is the call's.
allfocus.stack(frames[:, :64, :64], backend="cpu")
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
# The peak resident size reset (Linux: clear_refs 5), then the call's peak
# above the resident size before it.
open("/proc/self/clear_refs", "w").write("5")
before = status("VmRSS:")
r = allfocus.stack(frames, backend="cpu")
after = status("VmHWM:")
print(after - before)
"""


def main(runs: int = 15) -> None:
    frames, _ = allfocus.simulate("surface", 1, width=512, height=512, frame=1)
    assert frames.shape == (30, 512, 512)
    allfocus.stack(frames, backend="cpu")
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        r = allfocus.stack(frames, backend="cpu")
        times.append(time.perf_counter() - t)
    times.sort()
    print(f"allfocus.stack (30, 512, 512) uint8: median {times[runs // 2] * 1e3:.2f} ms"
          f" (min {times[0] * 1e3:.2f}, {runs} runs)")
    outputs = sum(a.nbytes for a in (r.aif, r.index, r.height, r.peak, r.depth_um,
                                     r.depth_raw_um, r.confidence, r.mask))
    import tempfile, os
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "frames.npy")
        np.save(path, frames)
        grown = int(subprocess.run([sys.executable, "-c", MEMORY, path], check=True,
                                   capture_output=True, text=True).stdout)
    print(json.dumps({"input_bytes": frames.nbytes, "output_bytes": outputs,
                      "peak_rss_growth_bytes": grown}))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 15)
