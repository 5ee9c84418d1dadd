"""Paired A/B of two checkouts in one process: epipolar_local (MAGSAC++) of this checkout and of
an older one, called alternately on the same inputs, so that both see the same machine (this
VM's speed drifts between runs by more than the changes one wants to see).

The old checkout's package is copied into a temporary folder under another name (its imports are
relative) and imported beside this one. Every call of the two is checked for equal masks.

    git worktree add /tmp/old <commit> --detach
    python benchmarks/bench_ab.py --ref /tmp/old --repeats 12

``--fundamentals 16x1300@1.2,1x1000@0.5`` adds ``fit_fundamentals`` alone on batches of stereo
pairs (P pairs of N matches at a keypoint noise), checked for the same inliers and models.

``--verify-images N`` adds ``verify_colmap_database`` on a pycolmap-generated scene of N images
(2D mode and exact depth; needs the ``[sfm]`` extra), each call on a fresh copy of its database,
checked for the same kept matches.

Prints one row per case (medians, paired ratio new / old) and writes JSON.
"""
import argparse
import importlib
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np
import torch
from bench_strategies import padded_batch, ragged_pairs, stereo_pair

import depthguided_torch as dg
from depthguided_torch.core import kdtree


def _import_copy(checkout: str, name: str = "dg_ref"):
    """The package of ``checkout`` imported as ``name`` (a copy in a temporary folder)."""
    folder = tempfile.mkdtemp(prefix="bench_ab_")
    shutil.copytree(os.path.join(checkout, "depthguided_torch"), os.path.join(folder, name))
    sys.path.insert(0, folder)
    return importlib.import_module(name)


def _tensors(p):
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
    return t(p["kpts0"]), t(p["kpts1"]), t(p["depth0"]), t(p["depth1"])


def _ragged(n_pairs: int):
    pairs = ragged_pairs(n_pairs)
    return padded_batch(pairs), [_tensors(p) for p in pairs]


def _verify_cases(images: int, noise: float = 0.7):
    """``verify_colmap_database`` on copies of one generated database (``noise`` px of keypoint
    noise), 2D and with exact depth; each returns the kept matches of every pair."""
    import pycolmap

    from depthguided_torch.evaluation.colmap_scenes import (
        exact_depth,
        synthetic_database,
    )

    folder = tempfile.mkdtemp(prefix="bench_ab_verify_")
    base = os.path.join(folder, "base.db")
    rec = synthetic_database(base, images=images, points=900, inlier_ratio=0.55, noise=noise, seed=1)
    depth = exact_depth(rec)
    copies = iter(range(10**9))

    def verify(m, point_depth):
        path = os.path.join(folder, f"{next(copies)}.db")
        shutil.copy(base, path)
        m.verify_colmap_database(path, strategy="epipolar_local", method="magsac++", threshold=3.0, batch_size=16,
                                 progress=False, point_depth=point_depth, processes=1)  # in this process: paired timing
        with pycolmap.Database.open(path) as db:
            ids, geometries = db.read_two_view_geometries()
        os.remove(path)
        return [torch.from_numpy(np.asarray(g.inlier_matches)) for _, g in sorted(zip(ids, geometries), key=lambda t: t[0])]

    label = f"verify {images} images" + ("" if noise == 0.7 else f" {noise} px")
    return {f"{label} 2D": lambda m: verify(m, None),
            f"{label} depth": lambda m: verify(m, lambda name, kpts, wh: depth[name])}


