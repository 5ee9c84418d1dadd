"""Benchmark: strategy="epipolar_local" (MAGSAC++ and RANSAC) vs OpenCV's F-MAGSAC++ check, with
strategy="paper" for reference (issue 13).

Cases, each timed in the same run as OpenCV's ``cv2.findFundamentalMat(..., USAC_MAGSAC, 1.5,
0.999, 2000)`` on the same matches (one call per pair, a loop for batches):

- ``motorcycle``: the Middlebury Motorcycle pair (kornia-SIFT matches labelled by disparity, the
  ground-truth depth maps), optional (``--no-motorcycle``);
- ``stereo-1k/5k/20k``: a random rigid 3D scene (slanted background and box-shaped foreground
  objects) seen by two cameras, per-point depth of both views, 30 % outliers (matched to another
  scene point), 0.5 px noise;
- ``ragged-32``: 32 such pairs of 100-2000 matches, in one padded call vs one call per pair;
- ``batch-BxN`` (``--batch B``, ``--batch-matches N``; off by default, the GPU check runs
  64x2000, issue 13's GPU goal of 1 ms per pair): B pairs of N matches in one call vs one each.

Times are medians over ``--repeats`` (interleaved: every repeat runs every contender once);
ratios are ours / OpenCV (and one call / one call each for the ragged batch). Recall and
precision against the true matches show that speed is not bought with quality.

    python benchmarks/bench_strategies.py [--repeats 5] [--device cpu] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import torch

import depthguided_torch as dg
from depthguided_torch.core import kdtree

CONTENDERS = ("el-magsac++", "el-ransac", "paper-magsac++")


def stereo_pair(n, outliers=0.3, seed=0, width=800, height=600, noise=0.5):
    """Random stereo-like pair: ``kpts0/1 (n, 2)``, per-point depth ``depth0/1 (n,)``, ``truth (n,)``."""
    rng = np.random.default_rng(seed)
    f = 0.9 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    n_true = round(n * (1 - outliers))
    m = int(n * 2.5) + 100
    u, v = rng.uniform(0, width, m), rng.uniform(0, height, m)
    z = 30 + 10 * (u / width) - 6 * (v / height)  # slanted background
    for _ in range(4):  # foreground boxes
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        w, h = rng.uniform(80, 250, 2)
        zb = rng.uniform(6, 18)
        inside = (abs(u - cx) < w / 2) & (abs(v - cy) < h / 2)
        z = np.where(inside, np.minimum(z, zb + 0.01 * (u - cx)), z)
    X = (np.linalg.inv(K) @ np.stack([u, v, np.ones(m)])) * z
    a = np.deg2rad(rng.uniform(-4, 4, 2))
    Rx = np.array([[1, 0, 0], [0, np.cos(a[0]), -np.sin(a[0])], [0, np.sin(a[0]), np.cos(a[0])]])
    Ry = np.array([[np.cos(a[1]), 0, np.sin(a[1])], [0, 1, 0], [-np.sin(a[1]), 0, np.cos(a[1])]])
    t = np.array([rng.uniform(-2.5, -1.0), rng.uniform(-0.3, 0.3), rng.uniform(-0.5, 0.5)])
    X1 = Rx @ Ry @ X + t[:, None]
    p1 = K @ X1
    u1, v1 = p1[0] / p1[2], p1[1] / p1[2]
    idx = np.flatnonzero((X1[2] > 0.5) & (u1 >= 0) & (u1 < width) & (v1 >= 0) & (v1 < height))
    rng.shuffle(idx)
    src = idx[:n]
    k0 = np.stack([u[src], v[src]], 1) + rng.normal(0, noise, (n, 2))
    k1 = np.stack([u1[src], v1[src]], 1) + rng.normal(0, noise, (n, 2))
    d0, d1 = z[src].copy(), X1[2, src].copy()
    other = idx[n : 2 * n - n_true]  # outliers: matched to another visible scene point
    k1[n_true:] = np.stack([u1[other], v1[other]], 1) + rng.normal(0, noise, (n - n_true, 2))
    d1[n_true:] = X1[2, other]
    truth = np.arange(n) < n_true
    perm = rng.permutation(n)
    return dict(kpts0=k0[perm].astype(np.float32), kpts1=k1[perm].astype(np.float32), depth0=d0[perm].astype(np.float32),
                depth1=d1[perm].astype(np.float32), truth=truth[perm])


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def _rp(pred, truth):
    pred, truth = np.asarray(pred, bool), np.asarray(truth, bool)
    tp = (pred & truth).sum()
    return float(tp / max(truth.sum(), 1)), float(tp / max(pred.sum(), 1))


def _conf(name):
    if name == "paper-magsac++":
        return dict(strategy="paper", method="magsac++", seed=0)
    return dict(strategy="epipolar_local", method=name[3:], seed=0)


def _interleaved(fns, repeats, device):
    """Median ms of every callable, each run once per repeat (after one warm-up each)."""
    outs = {k: f() for k, f in fns.items()}
    _sync(device)
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t = time.perf_counter()
            outs[k] = f()
            _sync(device)
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) * 1000 for k, v in times.items()}, outs


def _cv_f(k0, k1):
    import cv2

    if len(k0) < 8:
        return np.zeros(len(k0), bool)
    _, m = cv2.findFundamentalMat(k0, k1, cv2.USAC_MAGSAC, 1.5, 0.999, 2000)
    return np.zeros(len(k0), bool) if m is None else m[:, 0].astype(bool)


def single_case(name, pair, device, repeats, use_maps=False):
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(device)
    k0, k1 = t(pair["kpts0"]), t(pair["kpts1"])
    dkw = dict(depth0=t(pair["depth0"]), depth1=t(pair["depth1"])) if use_maps else dict(point_depth0=t(pair["depth0"]), point_depth1=t(pair["depth1"]))
    fns = {c: (lambda c=c: dg.depth_guided_filter(k0, k1, **dkw, **_conf(c)).inliers.cpu().numpy()) for c in CONTENDERS}
    fns["cv2-f-magsac"] = lambda: _cv_f(pair["kpts0"], pair["kpts1"])
    ms, outs = _interleaved(fns, repeats, device)
    rows = []
    for c in (*CONTENDERS, "cv2-f-magsac"):
        r, p = _rp(outs[c], pair["truth"])
        rows.append({"case": name, "matches": len(pair["kpts0"]), "pairs": 1, "method": c, "ms": ms[c],
                     "ratio_to_cv2": ms[c] / ms["cv2-f-magsac"], "recall": r, "precision": p})
    return rows


def ragged_pairs(count: int):
    """The ragged batch's stereo pairs: ``count`` pairs of 100-2000 matches (fixed seeds)."""
    sizes = np.random.default_rng(7).integers(100, 2001, count)
    return [stereo_pair(int(n), seed=100 + i) for i, n in enumerate(sizes)]


