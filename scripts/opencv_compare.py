#!/usr/bin/env python3
"""Times allfocus::vision against OpenCV on the same images and checks that
the results agree (docs/performance.md, "Vision vs OpenCV").

    python3 -m venv /tmp/cvenv && /tmp/cvenv/bin/pip install opencv-python-headless numpy
    cargo build --release --example vision_bench
    /tmp/cvenv/bin/python scripts/opencv_compare.py [--out DIR] [--repeats N]

It writes DIR/ncc_image.png (a 1024² blurred-noise texture with noise),
DIR/ncc_template.png (a 32² crop of it), DIR/circles.png (1024², discs of
known centre and radius, one cut by the border, with noise) and
DIR/components.png (1024² binary blobs), times cv2.matchTemplate
(TM_CCOEFF_NORMED), cv2.HoughCircles (HOUGH_GRADIENT) and
cv2.connectedComponentsWithStats on them, runs
target/release/examples/vision_bench on the same files, and prints the
medians, the ratios and the agreement as JSON and as a Markdown table.
CI does not run it.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import cv2
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def median_ms(fn, repeats):
    fn()
    t = []
    for _ in range(repeats):
        s = time.perf_counter()
        fn()
        t.append((time.perf_counter() - s) * 1e3)
    return float(np.median(t))


def make_images(out):
    rng = np.random.default_rng(7)
    noise = rng.integers(0, 256, (1024, 1024), dtype=np.uint8)
    tex = cv2.GaussianBlur(noise, (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    tpl_at = (613, 287)
    tpl = tex[tpl_at[1]:tpl_at[1] + 32, tpl_at[0]:tpl_at[0] + 32].copy()
    img = np.clip(tex.astype(np.float64) + rng.normal(0, 3, tex.shape), 0, 255).astype(np.uint8)
    cv2.imwrite(os.path.join(out, "ncc_image.png"), img)
    cv2.imwrite(os.path.join(out, "ncc_template.png"), tpl)

    # Discs on a shaded background: centres and radii known, one cut by the
    # left border, dark and bright ones.
    yy, xx = np.mgrid[0:1024, 0:1024]
    back = 150 + 20 * (xx / 1024.0) - 10 * (yy / 1024.0)
    img = back.copy()
    circles = [(25.0, 500.0, 40.0)]
    while len(circles) < 12:
        r = float(rng.uniform(15, 70))
        cx, cy = rng.uniform(r + 5, 1024 - r - 5, 2)
        if all(np.hypot(cx - a, cy - b) > r + c + 15 for a, b, c in circles):
            circles.append((float(cx), float(cy), r))
    for i, (cx, cy, r) in enumerate(circles):
        # 4×4 supersampled coverage for an anti-aliased edge.
        cov = np.zeros_like(img)
        for sy in range(4):
            for sx in range(4):
                d = np.hypot(xx - 0.375 + 0.25 * sx - cx, yy - 0.375 + 0.25 * sy - cy)
                cov += (d <= r) / 16.0
        v = 60.0 if i % 2 == 0 else 235.0
        img = img * (1 - cov) + v * cov
    img = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    cv2.imwrite(os.path.join(out, "circles.png"), img)

    blobs = cv2.GaussianBlur(rng.integers(0, 256, (1024, 1024), dtype=np.uint8), (0, 0), 4.0)
    binary = np.where(blobs > 133, 255, 0).astype(np.uint8)
    cv2.imwrite(os.path.join(out, "components.png"), binary)

    params = {"min_radius": 10.0, "max_radius": 80.0, "min_dist": 20.0,
              "template_at": tpl_at, "circles": circles}
    with open(os.path.join(out, "params.json"), "w") as f:
        json.dump(params, f)
    return params


def match_circles(found, truth, tol):
    """For each true circle, the nearest found one within tol px of centre."""
    res = []
    for cx, cy, r in truth:
        best = None
        for c in found:
            d = float(np.hypot(c[0] - cx, c[1] - cy))
            if d <= tol and (best is None or d < best[0]):
                best = (d, abs(c[2] - r))
        res.append(best)
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/vision_cmp")
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--threads", type=int, default=0, help="0: OpenCV's default")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    if a.threads:
        cv2.setNumThreads(a.threads)
    p = make_images(a.out)
    rd = lambda n: cv2.imread(os.path.join(a.out, n), cv2.IMREAD_GRAYSCALE)
    img, tpl, cimg, bimg = rd("ncc_image.png"), rd("ncc_template.png"), rd("circles.png"), rd("components.png")

    cv = {"threads": cv2.getNumThreads(), "version": cv2.__version__}
    res = None

    def ncc():
        nonlocal res
        res = cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED)
    cv["ncc_ms"] = median_ms(ncc, a.repeats)
    _, score, _, loc = cv2.minMaxLoc(res)
    cv["ncc_best"], cv["ncc_score"] = list(loc), float(score)

    circ = None

    def hough():
        nonlocal circ
        # OpenCV's Canny does not smooth; the usual blur first, timed too.
        b = cv2.GaussianBlur(cimg, (0, 0), 1.4)
        circ = cv2.HoughCircles(b, cv2.HOUGH_GRADIENT, dp=1, minDist=p["min_dist"], param1=100,
                                param2=30, minRadius=int(p["min_radius"]), maxRadius=int(p["max_radius"]))
    cv["hough_ms"] = median_ms(hough, a.repeats)
    cv["circles"] = [] if circ is None else circ[0].tolist()

    cc = None

    def comps():
        nonlocal cc
        cc = cv2.connectedComponentsWithStats(bimg, connectivity=8)
    cv["components_ms"] = median_ms(comps, a.repeats)
    n, _, stats, _ = cc
    cv["components_count"] = int(n - 1)
    cv_areas = sorted(int(s) for s in stats[1:, cv2.CC_STAT_AREA])

    exe = os.path.join(ROOT, "target", "release", "examples", "vision_bench")
    ours = json.loads(subprocess.run([exe, a.out, str(a.repeats)], check=True,
                                     capture_output=True, text=True).stdout)

    truth = p["circles"]
    ours_c = match_circles(ours["hough"]["circles"], truth, 3.0)
    cv_c = match_circles(cv["circles"], truth, 3.0)
    agree = {
        "ncc_same_best": ours["ncc"]["best"] == cv["ncc_best"],
        "ncc_best": ours["ncc"]["best"],
        "ncc_template_at": p["template_at"],
        "ncc_score_diff": abs(ours["ncc"]["score"] - cv["ncc_score"]),
        "circles_truth": len(truth),
        "circles_found_ours": len(ours["hough"]["circles"]),
        "circles_found_opencv": len(cv["circles"]),
        "circles_matched_ours": sum(c is not None for c in ours_c),
        "circles_matched_opencv": sum(c is not None for c in cv_c),
        "ours_max_center_err": max((c[0] for c in ours_c if c), default=None),
        "ours_max_radius_err": max((c[1] for c in ours_c if c), default=None),
        "opencv_max_center_err": max((c[0] for c in cv_c if c), default=None),
        "opencv_max_radius_err": max((c[1] for c in cv_c if c), default=None),
        "components_same_count": ours["components"]["count"] == cv["components_count"],
        "components_same_areas": ours["components"]["areas"] == cv_areas,
        "components_count": cv["components_count"],
    }
    # Ours vs OpenCV's circles directly.
    pair = match_circles(ours["hough"]["circles"], [tuple(c) for c in cv["circles"]], 3.0)
    agree["ours_vs_opencv_max_center_diff"] = max((c[0] for c in pair if c), default=None)
    agree["ours_vs_opencv_max_radius_diff"] = max((c[1] for c in pair if c), default=None)
    report = {"opencv": {k: v for k, v in cv.items() if k != "circles"}, "ours": ours, "agreement": agree}
    print(json.dumps(report, indent=1, default=str))

    rows = [("NCC 1024², 32² template", cv["ncc_ms"], ours["ncc"]["median_ms"],
             f"best ({ours['ncc']['best'][0]}, {ours['ncc']['best'][1]}) both: {agree['ncc_same_best']}, "
             f"score diff {agree['ncc_score_diff']:.1e}"),
            ("Hough circles 1024²", cv["hough_ms"], ours["hough"]["median_ms"],
             f"of {len(truth)} true: ours {agree['circles_matched_ours']} (centre ≤ "
             f"{agree['ours_max_center_err'] or 0:.2f} px, radius ≤ {agree['ours_max_radius_err'] or 0:.2f} px), "
             f"OpenCV {agree['circles_matched_opencv']} (≤ {agree['opencv_max_center_err'] or 0:.2f}, "
             f"≤ {agree['opencv_max_radius_err'] or 0:.2f})"),
            ("Components + stats 1024²", cv["components_ms"], ours["components"]["median_ms"],
             f"{cv['components_count']} components, same count {agree['components_same_count']}, "
             f"same areas {agree['components_same_areas']}")]
    print()
    print(f"| operation | OpenCV {cv['version']} ({cv['threads']} threads), ms | allfocus ({ours['threads']} threads), ms | ours / OpenCV | agreement |")
    print("|---|---|---|---|---|")
    print(f"| (imageproc `match_template`, normalised CC, once) | | {ours['imageproc_match_template_ms']:.0f} | "
          f"{ours['imageproc_match_template_ms'] / cv['ncc_ms']:.0f}× | |")
    for name, c, o, ag in rows:
        print(f"| {name} | {c:.2f} | {o:.2f} | {o / c:.2f}× | {ag} |")
    ok = agree["ncc_same_best"] and agree["components_same_areas"]
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
