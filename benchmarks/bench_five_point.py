"""The five-point solver of verification's E search against kornia's ``run_5point``, side by side.

``depthguided_torch.sfm.five_point.five_point_essentials`` (real roots from a sign-change grid,
safeguarded Newton, Sturm-checked, companion fallback) and
``kornia.geometry.epipolar.essential.run_5point`` (companion-matrix eigenvalues) on the same
minimal samples: exact samples of random rigid motions and samples of random correspondences,
``--sizes`` samples a call (the search's slices hold 64 to about 10,000). Prints the median
milliseconds a call (``--repeats`` interleaved runs), the ratio, the real solutions each returns
and the share of kornia's found within 1e-5 (up to sign); writes the JSON.

    python benchmarks/bench_five_point.py [--sizes 64,256,1024,4096] [--repeats 7] [--device cuda] [--out JSON]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from five_point_cases import matched_share, rigid_samples

from depthguided_torch.sfm.five_point import five_point_essentials


def samples(kind: str, B: int, seed: int):
    if kind == "rigid":
        return rigid_samples(B, seed)[:2]
    g = torch.Generator().manual_seed(seed)
    return tuple(0.5 * torch.randn(B, 5, 2, generator=g, dtype=torch.float64) for _ in range(2))


def main(argv=None) -> int:
    from kornia.geometry.epipolar.essential import run_5point

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="64,256,1024,4096")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--device", default="cpu", help="the samples' device (both solvers run there)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_five_point.json"))
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    solvers = {"ours": five_point_essentials, "kornia": run_5point}
    rows = []
    header = f"{'samples':>7} {'kind':>6} | {'ours ms':>8} {'kornia ms':>9} {'kornia/ours':>11} | {'solutions ours':>14} {'kornia':>7} {'matched':>8}"
    print(header)
    print("-" * len(header))
    for B in (int(v) for v in args.sizes.split(",")):
        for kind in ("rigid", "random"):
            y0, y1 = (y.to(device) for y in samples(kind, B, seed=B))
            out = {name: f(y0, y1).cpu() for name, f in solvers.items()}  # warm-up, and the solutions compared
            times = {name: [] for name in solvers}
            for _ in range(args.repeats):
                for name, f in solvers.items():
                    sync()
                    t = time.perf_counter()
                    f(y0, y1)
                    sync()
                    times[name].append((time.perf_counter() - t) * 1000)
            ms = {name: statistics.median(v) for name, v in times.items()}
            count = {name: int(torch.isfinite(E).flatten(2).all(-1).sum()) for name, E in out.items()}
            row = {"samples": B, "kind": kind, "ours_ms": ms["ours"], "kornia_ms": ms["kornia"], "kornia_over_ours": ms["kornia"] / ms["ours"],
                   "solutions_ours": count["ours"], "solutions_kornia": count["kornia"],
                   "kornia_matched_by_ours": matched_share(out["kornia"], out["ours"], 1e-5), "ms_runs": times}
            rows.append(row)
            print(f"{B:7d} {kind:>6} | {ms['ours']:8.2f} {ms['kornia']:9.2f} {row['kornia_over_ours']:11.2f} | "
                  f"{count['ours']:14d} {count['kornia']:7d} {row['kornia_matched_by_ours']:8.4f}")
    meta = {"command": " ".join(["python", "benchmarks/bench_five_point.py", *(argv if argv is not None else sys.argv[1:])]),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "machine": platform.platform(), "repeats": args.repeats,
            "device": str(device), "gpu": torch.cuda.get_device_name(0) if device.type == "cuda" else None}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "results": rows}, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
