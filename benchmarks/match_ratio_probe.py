"""Does the ratio test's value tell true from false matches, also where repetition gives a rival
motion as much support as the true one?

    python benchmarks/match_ratio_probe.py [SPEC ...] [--out results/match_ratio_probe.json]

For every pair of each dataset (default ``synthetic-hard:20@1000``): the median ratio-test value
(first / second nearest descriptor distance, ``LabelledPair.meta["sift"]["ratio"]``) of the true
and of the false matches, the area under the curve of ``1 - ratio`` separating them (0.5: no
information; below 0.5: the false matches look more distinctive), and the support of the true
motion against the strongest other rigid motion
(:func:`depthguided_torch.evaluation.ambiguity.rigid_alternative`). Prints one row per pair and
writes them as JSON (docs/results.md, session 30).
"""

from __future__ import annotations

import argparse
import os
import sys

for path in (os.path.join(os.path.dirname(__file__), ".."), os.path.dirname(__file__)):  # this checkout's package, the benchmarks
    if path not in sys.path:
        sys.path.insert(0, path)

import numpy as np
from bench_verify import write_result

from depthguided_torch.evaluation.ambiguity import rigid_alternative
from depthguided_torch.evaluation.datasets import load_dataset


def separation(score_true: np.ndarray, score_false: np.ndarray) -> float:
    """The probability that a true match scores above a false one (ties count half): the area
    under the ROC curve of the score."""
    both = np.concatenate([score_true, score_false])
    order = both.argsort(kind="stable")
    ranks = np.empty(len(both))
    ranks[order] = np.arange(1, len(both) + 1)
    for v in np.unique(both):  # mid-ranks for ties
        tie = both == v
        ranks[tie] = ranks[tie].mean()
    n_t, n_f = len(score_true), len(score_false)
    return float((ranks[:n_t].sum() - n_t * (n_t + 1) / 2) / (n_t * n_f))


def probe(pair) -> dict:
    ratio = np.asarray(pair.meta["sift"]["ratio"], dtype=np.float64)
    truth = np.asarray(pair.truth, dtype=bool)
    alt = rigid_alternative(pair)
    row = {"pair": pair.name, "matches": int(truth.size), "true": int(truth.sum()),
           "true_support": alt["true_support"], "alternative_support": alt["alternative_support"], "ambiguous": alt["ambiguous"],
           "median_ratio_true": float(np.median(ratio[truth])) if truth.any() else None,
           "median_ratio_false": float(np.median(ratio[~truth])) if (~truth).any() else None,
           "auc": separation(1.0 - ratio[truth], 1.0 - ratio[~truth]) if truth.any() and (~truth).any() else None}
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("specs", nargs="*", default=["synthetic-hard:20@1000"])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "match_ratio_probe.json"))
    args = ap.parse_args(argv)
    out = {}
    fmt = lambda v: "-" if v is None else f"{v:.3f}"
    for spec in args.specs:
        print(f"{spec}\n{'pair':>10} | {'matches':>7} {'true':>5} | {'ratio true':>10} {'ratio false':>11} {'AUC':>6} | support true / rival")
        rows = out[spec] = [probe(p) for p in load_dataset(spec)]
        for r in rows:
            print(f"{r['pair']:>10} | {r['matches']:>7} {r['true']:>5} | {fmt(r['median_ratio_true']):>10} {fmt(r['median_ratio_false']):>11} "
                  f"{fmt(r['auc']):>6} | {r['true_support']} / {r['alternative_support']}{'  (rival)' if r['ambiguous'] else ''}")
        aucs = [r["auc"] for r in rows if r["auc"] is not None]
        rival = [r["auc"] for r in rows if r["ambiguous"] and r["auc"] is not None]
        print(f"AUC median {np.median(aucs):.2f} ({min(aucs):.2f}-{max(aucs):.2f}); on the pairs with a rival motion: "
              + (", ".join(f"{a:.2f}" for a in rival) or "none"))
    write_result(args.out, out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
