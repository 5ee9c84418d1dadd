"""Timing of one checkout for A/B runs: epipolar_local (MAGSAC++) and OpenCV's F-MAGSAC++ on
``bench_strategies``'s stereo pairs, one JSON line ``{"N": [ours_ms, opencv_ms], ...}`` of medians.

Run it from two checkouts in alternation, fresh processes each time, so that both see the same
machine (this VM's speed drifts by more than the changes one wants to see), and compare the
paired ratios::

    for i in 1 2 3 4 5; do
      (cd OLD && PYTHONPATH=$PWD python /path/to/benchmarks/bench_pair_times.py --sizes 1000,5000,20000)
      (cd NEW && PYTHONPATH=$PWD python /path/to/benchmarks/bench_pair_times.py --sizes 1000,5000,20000)
    done
"""
import argparse
import json
import statistics
import time

import numpy as np
import torch
from bench_strategies import _cv_f, stereo_pair

import depthguided_torch as dg


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000,5000,20000")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    out = {}
    for n in (int(v) for v in args.sizes.split(",") if v):
        p = stereo_pair(n, seed=n)
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
        k0, k1, d0, d1 = t(p["kpts0"]), t(p["kpts1"]), t(p["depth0"]), t(p["depth1"])
        def ours(k0=k0, k1=k1, d0=d0, d1=d1):
            return dg.depth_guided_filter(k0, k1, point_depth0=d0, point_depth1=d1, strategy="epipolar_local", method="magsac++", seed=0)

        ours()
        ts, cs = [], []
        for _ in range(args.repeats):  # interleaved with OpenCV
            a = time.perf_counter()
            ours()
            ts.append(time.perf_counter() - a)
            a = time.perf_counter()
            _cv_f(p["kpts0"], p["kpts1"])
            cs.append(time.perf_counter() - a)
        out[n] = [statistics.median(ts) * 1e3, statistics.median(cs) * 1e3]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
