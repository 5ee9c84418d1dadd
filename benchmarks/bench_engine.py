"""Benchmark: the batched engine vs a loop of cv2.findHomography vs a loop of kornia's RANSAC.

Same problems for everyone (800x600 coordinates, 1 px noise, 40 % uniform outliers, 3 px), for
1x1000, 64x200 and 1024x200 problems. Prints median milliseconds, recall and precision of the
true inliers and the ratio of each peer's time to the engine's, and writes JSON.

    python benchmarks/bench_engine.py [--repeats 5] [--device cpu] [--kornia-max 64]

kornia's RANSAC is slow on CPU; with ``--kornia-max M`` it runs on the first M problems of a
batch and its time is scaled to the full batch (marked "extrapolated" in the table and JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
# this checkout's package, not whichever copy is installed (sys.path[0] is benchmarks/)
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from homography_cases import make_problems  # noqa: E402

import depthguided_torch as dg  # noqa: E402

CV_FLAGS = {"ransac": "RANSAC", "lmeds": "LMEDS", "magsac++": "USAC_MAGSAC"}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def _timed(fn, repeats, device):
    fn()  # warm-up
    _sync(device)
    times = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1000, out


def _rp(pred: np.ndarray, truth: np.ndarray):
    tp = (pred & truth).sum()
    return float(tp / max(truth.sum(), 1)), float(tp / max(pred.sum(), 1))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (default: library defaults)")
    ap.add_argument("--kornia-max", type=int, default=64, help="problems kornia's RANSAC runs on (0: skip kornia)")
    ap.add_argument("--configs", default="1x1000,64x200,1024x200")
    ap.add_argument("--methods", default="ransac,lmeds,magsac++")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_engine.json"))
    args = ap.parse_args(argv)

    import cv2
    import kornia

    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    device = torch.device(args.device)
    results = []
    header = f"{'problems':>9} {'method':>9} | {'engine ms':>9} {'rec':>6} {'prec':>6} | {'cv2 ms':>8} {'rec':>6} {'prec':>6} {'cv2/eng':>7} | {'kornia ms':>10} {'rec':>6} {'prec':>6} {'kor/eng':>7}"
    print(header)
    print("-" * len(header))
    for cfg in args.configs.split(","):
        P, K = (int(v) for v in cfg.split("x"))
        src, dst, truth, _ = make_problems(P, K, outliers=0.4, noise=1.0, seed=P * 7 + K)
        s32, d32 = src.float().to(device), dst.float().to(device)
        truth_np = truth.numpy()
        s_np, d_np = src.float().numpy(), dst.float().numpy()
        for method in args.methods.split(","):
            eng_ms, fit = _timed(lambda: dg.fit_homographies(s32, d32, method=method, seed=0), args.repeats, device)
            eng_r, eng_p = _rp(fit.inliers.cpu().numpy(), truth_np)

            flag = getattr(cv2, CV_FLAGS[method])

            def cv_loop():
                masks = np.zeros((P, K), bool)
                for p in range(P):
                    _, m = cv2.findHomography(s_np[p], d_np[p], flag, 3.0, maxIters=2000, confidence=0.999)
                    if m is not None:
                        masks[p] = m[:, 0].astype(bool)
                return masks

            cv_ms, cv_masks = _timed(cv_loop, max(1, args.repeats // 2) if P > 100 else args.repeats, torch.device("cpu"))
            cv_r, cv_p = _rp(cv_masks, truth_np)

            row = {
                "problems": P, "rows": K, "method": method, "device": str(device),
                "engine_ms": eng_ms, "engine_recall": eng_r, "engine_precision": eng_p,
                "cv2_ms": cv_ms, "cv2_recall": cv_r, "cv2_precision": cv_p, "cv2_over_engine": cv_ms / eng_ms,
            }
            kor = ""
            if method == "ransac" and args.kornia_max > 0:
                Pk = min(P, args.kornia_max)
                est = kornia.geometry.ransac.RANSAC("homography", inl_th=3.0, max_iter=10, confidence=0.999)
                ks, kd = src.float()[:Pk].to(device), dst.float()[:Pk].to(device)

                def kornia_loop():
                    masks = np.zeros((Pk, K), bool)
                    for p in range(Pk):
                        _, m = est(ks[p], kd[p])
                        masks[p] = m.cpu().numpy().reshape(-1)
                    return masks

                k_ms, k_masks = _timed(kornia_loop, 1 if Pk > 8 else args.repeats, device)
                k_ms *= P / Pk
                k_r, k_p = _rp(k_masks, truth_np[:Pk])
                row.update({"kornia_ms": k_ms, "kornia_recall": k_r, "kornia_precision": k_p,
                            "kornia_over_engine": k_ms / eng_ms, "kornia_extrapolated_from": Pk if Pk < P else None})
                kor = f"{k_ms:10.1f} {k_r:6.3f} {k_p:6.3f} {k_ms / eng_ms:7.1f}" + (" (extrapolated)" if Pk < P else "")
            results.append(row)
            print(f"{P:>4}x{K:<4} {method:>9} | {eng_ms:9.1f} {eng_r:6.3f} {eng_p:6.3f} | {cv_ms:8.1f} {cv_r:6.3f} {cv_p:6.3f} {cv_ms / eng_ms:7.2f} | {kor}")
    meta = {
        "torch": torch.__version__, "kornia": kornia.__version__, "opencv": cv2.__version__,
        "device": str(device), "cpu_threads": torch.get_num_threads(), "machine": platform.machine(),
        "gpu": torch.cuda.get_device_name(0) if device.type == "cuda" else None, "repeats": args.repeats,
        "command": "python benchmarks/bench_engine.py " + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "results": results}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
