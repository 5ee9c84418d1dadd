"""Benchmark: how ``verify_colmap_database`` batches pairs, on pairs of different sizes.

Side by side in one run, on pycolmap-generated databases of the same cameras with fewer or more
3D points (so fewer or more matches a pair): ``pycolmap.verify_matches``, then
``dg.verify_colmap_database`` (2D mode, the default options) with

* 16 pairs a batch whatever their size (the rule before session 22: ``batch_size=16``, no match
  budget), in one process and in a pool of ``--processes`` workers;
* batches of at most ``batch_size=256`` pairs and ``batch_matches`` putative matches, for every
  budget of ``--budgets`` (the default, 60,000 since session 26, and 20,000, the default of
  sessions 22-25), in one process and in the default pool (``processes=None``).

``--depth`` verifies with exact depth per keypoint (the depth of its 3D point), as
``bench_verify.py``'s depth rows; the default is the 2D mode.

Every configuration runs ``--repeats`` times in turn; the table gives medians (seconds) and the
JSON every sample. Usage::

    python benchmarks/bench_verify_batches.py [--points 900,150,60] [--images 24] [--repeats 3] [--budgets 60000,20000] [--depth]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import depthguided_torch as dg
from depthguided_torch.evaluation.colmap_scenes import exact_depth, synthetic_database
from depthguided_torch.sfm.processes import auto_processes


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--points", default="900,150,60", help="3D points of each scene (comma-separated)")
    p.add_argument("--images", type=int, default=24)
    p.add_argument("--noise", type=float, default=0.7)
    p.add_argument("--processes", type=int, default=2, help="workers of the '16 pairs' pool rows")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--budgets", default="60000,20000", help="batch_matches of the budget rows (comma-separated)")
    p.add_argument("--depth", action="store_true", help="exact depth per keypoint (default: the 2D mode)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_verify_batches.json"))
    args = p.parse_args(argv)
    import pycolmap

    work = tempfile.mkdtemp(prefix="bench_verify_batches_")
    rows = []
    default_pool = auto_processes(None, "cpu", 2**31)
    try:
        for points in (int(x) for x in args.points.split(",")):
            base = os.path.join(work, f"base_{points}.db")
            rec = synthetic_database(base, images=args.images, points=points, inlier_ratio=0.55, noise=args.noise, seed=1)
            depth = exact_depth(rec) if args.depth else None
            names = sorted(im.name for im in rec.images.values())
            pairs_txt = os.path.join(work, "pairs.txt")
            with open(pairs_txt, "w") as f:
                f.writelines(f"{a} {b}\n" for i, a in enumerate(names) for b in names[i + 1:])

            def ours(base=base, depth=depth, **kw):
                path = os.path.join(work, "ours.db")
                shutil.copy(base, path)
                point_depth = None if depth is None else (lambda name, kpts, wh: depth[name])
                t = time.perf_counter()
                summary = dg.verify_colmap_database(path, progress=False, point_depth=point_depth, **kw)
                return time.perf_counter() - t, summary

            def colmap(base=base, pairs_txt=pairs_txt):
                path = os.path.join(work, "colmap.db")
                shutil.copy(base, path)
                t = time.perf_counter()
                pycolmap.verify_matches(path, pairs_txt)
                return time.perf_counter() - t, None

            _, summary = ours(processes=1)  # warm-up, and the scene's size
            cases = {
                "pycolmap": colmap,
                "16 pairs, 1 process": lambda: ours(batch_size=16, batch_matches=10**9, processes=1),
                f"16 pairs, {args.processes} processes": lambda: ours(batch_size=16, batch_matches=10**9, processes=args.processes),
            }
            for budget in (int(b) for b in args.budgets.split(",")):
                cases[f"budget {budget}, 1 process"] = lambda budget=budget: ours(batch_matches=budget, processes=1)
                cases[f"budget {budget}, default pool ({default_pool})"] = lambda budget=budget: ours(batch_matches=budget)
            samples = {k: [] for k in cases}
            for _ in range(args.repeats):
                for k, f in cases.items():
                    samples[k].append(f()[0])
            medians = {k: sorted(v)[len(v) // 2] for k, v in samples.items()}
            rows.append({"points": points, "pairs": summary.pairs, "matches_per_pair": summary.matches / max(summary.pairs, 1),
                         "median_s": medians, "samples_s": samples})
    finally:
        shutil.rmtree(work, ignore_errors=True)

    labels = list(rows[0]["median_s"]) if rows else []
    print("matches a pair | " + " | ".join(labels))
    for r in rows:
        print(f"{r['matches_per_pair']:14.0f} | " + " | ".join(f"{r['median_s'][k]:.2f} s" for k in labels))
    meta = {"command": "python benchmarks/bench_verify_batches.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": platform.machine(), "cpu_threads": os.cpu_count(), "default_pool": default_pool,
            "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None, "repeats": args.repeats,
            "depth": "exact" if args.depth else None}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