def _fundamental_cases(spec: str):
    """``fit_fundamentals`` alone (at 2 px, the 2D mode's gate) on batches of ``PxN@NOISE`` stereo
    pairs (``16x1300@1.2``: a verify batch's shape at 1.2 px), 45 % outliers; each returns the
    inlier masks and the models."""
    cases = {}
    for item in (v for v in spec.split(",") if v):
        shape, noise = item.split("@")
        P, N = (int(v) for v in shape.split("x"))
        ps = [stereo_pair(N, outliers=0.45, seed=10 + i, noise=float(noise)) for i in range(P)]
        k0 = torch.stack([torch.from_numpy(p["kpts0"]) for p in ps]).float()
        k1 = torch.stack([torch.from_numpy(p["kpts1"]) for p in ps]).float()

        def fit(m, k0=k0, k1=k1):
            r = importlib.import_module(m.__name__ + ".core.epipolar").fit_fundamentals(k0, k1, threshold=2.0, seed=0)
            return [r.inliers, r.F]

        cases[f"fit_fundamentals {item} px"] = fit
    return cases


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", required=True, help="a checkout of the older commit")
    ap.add_argument("--sizes", default="1000,5000,20000")
    ap.add_argument("--ragged", type=int, default=32, help="pairs of 100-2000 matches in one call and one call each (0: none)")
    ap.add_argument("--verify-images", type=int, default=0, help="a pycolmap scene of this many images for verify (0: none)")
    ap.add_argument("--verify-noise", type=float, nargs="+", default=[0.7], help="keypoint noise (px) of the verify scenes, one scene each")
    ap.add_argument("--fundamentals", default="", help="fit_fundamentals alone on PxN@NOISE batches, comma-separated (e.g. 16x1300@1.2)")
    ap.add_argument("--repeats", type=int, default=12)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_ab.json"))
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    old = _import_copy(args.ref)
    libs = {"new": dg, "old": old}

    cases = {}
    for n in (int(v) for v in args.sizes.split(",") if v):
        k0, k1, d0, d1 = _tensors(stereo_pair(n, seed=n))
        cases[f"stereo-{n // 1000}k"] = lambda m, k0=k0, k1=k1, d0=d0, d1=d1: m.depth_guided_filter(
            k0, k1, point_depth0=d0, point_depth1=d1, strategy="epipolar_local", method="magsac++", seed=0).inliers
    if args.ragged:
        (k0, k1, d0, d1, mask), per = _ragged(args.ragged)
        cases[f"ragged-{args.ragged} one call"] = lambda m: m.depth_guided_filter(
            k0, k1, mask=mask, point_depth0=d0, point_depth1=d1, strategy="epipolar_local", method="magsac++", seed=0).inliers
        cases[f"ragged-{args.ragged} each"] = lambda m: [m.depth_guided_filter(
            a, b, point_depth0=x, point_depth1=y, strategy="epipolar_local", method="magsac++", seed=0).inliers for a, b, x, y in per]

    cases.update(_fundamental_cases(args.fundamentals))
    if args.verify_images:
        for noise in args.verify_noise:
            cases.update(_verify_cases(args.verify_images, noise))

    rows = []
    print(f"{'case':>22} | {'new ms':>9} {'old ms':>9} | {'paired new/old':>14} | same masks")
    for name, run in cases.items():
        a, b = run(dg), run(old)  # warm-up, and the masks
        same = all(torch.equal(x, y) for x, y in zip(a, b)) if isinstance(a, list) else torch.equal(a, b)
        times = {"new": [], "old": []}
        for r in range(args.repeats):
            for label in (("new", "old") if r % 2 == 0 else ("old", "new")):
                t = time.perf_counter()
                run(libs[label])
                times[label].append(time.perf_counter() - t)
        new, ref = np.array(times["new"]), np.array(times["old"])
        row = {"case": name, "new_ms": 1e3 * float(np.median(new)), "old_ms": 1e3 * float(np.median(ref)),
               "paired_ratio": float(np.median(new / ref)), "same_masks": bool(same)}
        rows.append(row)
        print(f"{name:>22} | {row['new_ms']:9.1f} {row['old_ms']:9.1f} | {row['paired_ratio']:14.3f} | {same}", flush=True)
    by = {r["case"]: r for r in rows}
    if args.ragged:
        one, each = by[f"ragged-{args.ragged} one call"], by[f"ragged-{args.ragged} each"]
        print(f"one call / one call each: new {one['new_ms'] / each['new_ms']:.3f}, old {one['old_ms'] / each['old_ms']:.3f}")
    meta = {"command": "python benchmarks/bench_ab.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "torch": torch.__version__, "threads": torch.get_num_threads(), "repeats": args.repeats,
            "kdtree": kdtree.backend()}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "results": rows}, f, indent=1)
    print(f"wrote {args.out}")
    return 0 if all(r["same_masks"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
