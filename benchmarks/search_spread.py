"""How reliably does a robust search find its best model? ``fit_fundamentals`` vs PoseLib over seeds.

On hard urban scenes (``synthetic-hard``, exact poses) the global fundamental matrix of each
scene is searched ``--runs`` times with different seeds, alone (not the filter), at ``--threshold``
px (the filter's gate with depth): by ``dg.core.epipolar.fit_fundamentals`` with ``--budgets``
hypotheses at most, and by PoseLib's LO-RANSAC (``poselib.estimate_fundamental``) with its default
budget (at least 1,000 and up to 100,000 iterations, success probability 0.9999, its dynamic
trial count tripled) and with the filter's (at most 2,000, 0.999, no minimum, not tripled). Each
found model is scored by its support (Sampson distance within the threshold) and the true
matches among it; the true model (from the scene's poses) is the reference. A search whose
supports spread widely over seeds is an unreliable optimiser: the model the filter then judges
depends on the seed.

    python benchmarks/search_spread.py [--scenes 2012,2004,1008,1011] [--runs 12] [--budgets 2000,10000]

Prints one row per scene and searcher (median and range of the support, how many runs found a
model with at least the true model's support) and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys

import numpy as np
import torch

# this checkout's package, not whichever copy is installed (sys.path[0] is benchmarks/)
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from depthguided_torch.core.epipolar import fit_fundamentals
from depthguided_torch.evaluation.datasets import load_dataset, sampson_distance
from depthguided_torch.evaluation.pose import pair_pose


def true_fundamental(pair) -> np.ndarray:
    """``K1^-T [t]_x R K0^-1`` of the pair's ground-truth pose."""
    K0, K1, R, t = pair_pose(pair)
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.linalg.inv(K1).T @ tx @ R @ np.linalg.inv(K0)


def support(F, pair, threshold: float):
    """(inliers within ``threshold`` px of ``F``, true matches among them)."""
    inl = sampson_distance(np.asarray(pair.kpts0, np.float64), np.asarray(pair.kpts1, np.float64), np.asarray(F, np.float64)) <= threshold
    return int(inl.sum()), int((inl & np.asarray(pair.truth, bool)).sum())


def summary(name, found, reference):
    counts = [s for s, _ in found]
    return {"searcher": name, "supports": found, "median_support": statistics.median(counts), "min_support": min(counts),
            "max_support": max(counts), "median_true": statistics.median([t for _, t in found]),
            "runs_at_true_support": sum(s >= reference for s in counts), "runs": len(found)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="2012,2004,1008,1011", help="synthetic-hard scene seeds")
    ap.add_argument("--runs", type=int, default=12, help="seeds per searcher")
    ap.add_argument("--budgets", default="2000,10000", help="fit_fundamentals max_iters values")
    ap.add_argument("--threshold", type=float, default=1.5)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "search_spread.json"))
    args = ap.parse_args(argv)
    try:
        import poselib
    except ImportError:
        poselib = None
    budgets = [int(b) for b in args.budgets.split(",")]
    rows = []
    print(f"{'scene':>10} {'searcher':>22} | {'support median (min-max)':>24} {'true among':>10} | {'runs >= true support':>20}")
    for seed in (int(s) for s in args.scenes.split(",")):
        pair = load_dataset(f"synthetic-hard:1@{seed}")[0]
        ref, ref_true = support(true_fundamental(pair), pair, args.threshold)
        k0 = torch.from_numpy(np.ascontiguousarray(pair.kpts0, np.float32))[None]
        k1 = torch.from_numpy(np.ascontiguousarray(pair.kpts1, np.float32))[None]
        found = {}
        for it in budgets:
            found[f"fit_fundamentals {it}"] = [support(fit_fundamentals(k0, k1, threshold=args.threshold, max_iters=it, seed=r).F[0].double().numpy(),
                                                       pair, args.threshold) for r in range(args.runs)]
        if poselib is not None:
            a, b = np.ascontiguousarray(pair.kpts0, np.float64), np.ascontiguousarray(pair.kpts1, np.float64)
            for name, opt in (("poselib default", {}), ("poselib filter budget", {"max_iterations": 2000, "min_iterations": 0,
                                                                                   "success_prob": 0.999, "dyn_num_trials_mult": 1.0})):
                found[name] = [support(poselib.estimate_fundamental(a, b, {"max_epipolar_error": args.threshold, "seed": r, **opt}, {})[0],
                                       pair, args.threshold) for r in range(args.runs)]
        entry = {"scene": seed, "matches": len(pair.truth), "true_matches": int(np.sum(pair.truth)), "true_model_support": ref,
                 "true_model_true": ref_true, "searchers": []}
        print(f"{'hard_' + str(seed):>10} {'true model':>22} | {ref:>24} {ref_true:>10} |")
        for name, f in found.items():
            s = summary(name, f, ref)
            entry["searchers"].append(s)
            spread = f"{s['median_support']:g} ({s['min_support']}-{s['max_support']})"
            print(f"{'':>10} {name:>22} | {spread:>24} {s['median_true']:>10g} | {s['runs_at_true_support']:>12} of {s['runs']}")
        rows.append(entry)
    meta = {"command": "python benchmarks/search_spread.py " + " ".join(argv if argv is not None else sys.argv[1:]), "threshold": args.threshold,
            "runs": args.runs, "torch": torch.__version__, "poselib": getattr(poselib, "__version__", None) if poselib else None,
            "machine": platform.machine(), "cpus": os.cpu_count(), "scenes": rows}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(meta, fh, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
