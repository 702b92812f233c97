#!/usr/bin/env python3
"""How well per-pixel scores rank the depth error (docs/accuracy.md, "Beyond
the focus curve"): the RMSE over all mask pixels divided by the RMSE over the
50 % the score ranks highest, for the confidence map and for agreement with
the neighbours, -|d - box_R(d)|, a local plane fit and the local RMS of that
deviation; and the RMSE of the depth map smoothed over (2R+1)². Last, two
rankings that know the truth, as bounds: the error itself and the slope of
the true surface; and the RMSE by quarter of that slope and by tenth of a
plane.

    allfocus simulate --scene surface --frame 2 --size 512x512 --seed 1 --out SIM
    allfocus stack SIM --out OUT --backend cpu [--area-radius 2]
    scripts/confidence_neighbourhood.py SIM OUT

Needs numpy, tifffile and Pillow (e.g. a venv: pip install numpy tifffile pillow).
"""
import sys

import numpy as np
import tifffile
from PIL import Image

sim, out = sys.argv[1], sys.argv[2]
truth = tifffile.imread(f"{sim}/truth_depth.tif").astype(np.float64)
mask = np.array(Image.open(f"{sim}/truth_mask.png")) > 127
d = tifffile.imread(f"{out}/depth.tif").astype(np.float64)
conf = tifffile.imread(f"{out}/confidence.tif").astype(np.float64)
err = (d - truth)[mask]
rmse = np.sqrt((err**2).mean())


def box(a, r):
    """Mean over a (2r+1)² window, edges mirrored, by summed-area tables."""
    p = np.pad(a, r, mode="reflect").cumsum(0).cumsum(1)
    p = np.pad(p, ((1, 0), (1, 0)))
    n = 2 * r + 1
    return (p[n:, n:] - p[:-n, n:] - p[n:, :-n] + p[:-n, :-n]) / n**2


def ratio(score):
    s = score[mask]
    top = np.argsort(-s, kind="stable")[: len(s) // 2]
    return rmse / np.sqrt((err[top] ** 2).mean())


h, w = d.shape
yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)


def plane_fit(r):
    m, mx, my = box(d, r), box(xx, r), box(yy, r)
    bx = (box(d * xx, r) - m * mx) / (box(xx * xx, r) - mx**2)
    by = (box(d * yy, r) - m * my) / (box(yy * yy, r) - my**2)
    return m + bx * (xx - mx) + by * (yy - my)


print(f"RMSE over the mask {rmse:.4f} µm; ratio all / top 50 %:")
print(f"  confidence map        {ratio(conf):.2f}")
for r in (3, 5, 7, 10, 15):
    dev = d - box(d, r)
    print(
        f"  R = {r:2}: -|d - box|  {ratio(-np.abs(dev)):.2f}, plane fit"
        f" {ratio(-np.abs(d - plane_fit(r))):.2f}, local RMS {ratio(-box(dev**2, 2)):.2f};"
        f" smoothed depth RMSE {np.sqrt(((box(d, r) - truth)[mask] ** 2).mean()):.4f} µm"
    )

# Bounds from rankings that know the truth: the error itself (no ranking can
# do better) and the slope of the true surface.
gy, gx = np.gradient(truth)
print(
    f"  knowing the truth: -|error| {ratio(-np.abs(d - truth)):.2f} (the bound),"
    f" -slope of the true surface {ratio(-np.hypot(gx, gy)):.2f}"
)

# What the error follows: the RMSE by quarter of the true slope, and by tenth
# of a plane of the estimated depth (a refinement S-curve would show here).
slope = np.hypot(gx, gy)[mask]
edges = np.quantile(slope, [0, 0.25, 0.5, 0.75, 1])
quarters = [
    np.sqrt((err[(slope >= lo) & (slope <= hi)] ** 2).mean()) for lo, hi in zip(edges, edges[1:])
]
print("  RMSE by quarter of the true slope, flattest first:", " ".join(f"{q:.4f}" for q in quarters))
truth_json = __import__("json").load(open(f"{sim}/truth.json"))
step = truth_json["swing_um"] / truth_json["planes"]
k = (d[mask] - truth_json["plane_z_um"][0]) / step
tenth = np.clip(((k - np.round(k)) + 0.5) * 10, 0, 9.999).astype(int)
tenths = [np.sqrt((err[tenth == t] ** 2).mean()) for t in range(10)]
print("  RMSE by tenth of a plane (-0.5 to 0.5):", " ".join(f"{t:.4f}" for t in tenths))
