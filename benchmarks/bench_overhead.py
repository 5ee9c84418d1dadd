"""Benchmark: what a single pair of epipolar_local costs whatever its size (issue 13, goal 1).

For one stereo pair of ``bench_strategies`` (per-point depth, 30 % outliers) of N = 100 ... 5,000
matches: the median time of ``strategy="epipolar_local"`` (MAGSAC++, with depth and in 2D) beside
OpenCV's F-MAGSAC++ check on the same matches, and the number of torch calls one filter call
makes (counted through a ``torch.overrides.TorchFunctionMode``: every torch function and tensor
method, grouped by the library module that made it). The time at 100 matches is what every call
pays before the matches count (Python and per-op dispatch: the call count barely grows with N),
so the table shows how much of the time at 1,000 matches a faster kernel per op could not remove.

    python benchmarks/bench_overhead.py [--sizes 100,300,1000,2000,5000] [--repeats 9] [--out JSON]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import statistics
import sys
import time

import torch
from torch.overrides import TorchFunctionMode

sys.path.insert(0, os.path.dirname(__file__))
from bench_strategies import _cv_f, stereo_pair

import depthguided_torch as dg


class _CallCounter(TorchFunctionMode):
    """Counts torch calls by the library module (file name) nearest on the stack."""

    def __init__(self):
        super().__init__()
        self.by_module = collections.Counter()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        frame = sys._getframe(1)
        while frame is not None and "depthguided_torch" not in frame.f_code.co_filename:
            frame = frame.f_back
        self.by_module[os.path.basename(frame.f_code.co_filename) if frame is not None else "other"] += 1
        return func(*args, **(kwargs or {}))


def _median_ms(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100,300,1000,2000,5000")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_overhead.json"))
    args = ap.parse_args(argv)
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        pair = stereo_pair(n, seed=0)
        k0, k1 = torch.from_numpy(pair["kpts0"]), torch.from_numpy(pair["kpts1"])
        depth = {"point_depth0": torch.from_numpy(pair["depth0"]), "point_depth1": torch.from_numpy(pair["depth1"])}
        for mode, extra in (("depth", depth), ("2D", {})):
            def call(k0=k0, k1=k1, extra=extra):
                return dg.depth_guided_filter(k0, k1, strategy="epipolar_local", method="magsac++", seed=0, **extra)

            ms = _median_ms(call, args.repeats)
            cv_ms = _median_ms(lambda p=pair: _cv_f(p["kpts0"], p["kpts1"]), args.repeats)
            counter = _CallCounter()
            with counter:
                call()
            rows.append({"matches": n, "mode": mode, "ms": ms, "cv2_ms": cv_ms, "ratio_to_cv2": ms / cv_ms,
                         "torch_calls": sum(counter.by_module.values()), "torch_calls_by_module": dict(counter.by_module.most_common())})
    fixed = {mode: next(r["ms"] for r in rows if r["mode"] == mode) for mode in ("depth", "2D")}
    smallest = min(r["matches"] for r in rows)
    print(f"{'matches':>8} {'mode':>6} | {'ms':>7} {'cv2 ms':>7} {'ours/cv2':>8} | {'torch calls':>11} | share of the time paid at {smallest}")
    for r in rows:
        r["share_paid_at_smallest"] = fixed[r["mode"]] / r["ms"]
        print(f"{r['matches']:>8} {r['mode']:>6} | {r['ms']:7.1f} {r['cv2_ms']:7.2f} {r['ratio_to_cv2']:8.1f} | {r['torch_calls']:>11} | "
              f"{100 * r['share_paid_at_smallest']:5.0f} %")
    top = rows[0]["torch_calls_by_module"]
    print(f"torch calls at {smallest} matches with depth, by module: " + ", ".join(f"{k} {v}" for k, v in top.items()))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"rows": rows, "machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
                   "torch": torch.__version__}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