def padded_batch(pairs):
    """``(kpts0, kpts1, depth0, depth1, mask)`` of ``pairs``, padded to the largest: ``(B, N, 2)``,
    ``(B, N)`` and the ``(B, N)`` mask of the real rows."""
    B, N = len(pairs), max(len(p["kpts0"]) for p in pairs)
    k0, k1 = torch.zeros(B, N, 2), torch.zeros(B, N, 2)
    d0, d1 = torch.zeros(B, N), torch.zeros(B, N)
    mask = torch.zeros(B, N, dtype=torch.bool)
    for b, p in enumerate(pairs):
        n = len(p["kpts0"])
        k0[b, :n], k1[b, :n] = torch.from_numpy(p["kpts0"]), torch.from_numpy(p["kpts1"])
        d0[b, :n], d1[b, :n] = torch.from_numpy(p["depth0"]), torch.from_numpy(p["depth1"])
        mask[b, :n] = True
    return k0, k1, d0, d1, mask


def ragged_case(pairs, device, repeats, name=None):
    B = len(pairs)
    name = name or f"ragged-{B}"
    k0, k1, d0, d1, mask = (x.to(device) for x in padded_batch(pairs))
    per = [tuple(torch.from_numpy(p[k]).to(device) for k in ("kpts0", "kpts1", "depth0", "depth1")) for p in pairs]
    truth = np.concatenate([p["truth"] for p in pairs])
    fns = {}
    for c in CONTENDERS:
        fns[c + " one call"] = lambda c=c: np.concatenate([
            row[: len(p["kpts0"])] for row, p in zip(
                dg.depth_guided_filter(k0, k1, mask=mask, point_depth0=d0, point_depth1=d1, **_conf(c)).inliers.cpu().numpy(), pairs)])
        fns[c + " each"] = lambda c=c: np.concatenate([
            dg.depth_guided_filter(a, b, point_depth0=x, point_depth1=y, **_conf(c)).inliers.cpu().numpy() for a, b, x, y in per])
    fns["cv2-f-magsac each"] = lambda: np.concatenate([_cv_f(p["kpts0"], p["kpts1"]) for p in pairs])
    ms, outs = _interleaved(fns, repeats, device)
    rows = []
    total = int(sum(len(p["kpts0"]) for p in pairs))
    for c in (*CONTENDERS, "cv2-f-magsac"):
        for mode in (("one call", "each") if c != "cv2-f-magsac" else ("each",)):
            key = f"{c} {mode}"
            r, p = _rp(outs[key], truth)
            row = {"case": name, "matches": total, "pairs": B, "method": c, "mode": mode, "ms": ms[key],
                   "ms_per_pair": ms[key] / B, "ratio_to_cv2": ms[key] / ms["cv2-f-magsac each"], "recall": r, "precision": p}
            if mode == "one call":
                row["one_call_over_each"] = ms[key] / ms[f"{c} each"]
                row["same_masks_as_each"] = bool(np.array_equal(outs[key], outs[f"{c} each"]))
            rows.append(row)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (default: library defaults)")
    ap.add_argument("--sizes", default="1000,5000,20000")
    ap.add_argument("--ragged", type=int, default=32, help="pairs in the ragged batch (0: skip)")
    ap.add_argument("--batch", type=int, default=0, help="pairs of --batch-matches matches in one call (0: skip)")
    ap.add_argument("--batch-matches", type=int, default=2000)
    ap.add_argument("--no-motorcycle", action="store_true")
    ap.add_argument("--keep-freed-memory", action="store_true",
                    help="dg.keep_freed_memory() first (glibc keeps freed memory for reuse, as the CLI does)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_strategies.json"))
    args = ap.parse_args(argv)
    kept = dg.keep_freed_memory() if args.keep_freed_memory else False

    import cv2

    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    device = torch.device(args.device)
    rows = []
    header = f"{'case':>12} {'matches':>7} {'method':>16} {'mode':>8} | {'ms':>9} {'ms/pair':>8} {'/cv2':>7} {'1call/each':>10} | {'recall':>6} {'prec':>6}"
    print(header)
    print("-" * len(header))

    def show(new):
        for r in new:
            oe = f"{r['one_call_over_each']:10.2f}" if "one_call_over_each" in r else " " * 10
            print(f"{r['case']:>12} {r['matches']:>7} {r['method']:>16} {r.get('mode', ''):>8} | {r['ms']:9.1f} "
                  f"{r.get('ms_per_pair', r['ms']):8.1f} {r['ratio_to_cv2']:7.2f} {oe} | {r['recall']:6.3f} {r['precision']:6.3f}")
        rows.extend(new)

    if not args.no_motorcycle:
        try:
            from depthguided_torch.evaluation.datasets import motorcycle_pair

            p = motorcycle_pair()
            pair = dict(kpts0=np.asarray(p.kpts0, np.float32), kpts1=np.asarray(p.kpts1, np.float32),
                        depth0=np.asarray(p.depth0, np.float32), depth1=np.asarray(p.depth1, np.float32), truth=np.asarray(p.truth, bool))
            show(single_case("motorcycle", pair, device, args.repeats, use_maps=True))
        except Exception as e:  # optional case (needs the dataset and kornia)
            print(f"motorcycle skipped: {type(e).__name__}: {e}")
    for n in (int(v) for v in args.sizes.split(",") if v):
        show(single_case(f"stereo-{n // 1000}k" if n % 1000 == 0 else f"stereo-{n}", stereo_pair(n, seed=n), device,
                         args.repeats if n <= 5000 else max(1, args.repeats // 2)))
    if args.ragged:
        show(ragged_case(ragged_pairs(args.ragged), device, max(1, args.repeats // 2)))
    if args.batch:
        n = args.batch_matches
        show(ragged_case([stereo_pair(n, seed=300 + i) for i in range(args.batch)], device, max(1, args.repeats // 2),
                         name=f"batch-{args.batch}x{n}"))

    meta = {
        "torch": torch.__version__, "opencv": cv2.__version__, "numpy": np.__version__, "device": str(device),
        "cpu_threads": torch.get_num_threads(), "machine": platform.machine(), "cpus": os.cpu_count(),
        "gpu": torch.cuda.get_device_name(0) if device.type == "cuda" else None, "repeats": args.repeats,
        "loadavg": os.getloadavg() if hasattr(os, "getloadavg") else None, "kdtree": kdtree.backend(), "keep_freed_memory": kept,
        "command": "python benchmarks/bench_strategies.py " + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "results": rows}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
