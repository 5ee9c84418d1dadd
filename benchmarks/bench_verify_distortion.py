"""Benchmark: database verification when the camera distorts (``verify_colmap_database(undistort=...)``).

pycolmap-generated databases of one SIMPLE_RADIAL camera (focal 1280 px, 1024 x 768, prior focal
length) with radial distortion ``k`` (``--radial``; the generator's points fill the middle half
of the image, where ``k = 1`` moves a keypoint by 7 px at the median and 11 px at most), 0.7 px
noise, 69 % true matches. Side by side on the same database copies:

* ``pycolmap.verify_matches`` (COLMAP's default options: E on undistorted camera coordinates,
  F and H on raw pixels);
* ``dg.verify_colmap_database`` with the default ``undistort=True`` (the filter sees the keypoints
  in the camera's undistorted image, F / H written as raw-pixel fits: :mod:`depthguided_torch.sfm.distortion`);
* the same with ``undistort=False`` (the raw keypoints, as before session 23).

Figures: verification time, micro precision / recall of the inlier matches against the
generator's true matches, and ``pycolmap.incremental_mapping`` on the result (registered images,
mean rotation error after alignment). Usage::

    python benchmarks/bench_verify_distortion.py [--radial 0 0.5 1 2 -1] [--images 12] [--points 600]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for path in (ROOT, ROOT / "benchmarks"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from bench_verify import mapping, precision_recall, write_result

import depthguided_torch as dg
from depthguided_torch.evaluation.colmap_scenes import synthetic_database

COLMAP = "pycolmap.verify_matches"
RUNS = {COLMAP: None, "ours, undistorted (default)": True, "ours, raw keypoints (undistort=False)": False}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--radial", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0, -1.0])
    p.add_argument("--images", type=int, default=12)
    p.add_argument("--points", type=int, default=600)
    p.add_argument("--noise", type=float, default=0.7)
    p.add_argument("--processes", type=int, default=1, help="our verification's processes (1: one process, paired timing)")
    p.add_argument("--no-mapping", action="store_true", help="skip incremental mapping")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_verify_distortion.json"))
    args = p.parse_args(argv)
    import pycolmap

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_verify_distortion_") as work:
        for k in args.radial:
            base = os.path.join(work, f"base_{k}.db")
            rec = synthetic_database(base, images=args.images, points=args.points, inlier_ratio=0.55, noise=args.noise,
                                     seed=1, radial=k)
            names = sorted(im.name for im in rec.images.values())
            pairs_txt = os.path.join(work, "pairs.txt")
            with open(pairs_txt, "w") as f:
                f.writelines(f"{a} {b}\n" for i, a in enumerate(names) for b in names[i + 1:])
            for label, undistort in RUNS.items():
                folder = os.path.join(work, f"{k}_{len(rows)}")
                os.makedirs(folder)
                path = os.path.join(folder, "db.db")
                shutil.copy(base, path)
                t = time.perf_counter()
                if undistort is None:
                    pycolmap.verify_matches(path, pairs_txt)
                else:
                    dg.verify_colmap_database(path, progress=False, processes=args.processes, undistort=undistort)
                row = {"radial": k, "verifier": label, "verify_s": time.perf_counter() - t, **precision_recall(path, rec)}
                if not args.no_mapping:
                    row.update(mapping(path, rec, folder))
                rows.append(row)
                print(f"  k {k}: {label}: P {row['precision']:.4f} R {row['recall']:.4f}", file=sys.stderr, flush=True)
    lines = ["| radial k | verifier | verify s | P | R | registered | rot err deg (mean) |", "|---:|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        rot = f"{r['rotation_err_deg_mean']:.4f}" if r.get("aligned") else "-"
        reg = f"{r['registered']}/{args.images}" if "registered" in r else "-"
        lines.append(f"| {r['radial']} | {r['verifier']} | {r['verify_s']:.2f} | {r['precision']:.4f} | {r['recall']:.4f} | {reg} | {rot} |")
    text = "\n".join(lines)
    print(text)
    import torch

    result = {"command": " ".join(["python", "benchmarks/bench_verify_distortion.py", *(argv if argv is not None else sys.argv[1:])]),
              "images": args.images, "points": args.points, "noise_px": args.noise, "processes": args.processes,
              "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(), "load_average": os.getloadavg(),
              "machine": platform.platform(), "rows": rows, "table": text}
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
