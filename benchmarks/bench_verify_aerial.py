"""Verification of calibrated UAV pairs over a ground plane: ``dg.verify_colmap_database`` vs ``pycolmap.verify_matches``.

Scenes: ``tests/scenes.py::aerial_pair`` (a ground plane with box buildings, nadir to 25 degrees
of tilt, 1600x1200 px, both cameras' intrinsics known, 40 % uniform outliers), ``--pairs`` pairs
from ``--first-seed``, at each ``--noise`` level; one COLMAP database a level, copied once per
verifier. Most matches lie on the plane, where a fundamental matrix is nearly degenerate: this is
where COLMAP's five-point E holds and an 8-point F search can stop at a model that misses the
matches off the plane (docs/results.md, session 32).

Figures per level: wall time of the verification call (the median of ``--repeats`` runs of every
verifier, interleaved, after one untimed warm-up of each in the process), recall and precision of
the inlier matches over all pairs against the true ones (of the first run), and the ratios to
pycolmap. ``epipolar_local`` runs in one process (two torch threads) and, with ``--processes``,
in a pool of that many CPU processes, which is what ``verify_colmap_database`` does by default
on a CPU (pycolmap uses every core as well).

    python benchmarks/bench_verify_aerial.py [--pairs 120] [--first-seed 2000] [--noise 0.5,1.0,1.5]
        [--processes 2] [--repeats 3] [--out JSON]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))
from scenes import aerial_pair
from verify_timing import run_verifier, time_verifiers, write_results


def write_database(path, pairs):
    """A COLMAP database of the pairs (images ``<i>/0``, ``<i>/1``; PINHOLE with prior focal
    length; keypoints in COLMAP's corner convention); returns the image ids per pair."""
    import pycolmap

    ids = []
    with pycolmap.Database.open(path) as db:
        for i, (k0, k1, _, K) in enumerate(pairs):
            image_ids = []
            for view, k in enumerate((k0, k1)):
                cam = pycolmap.Camera.create_from_model_name(0, "PINHOLE", float(K[0, 0]), 1600, 1200)
                cam.params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
                cam.has_prior_focal_length = True
                iid = db.write_image(pycolmap.Image(name=f"{i}/{view}", camera_id=db.write_camera(cam)))
                db.write_keypoints(iid, np.ascontiguousarray(k + 0.5, dtype=np.float32))
                image_ids.append(iid)
            n = len(k0)
            db.write_matches(image_ids[0], image_ids[1], np.stack([np.arange(n)] * 2, 1).astype(np.uint32))
            ids.append(tuple(image_ids))
    return ids


def scores(path, ids, pairs) -> dict:
    import pycolmap

    tp = kept = true = 0
    with pycolmap.Database.open(path) as db:
        for (a, b), (k0, _, truth, _) in zip(ids, pairs):
            keep = np.zeros(len(k0), bool)
            if db.exists_two_view_geometry(a, b):
                inl = np.asarray(db.read_two_view_geometry(a, b).inlier_matches, dtype=np.int64).reshape(-1, 2)
                keep[inl[:, 0]] = True
            tp, kept, true = tp + int((keep & truth).sum()), kept + int(keep.sum()), true + int(truth.sum())
    return {"recall": tp / max(true, 1), "precision": tp / max(kept, 1), "true_positives": tp, "kept": kept, "true": true}


def warm_up(work) -> None:
    """One untimed verification of a small database by each verifier: the first call in a process
    pays imports and first-use costs that a run over thousands of pairs does not notice."""
    pairs = [aerial_pair(seed, n=300) for seed in range(4)]
    base = os.path.join(work, "warm_up.db")
    write_database(base, pairs)
    pairs_txt = os.path.join(work, "warm_up.txt")
    with open(pairs_txt, "w") as f:
        f.writelines(f"{i}/0 {i}/1\n" for i in range(len(pairs)))
    for kwargs in (None, {"processes": 1}):
        path = base + ".copy.db"
        shutil.copy(base, path)
        run_verifier(path, pairs_txt, kwargs)
        os.remove(path)


def run_level(noise, args, work) -> dict:
    pairs = [aerial_pair(seed, n=args.matches, noise=noise) for seed in range(args.first_seed, args.first_seed + args.pairs)]
    base = os.path.join(work, f"base_{noise}.db")
    ids = write_database(base, pairs)
    pairs_txt = os.path.join(work, "pairs.txt")
    with open(pairs_txt, "w") as f:
        f.writelines(f"{i}/0 {i}/1\n" for i in range(len(pairs)))
    runs = {"pycolmap.verify_matches": None, "epipolar_local 2D": {"processes": 1}}
    if args.processes > 1:
        runs[f"epipolar_local 2D, {args.processes} processes"] = {"processes": args.processes}
    runs["epipolar_local 2D, COLMAP's rules only"] = {"processes": 1, "calibrated_search": False}
    rows = time_verifiers(runs, base, pairs_txt, work, args.repeats, lambda path: scores(path, ids, pairs), tag=str(noise))
    ref = rows["pycolmap.verify_matches"]
    for row in rows.values():
        row["recall_minus_colmap_points"] = 100 * (row["recall"] - ref["recall"])
        row["precision_minus_colmap"] = row["precision"] - ref["precision"]
    return {"noise_px": noise, "pairs": len(pairs), "matches_per_pair": float(np.mean([len(p[0]) for p in pairs])), "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=120)
    ap.add_argument("--matches", type=int, default=1500, help="matches per pair at most")
    ap.add_argument("--first-seed", type=int, default=2000)
    ap.add_argument("--noise", default="0.5,1.0,1.5")
    ap.add_argument("--processes", type=int, default=2, help="also run epipolar_local in a pool of this many CPU processes "
                    "(one torch thread each; the default of verify_colmap_database on this 2-core machine; 1: not)")
    ap.add_argument("--repeats", type=int, default=3, help="runs of every verifier a level, interleaved; the median time")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_verify_aerial.json"))
    args = ap.parse_args(argv)
    levels = []
    with tempfile.TemporaryDirectory(prefix="bench_verify_aerial_") as work:
        warm_up(work)
        for noise in (float(v) for v in args.noise.split(",")):
            levels.append(run_level(noise, args, work))
    header = f"{'noise':>5} {'verifier':<40} {'s':>6} {'x colmap':>8} {'recall':>7} {'precision':>9} {'R - colmap':>10}"
    lines = [header, "-" * len(header)]
    for lv in levels:
        for label, r in lv["rows"].items():
            lines.append(f"{lv['noise_px']:5.1f} {label:<40} {r['verify_s']:6.2f} {r['time_ratio_vs_colmap']:8.2f} {r['recall']:7.4f} "
                         f"{r['precision']:9.4f} {r['recall_minus_colmap_points']:+10.2f}")
    write_results(args.out, "bench_verify_aerial.py", argv, args, "levels", levels, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
