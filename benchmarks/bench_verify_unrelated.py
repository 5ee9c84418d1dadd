"""Verification of pairs that do not overlap: ``dg.verify_colmap_database`` vs ``pycolmap.verify_matches``.

Retrieval (NetVLAD top-k, hloc's ``pairs_from_retrieval``) and exhaustive pairing hand the
verifier many pairs of images that see nothing in common, whose matches are all false. No model
explains them, so every robust search runs to its cap (COLMAP: 10,000 trials for each of E, F and
H; ours: the filter's F and H searches, then the five-point search of up to 10,000 samples on the
calibrated pairs), and such pairs take most of a large verification's time. Scenes: ``--pairs``
calibrated pairs (PINHOLE, 1600x1200 px, prior focal length 1200 px) of ``--matches`` matches
between keypoints drawn uniformly over both images, one COLMAP database, copied once per verifier.

Figures: wall time of the verification call (the median of ``--repeats`` interleaved runs, after
one untimed warm-up of each verifier in the process), the ratio to pycolmap, the pairs each
verifier accepts (a two-view geometry other than DEGENERATE: every one of them false) and the
matches it keeps in them. ``epipolar_local`` runs in one process (two torch threads) and, with
``--processes``, in a pool of that many CPU processes (``verify_colmap_database``'s default on a
CPU; pycolmap uses every core as well).

    python benchmarks/bench_verify_unrelated.py [--pairs 40] [--matches 500,1500] [--processes 2]
        [--repeats 3] [--out JSON]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from verify_timing import run_verifier, time_verifiers, write_results

WIDTH, HEIGHT, FOCAL = 1600, 1200, 1200.0


def write_database(path: str, pairs: int, matches: int, seed: int) -> list:
    """A COLMAP database of ``pairs`` unrelated pairs (images ``<i>/0``, ``<i>/1``) of ``matches``
    random matches each; returns the image ids per pair."""
    import pycolmap

    rng = np.random.default_rng(seed)
    ids = []
    with pycolmap.Database.open(path) as db:
        for i in range(pairs):
            image_ids = []
            for view in range(2):
                cam = pycolmap.Camera.create_from_model_name(0, "PINHOLE", FOCAL, WIDTH, HEIGHT)
                cam.params = [FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2]
                cam.has_prior_focal_length = True
                iid = db.write_image(pycolmap.Image(name=f"{i}/{view}", camera_id=db.write_camera(cam)))
                db.write_keypoints(iid, (rng.random((matches, 2)) * [WIDTH, HEIGHT]).astype(np.float32))
                image_ids.append(iid)
            db.write_matches(image_ids[0], image_ids[1], np.stack([np.arange(matches)] * 2, 1).astype(np.uint32))
            ids.append(tuple(image_ids))
    return ids


def accepted(path: str, ids: list) -> dict:
    """The pairs with a two-view geometry other than DEGENERATE, and the matches kept in them."""
    import pycolmap

    pairs = kept = 0
    with pycolmap.Database.open(path) as db:
        for a, b in ids:
            if db.exists_two_view_geometry(a, b):
                g = db.read_two_view_geometry(a, b)
                if g.config != pycolmap.TwoViewGeometryConfiguration.DEGENERATE and len(g.inlier_matches):
                    pairs, kept = pairs + 1, kept + len(g.inlier_matches)
    return {"accepted_pairs": pairs, "kept_matches": kept}


def run_size(matches: int, args, work: str) -> dict:
    base = os.path.join(work, f"base_{matches}.db")
    ids = write_database(base, args.pairs, matches, seed=args.seed + matches)
    pairs_txt = os.path.join(work, "pairs.txt")
    with open(pairs_txt, "w") as f:
        f.writelines(f"{i}/0 {i}/1\n" for i in range(args.pairs))
    runs = {"pycolmap.verify_matches": None, "epipolar_local 2D": {"processes": 1}}
    if args.processes > 1:
        runs[f"epipolar_local 2D, {args.processes} processes"] = {"processes": args.processes}
    warm = os.path.join(work, f"warm_{matches}.db")  # the first call in a process pays imports and first-use costs
    write_database(warm, 2, matches, seed=1)
    with open(os.path.join(work, "warm.txt"), "w") as f:
        f.writelines(f"{i}/0 {i}/1\n" for i in range(2))
    for kwargs in runs.values():
        path = warm + ".copy.db"
        shutil.copy(warm, path)
        run_verifier(path, os.path.join(work, "warm.txt"), kwargs)
        os.remove(path)
    rows = time_verifiers(runs, base, pairs_txt, work, args.repeats, lambda path: accepted(path, ids), tag=str(matches))
    return {"matches_per_pair": matches, "pairs": args.pairs, "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--matches", default="500,1500", help="matches per pair, one database each")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--processes", type=int, default=2, help="also run epipolar_local in a pool of this many CPU processes (1: not)")
    ap.add_argument("--repeats", type=int, default=3, help="runs of every verifier a size, interleaved; the median time")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_verify_unrelated.json"))
    args = ap.parse_args(argv)
    sizes = []
    with tempfile.TemporaryDirectory(prefix="bench_verify_unrelated_") as work:
        for matches in (int(v) for v in args.matches.split(",")):
            sizes.append(run_size(matches, args, work))
    header = f"{'matches':>7} {'verifier':<32} {'s':>6} {'x colmap':>8} {'pairs accepted':>14} {'matches kept':>12}"
    lines = [header, "-" * len(header)]
    for sz in sizes:
        for label, r in sz["rows"].items():
            lines.append(f"{sz['matches_per_pair']:7d} {label:<32} {r['verify_s']:6.2f} {r['time_ratio_vs_colmap']:8.2f} "
                         f"{r['accepted_pairs']:>8d} of {sz['pairs']:<3d} {r['kept_matches']:12d}")
    write_results(args.out, "bench_verify_unrelated.py", argv, args, "sizes", sizes, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
