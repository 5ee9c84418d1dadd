"""How much of a pose AUC@10 difference is the estimator's: the same kept matches, ten orders.

The harness's essential-matrix estimator (``evaluation.pose``) is deterministic, but its RANSAC
draws depend on the order of the matches. This script runs a few methods once (evaluation seed
0, ``evaluate(..., keep_masks=True)``), then estimates every pair's pose from each method's kept
matches in ten orders (as given, then nine random permutations) and prints the AUC@10 of each
order: its spread is what a single-order AUC difference has to exceed to mean anything.

    python benchmarks/pose_order_noise.py DATASET [mono] OUT.json
    python benchmarks/pose_order_noise.py synthetic:20 benchmarks/results/pose_order_noise_synthetic20.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # this checkout's package

from depthguided_torch.evaluation.datasets import load_dataset
from depthguided_torch.evaluation.harness import evaluate
from depthguided_torch.evaluation.pose import (
    estimate_relative_pose,
    pair_pose,
    pose_auc,
    pose_error,
)

METHODS = ["el-magsac++", "cv2-f-magsac", "cv2-f-magsac@1.5", "poselib-f@1", "degensac-f@1.5"]


def order_error(pair, kept, order, pose):
    """Pose error (degrees) of the kept matches in order ``order`` (0: as given, else a seeded permutation)."""
    K0, K1, R, t = pose
    idx = np.flatnonzero(kept)
    if order:
        idx = np.random.default_rng(order).permutation(idx)
    est = estimate_relative_pose(pair.kpts0[idx], pair.kpts1[idx], K0, K1, seed=0)
    return math.inf if est is None else max(pose_error(R, t, est[0], est[1]))


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="a dataset spec with poses (synthetic:20, synthetic-hard:20@1000, ...)")
    ap.add_argument("mono", nargs="?", choices=["mono"], help="with --depth-error monocular")
    ap.add_argument("out", help="the JSON to write")
    args = ap.parse_args(argv)
    spec, out_path = args.dataset, args.out
    extra = {"depth_error": "monocular"} if args.mono else {}
    pairs = load_dataset(spec, **extra)
    res = evaluate(pairs, METHODS, seed=0, keep_masks=True)
    poses = [pair_pose(p) for p in pairs]
    out = {}
    for m in METHODS:
        aucs = [100 * pose_auc([order_error(p, k, o, q) for p, k, q in zip(pairs, res["masks"][m], poses)], (10.0,))[0] for o in range(10)]
        out[m] = {"auc10_by_order": aucs, "mean": float(np.mean(aucs)), "sd": float(np.std(aucs, ddof=1))}
        print(f"{m:18s} as given {aucs[0]:6.2f}   mean of 10 orders {np.mean(aucs):6.2f}   sd {np.std(aucs, ddof=1):4.2f}   "
              f"min {min(aucs):6.2f}   max {max(aucs):6.2f}")
    with open(out_path, "w") as f:
        json.dump({"command": "python benchmarks/pose_order_noise.py " + " ".join(argv), "dataset": spec, **extra, "methods": out}, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1:])
