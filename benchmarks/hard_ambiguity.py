"""Which posed pairs support cannot decide: a rigid motion other than the true one explains as many matches.

    python benchmarks/hard_ambiguity.py [SPEC ...] [--out results/hard_ambiguity.json]

For every pair of each dataset (default: the rendered sets with poses that ``benchmarks/goal.py``
reads: ``synthetic:20``, ``synthetic-hard:20@1000``, ``synthetic-hard:20@2000``),
:func:`depthguided_torch.evaluation.ambiguity.rigid_alternative`: the support of the true motion
(matches within 1.5 px of its epipolar lines) against the strongest other rigid motion among the
remaining false matches (five-point RANSAC with the true intrinsics). Prints one row per
ambiguous pair and a count per dataset, and writes ``{spec: {pair: result}}`` as JSON;
``goal.py`` reads it to give its tables again on the decidable pairs. The labels and matches do
not depend on the depth given to the methods, so ``--depth-error monocular`` runs share them.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

for path in (os.path.join(os.path.dirname(__file__), ".."), os.path.dirname(__file__)):  # this checkout's package, the benchmarks
    if path not in sys.path:
        sys.path.insert(0, path)

from bench_verify import write_result

from depthguided_torch.evaluation.ambiguity import rigid_alternative
from depthguided_torch.evaluation.datasets import load_dataset

DEFAULT_SPECS = ("synthetic:20", "synthetic-hard:20@1000", "synthetic-hard:20@2000")
OUT = os.path.join(os.path.dirname(__file__), "results", "hard_ambiguity.json")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("specs", nargs="*", default=list(DEFAULT_SPECS), help="dataset specs with poses")
    ap.add_argument("--threshold", type=float, default=1.5, help="inlier threshold, px")
    ap.add_argument("--runs", type=int, default=3, help="RANSAC seeds of the alternative's search")
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args(argv)
    out = {"command": "python benchmarks/hard_ambiguity.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "threshold": args.threshold, "runs": args.runs, "datasets": {}}
    print("| dataset | pair | true matches | true motion's support | alternative's support | its pose error (deg) |")
    print("|---|---|---:|---:|---:|---:|")
    counts = {}
    for spec in args.specs:
        t = time.perf_counter()
        pairs = load_dataset(spec)
        rows = {p.name: rigid_alternative(p, threshold=args.threshold, runs=args.runs) for p in pairs}
        out["datasets"][spec] = rows
        counts[spec] = (sum(r["ambiguous"] for r in rows.values()), len(rows), time.perf_counter() - t)
        for name, r in rows.items():
            if r["ambiguous"]:
                print(f"| {spec} | {name} | {r['num_true']} | {r['true_support']} | {r['alternative_support']} | "
                      f"{r['alternative_error']:.1f} |")
    print()
    for spec, (amb, n, s) in counts.items():
        print(f"{spec}: {amb} of {n} pairs ambiguous ({s:.0f} s)")
    write_result(os.path.abspath(args.out), out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
