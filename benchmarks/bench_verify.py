"""Geometric verification of COLMAP databases: ``dg.verify_colmap_database`` vs ``pycolmap.verify_matches``.

Scenes: pycolmap's synthetic-dataset generator (``pycolmap.synthesize_dataset`` into a database):
``--images`` images of one camera (SIMPLE_PINHOLE, prior focal length, so COLMAP's calibrated
estimator runs), ``--points`` 3D points seen by every image, ``inlier_match_ratio`` ``--inlier-ratio``
(the generator adds ``points * (1 - ratio)`` outlier matches per pair: 0.55 -> 69 % of the matches
true), 2D noise ``--noise`` px (``pycolmap.synthesize_noise``). For every noise level the same
database is copied once per verifier, so every verifier sees the same matches.

Verifiers (side by side, one run):

* ``pycolmap.verify_matches`` with COLMAP's default ``TwoViewGeometryOptions`` (RANSAC 4 px);
* ``dg.verify_colmap_database`` with ``strategy="epipolar_local"`` (MAGSAC++, 3 px) in 2D mode;
* the same with exact depth per keypoint (the depth of its 3D point in its camera; NaN for the
  generator's keypoints without a 3D point), through ``point_depth=``;
* the paper's recipe (``strategy="paper"``, MAGSAC++) with the same exact depth;
* the two epipolar_local rows again with ``processes=--processes`` (default 2: a pool of CPU
  processes, one torch thread each; pycolmap uses every core too).

Figures per verifier: wall time of the verification call (reading the database, verifying,
writing the two-view geometries); inlier precision and recall over all pairs against the true
matches (a match is true when both keypoints observe the same 3D point of the generator's
reconstruction); then ``pycolmap.incremental_mapping`` on the verified database: registered images
of the largest model, and its rotation and camera-centre errors after a similarity alignment to
the ground truth (``pycolmap.align_reconstructions_via_proj_centers``). Ratios are against
``pycolmap.verify_matches`` on the same database. The machine's load average is recorded: timings
on a shared machine are not a measurement.

Usage::

    python benchmarks/bench_verify.py            # 24 images, 900 points (about 1300 matches per pair)
    python benchmarks/bench_verify.py --quick    # 8 images, 300 points: checks that it runs
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import depthguided_torch as dg
from depthguided_torch.core import kdtree
from depthguided_torch.evaluation.colmap_scenes import (
    exact_depth,
    point3D_ids,
    synthetic_database,
    true_rows,
)

OURS = {
    "epipolar_local 2D": {"strategy": "epipolar_local", "depth": False},
    "epipolar_local exact depth": {"strategy": "epipolar_local", "depth": True},
    "paper exact depth": {"strategy": "paper", "depth": True},
}
#: the rows run again in a pool of CPU processes (``--processes``, default 2 = this machine's cores)
IN_PROCESSES = ("epipolar_local 2D", "epipolar_local exact depth")
COLMAP = "pycolmap.verify_matches"


def precision_recall(path: str, rec) -> dict:
    """Micro precision / recall of the database's inlier matches against the true matches."""
    import pycolmap

    ids3d = {i: point3D_ids(rec, i) for i in rec.images}
    tp = kept = true = 0
    with pycolmap.Database.open(path) as db:
        pair_ids, tvgs = db.read_two_view_geometries()
        geo = {tuple(sorted(pycolmap.pair_id_to_image_pair(p))): t for p, t in zip(pair_ids, tvgs)}
        mids, matches = db.read_all_matches()
        for pid, m in zip(mids, matches):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            m = np.asarray(m, dtype=np.int64).reshape(-1, 2)
            true += int(true_rows(ids3d[a], ids3d[b], m).sum())
            t = geo.get((min(a, b), max(a, b)))
            if t is None:
                continue
            inl = np.asarray(t.inlier_matches, dtype=np.int64).reshape(-1, 2)
            if a > b:  # stored for (min, max); orient like the matches
                inl = inl[:, ::-1]
            kept += len(inl)
            tp += int(true_rows(ids3d[a], ids3d[b], inl).sum())
    return {"precision": tp / kept if kept else float("nan"), "recall": tp / true if true else float("nan"),
            "true_matches": true, "kept_matches": kept, "true_positives": tp}


