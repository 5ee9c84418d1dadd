"""Benchmark: per-stage time per pair of the image pipeline vs an OpenCV pipeline.

Synthetic urban UAV pairs (exact depth maps given) at 800x600 and 1600x1200. Our stages:
features (kornia SIFT, both images), matching (ratio + mutual NN), clustering (depth sampling,
DBSCAN, packing) and fit (the batched per-cluster robust fit). OpenCV: cv2.SIFT on both images,
brute-force kNN + ratio test, and one cv2.findHomography(RANSAC). Prints a table with the ratio
of our time to OpenCV's per stage and writes JSON.

    python benchmarks/bench_pipeline.py [--repeats 3] [--num-features 4000] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings

import numpy as np
import torch

import depthguided_torch as dg
from depthguided_torch.evaluation.synthetic import render_pair


def _ours(matcher, i0, i1, d0, d1, repeats):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        matcher(i0, i1, d0, d1)  # warm-up
        runs = [matcher(i0, i1, d0, d1) for _ in range(repeats)]
    stages = runs[0].timings.keys()
    med = {k: statistics.median(r.timings[k] for r in runs) * 1000 for k in stages}
    return med, int(runs[-1].mask.sum()), int(runs[-1].inliers.sum())


def _opencv(img0, img1, num_features, repeats):
    import cv2

    g0 = cv2.cvtColor((img0 * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    g1 = cv2.cvtColor((img1 * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=num_features)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    times = {"features": [], "matching": [], "fit": []}
    for _ in range(repeats + 1):
        t = time.perf_counter()
        k0, des0 = sift.detectAndCompute(g0, None)
        k1, des1 = sift.detectAndCompute(g1, None)
        t1 = time.perf_counter()
        knn = bf.knnMatch(des0, des1, k=2)
        good = [m for m, n in (p for p in knn if len(p) == 2) if m.distance < 0.8 * n.distance]
        t2 = time.perf_counter()
        p0 = np.float32([k0[m.queryIdx].pt for m in good])
        p1 = np.float32([k1[m.trainIdx].pt for m in good])
        _, mask = cv2.findHomography(p0, p1, cv2.RANSAC, 3.0)
        t3 = time.perf_counter()
        for k, v in (("features", t1 - t), ("matching", t2 - t1), ("fit", t3 - t2)):
            times[k].append(v)
    med = {k: statistics.median(v[1:]) * 1000 for k, v in times.items()}
    return med, len(good), int(mask.sum()) if mask is not None else 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--num-features", type=int, default=4000)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", default="800x600,1600x1200")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_pipeline.json"))
    args = ap.parse_args(argv)
    import cv2

    device = torch.device(args.device)
    matcher = dg.DepthGuidedMatcher(num_features=args.num_features, filter=dg.DepthGuidedFilter(seed=0), device=device)
    rows = []
    print(f"{'size':>10} | {'stage':>10} | {'ours ms':>9} | {'OpenCV ms':>9} | {'ours/OpenCV':>11}")
    print("-" * 62)
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        pair = render_pair(seed=1, size=(w, h))
        to_t = lambda im: torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).float().to(device)
        i0, i1 = to_t(pair.image0), to_t(pair.image1)
        d0, d1 = torch.from_numpy(pair.depth0).to(device), torch.from_numpy(pair.depth1).to(device)
        ours, n_put, n_kept = _ours(matcher, i0, i1, d0, d1, args.repeats)
        cv, cv_put, cv_kept = _opencv(pair.image0, pair.image1, args.num_features, args.repeats)
        total_ours = sum(ours[k] for k in ("features", "matching", "clustering", "fit"))
        total_cv = sum(cv.values())
        stage_rows = [
            ("features", ours["features"], cv["features"]),
            ("matching", ours["matching"], cv["matching"]),
            ("clustering", ours["clustering"], None),
            ("fit", ours["fit"], cv["fit"]),
            ("total", total_ours, total_cv),
        ]
        for stage, o, c in stage_rows:
            ratio = o / c if c else float("nan")
            print(f"{size:>10} | {stage:>10} | {o:9.1f} | {('-' if c is None else f'{c:9.1f}'):>9} | {ratio:11.2f}")
        rows.append({"size": [w, h], "ours_ms": ours, "opencv_ms": cv, "ours_total_ms": total_ours, "opencv_total_ms": total_cv,
                     "ours_putative": n_put, "ours_kept": n_kept, "opencv_putative": cv_put, "opencv_kept": cv_kept})
    meta = {"torch": torch.__version__, "opencv": cv2.__version__, "device": str(device), "threads": torch.get_num_threads(),
            "machine": platform.machine(), "repeats": args.repeats, "num_features": args.num_features,
            "command": "python benchmarks/bench_pipeline.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "results": rows}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