def mapping(path: str, rec, work: str) -> dict:
    """``pycolmap.incremental_mapping``; the largest model's registration and pose errors after alignment."""
    import pycolmap

    out = os.path.join(work, "sparse")
    os.makedirs(out, exist_ok=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = 0
    opts.min_model_size = 3
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(path, work, out, options=opts)
    seconds = time.perf_counter() - t
    if not models:
        return {"registered": 0, "models": 0, "mapping_s": seconds}
    est = max(models.values(), key=lambda m: m.num_reg_images())
    res = {"registered": int(est.num_reg_images()), "models": len(models), "mapping_s": seconds,
           "points3D": int(est.num_points3D()), "mean_reprojection_error": float(est.compute_mean_reprojection_error())}
    sim = pycolmap.align_reconstructions_via_proj_centers(est, rec, 1.0)
    if sim is None:
        res["aligned"] = False
        return res
    est.transform(sim)
    by_name = {im.name: im for im in rec.images.values()}
    rot, centre = [], []
    for im in est.images.values():
        if not im.has_pose:
            continue
        gt = by_name[im.name]
        R = im.cam_from_world().rotation.matrix() @ gt.cam_from_world().rotation.matrix().T
        rot.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        centre.append(float(np.linalg.norm(im.projection_center() - gt.projection_center())))
    res.update(aligned=True, rotation_err_deg_mean=float(np.mean(rot)), rotation_err_deg_max=float(np.max(rot)),
               centre_err_mean=float(np.mean(centre)), centre_err_max=float(np.max(centre)))
    return res


def run_level(noise: float, args, work: str) -> dict:
    import pycolmap

    base = os.path.join(work, f"base_{noise}.db")
    rec = synthetic_database(base, images=args.images, points=args.points, inlier_ratio=args.inlier_ratio, noise=noise, seed=args.seed)
    depth = exact_depth(rec)
    pairs_txt = os.path.join(work, "pairs.txt")
    names = sorted(im.name for im in rec.images.values())
    with open(pairs_txt, "w") as f:
        f.writelines(f"{a} {b}\n" for i, a in enumerate(names) for b in names[i + 1:])
    rows = {}
    runs = {label: (OURS.get(label), 1) for label in [COLMAP, *OURS]}
    if args.processes > 1:
        runs.update({f"{label}, {args.processes} processes": (OURS[label], args.processes) for label in IN_PROCESSES})
    for label, (spec, processes) in runs.items():
        folder = os.path.join(work, f"{noise}_{label.replace(' ', '_').replace('.', '_')}")
        os.makedirs(folder)
        path = os.path.join(folder, "db.db")
        shutil.copy(base, path)
        t = time.perf_counter()
        if label == COLMAP:
            pycolmap.verify_matches(path, pairs_txt)
            extra = {}
        else:
            s = dg.verify_colmap_database(
                path, strategy=spec["strategy"], method="magsac++", threshold=3.0, device=args.device,
                **({} if args.batch_size is None else {"batch_size": args.batch_size}),
                point_depth=(lambda name, kpts, wh: depth[name]) if spec["depth"] else None, progress=False, processes=processes)
            extra = {"configs": s.configs, "degenerate": s.degenerate}
        seconds = time.perf_counter() - t
        row = {"verify_s": seconds, **precision_recall(path, rec), **extra}
        row.update(mapping(path, rec, folder))
        rows[label] = row
        print(f"  noise {noise} px, {label}: {seconds:.1f} s, P {row['precision']:.4f} R {row['recall']:.4f}, "
              f"registered {row['registered']}/{args.images}", file=sys.stderr, flush=True)
    ref = rows[COLMAP]
    for label, row in rows.items():
        row["time_ratio_vs_colmap"] = row["verify_s"] / ref["verify_s"]
        row["precision_minus_colmap"] = row["precision"] - ref["precision"]
        row["recall_minus_colmap_points"] = 100 * (row["recall"] - ref["recall"])
    n_pairs = args.images * (args.images - 1) // 2
    with pycolmap.Database.open(base) as db:
        matches = db.num_matches()
    return {"noise_px": noise, "pairs": n_pairs, "matches_per_pair": matches / n_pairs,
            "true_share": ref["true_matches"] / matches, "rows": rows}


def table(levels: list, images: int) -> str:
    lines = ["| noise px | verifier | verify s | time x pycolmap | P | R | dP | dR (pts) | registered | rot err deg (mean) | centre err (mean) |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for lv in levels:
        for label, r in lv["rows"].items():
            rot = f"{r['rotation_err_deg_mean']:.3f}" if r.get("aligned") else "-"
            cen = f"{r['centre_err_mean']:.4f}" if r.get("aligned") else "-"
            lines.append(f"| {lv['noise_px']} | {label} | {r['verify_s']:.1f} | {r['time_ratio_vs_colmap']:.1f} | {r['precision']:.4f} | "
                         f"{r['recall']:.4f} | {r['precision_minus_colmap']:+.4f} | {r['recall_minus_colmap_points']:+.1f} | "
                         f"{r['registered']}/{images} | {rot} | {cen} |")
    return "\n".join(lines)


def write_result(out: str, result: dict) -> None:
    """The benchmark's JSON at ``out`` (folders made), and where it went on stderr."""
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=1, default=float)
        f.write("\n")
    print(f"-> {out}", file=sys.stderr)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="8 images, 300 points: checks that it runs")
    p.add_argument("--images", type=int, default=24)
    p.add_argument("--points", type=int, default=900)
    p.add_argument("--inlier-ratio", type=float, default=0.55)
    p.add_argument("--noise", type=float, nargs="+", default=[0.3, 0.7, 1.2])
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch-size", type=int, default=None, help="pairs per batch at most (default: the library's batches)")
    p.add_argument("--processes", type=int, default=2, help="also run the epipolar_local rows in this many CPU processes (1: not)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_verify.json"))
    args = p.parse_args(argv)
    if args.quick:
        args.images, args.points = 8, 300
    import torch

    levels = []
    with tempfile.TemporaryDirectory(prefix="bench_verify_") as work:
        for noise in args.noise:
            folder = os.path.join(work, f"noise_{noise}")
            os.makedirs(folder)
            levels.append(run_level(noise, args, folder))
    text = table(levels, args.images)
    print(text)
    result = {
        "command": " ".join(["python", "benchmarks/bench_verify.py", *(argv if argv is not None else sys.argv[1:])]),
        "quick": args.quick, "images": args.images, "points": args.points, "inlier_ratio": args.inlier_ratio,
        "device": args.device, "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(),
        "load_average": os.getloadavg(), "machine": platform.platform(), "kdtree": kdtree.backend(), "levels": levels, "table": text,
    }
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
