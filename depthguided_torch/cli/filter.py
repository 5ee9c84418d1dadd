"""``depthguided filter``: filter correspondences that another tool produced."""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from ..core.check import InvalidInputError
from .common import CLIError, add_filter_options, atomic_savez, filter_from_args, load_depth_file, require_file

__all__ = ["add_parser", "run", "read_matches"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``filter``."""
    p = subparsers.add_parser("filter", help="filter correspondences produced by another tool")
    p.add_argument("matches", help=".npz with kpts0, kpts1 or a text file with x0 y0 x1 y1 per line")
    p.add_argument("--out", required=True, help="result .npz (inliers, labels, weights)")
    p.add_argument("--depth0", help="depth map of image 0 (.npy .npz .pfm 16-bit .png .tif .h5)")
    p.add_argument("--depth1", help="depth map of image 1")
    p.add_argument("--depth-model", help="ONNX monocular depth model (with --image0/--image1)")
    p.add_argument("--depth-family", default="auto", help="depth-anything-v2, midas, depth-pro or auto")
    p.add_argument("--image0", help="image 0 (for --depth-model)")
    p.add_argument("--image1", help="image 1 (for --depth-model)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_filter_options(p)
    p.set_defaults(func=run)
    return p


def read_matches(path: str):
    """``.npz`` with ``kpts0``, ``kpts1`` (``(N, 2)``), or a text file of ``x0 y0 x1 y1`` lines."""
    require_file(path, "matches file")
    try:
        if path.lower().endswith(".npz"):
            with np.load(path) as z:
                if "kpts0" not in z or "kpts1" not in z:
                    raise CLIError(f"matches file {path!r} must hold arrays 'kpts0' and 'kpts1', found {sorted(z.files)}")
                k0, k1 = np.asarray(z["kpts0"], np.float32), np.asarray(z["kpts1"], np.float32)
        else:
            rows = np.loadtxt(path, ndmin=2, dtype=np.float64) if os.path.getsize(path) else np.zeros((0, 4))
            if rows.shape[1] != 4:
                raise CLIError(f"matches file {path!r} must have 4 columns (x0 y0 x1 y1), got {rows.shape[1]}")
            k0, k1 = rows[:, :2].astype(np.float32), rows[:, 2:].astype(np.float32)
    except CLIError:
        raise
    except Exception as exc:  # unreadable / corrupt
        raise CLIError(f"cannot read matches file {path!r}: {exc}") from exc
    if k0.ndim != 2 or k0.shape[1] != 2 or k0.shape != k1.shape:
        raise CLIError(f"matches file {path!r}: kpts0 and kpts1 must both be (N, 2), got {k0.shape} and {k1.shape}")
    if not (np.isfinite(k0).all() and np.isfinite(k1).all()):
        raise CLIError(f"matches file {path!r} holds NaN or infinite coordinates")
    return k0, k1



def run(args) -> int:
    import torch

    k0, k1 = read_matches(args.matches)
    flt = filter_from_args(args)
    depth0 = depth1 = None
    if (args.depth0 is None) != (args.depth1 is None):
        raise CLIError("give both --depth0 and --depth1, or neither")
    if args.depth0 is not None:
        depth0, depth1 = load_depth_file(args.depth0, "--depth0"), load_depth_file(args.depth1, "--depth1")
    elif args.depth_model is not None:
        if args.image0 is None or args.image1 is None:
            raise CLIError("--depth-model needs --image0 and --image1 (the images the matches come from)")
        from ..depth.sources import build_depth_estimator
        from ..matching.images import read_image

        est = build_depth_estimator(require_file(args.depth_model, "depth model"), family=args.depth_family)
        depth0 = est(read_image(args.image0)[None])[0, 0]
        depth1 = est(read_image(args.image1)[None])[0, 0]
    else:
        print("depthguided: warning: no depth given; running the no-depth 2D-local variant", file=sys.stderr)
    try:
        out = flt(torch.from_numpy(k0), torch.from_numpy(k1), depth0, depth1)
    except InvalidInputError as exc:
        if args.depth0 is not None and "extends beyond depth" in str(exc):
            path = args.depth0 if "beyond depth0" in str(exc) else args.depth1
            raise CLIError(f"depth file {path!r} does not cover the matches (it must be the size of their image): {exc}") from exc
        raise
    inl = out.inliers.numpy()
    try:
        atomic_savez(args.out, kpts0=k0, kpts1=k1, inliers=inl, labels0=out.labels0.numpy(), labels1=out.labels1.numpy(),
                      weights=out.weights.detach().numpy(), depth_used=np.array(out.depth_used))
    except OSError as exc:
        raise CLIError(f"cannot write --out {args.out!r}: {exc.strerror or exc}") from exc
    summary = {"matches": int(len(inl)), "kept": int(inl.sum()), "clusters0": int(out.num_clusters[0]),
               "clusters1": int(out.num_clusters[1]), "depth_used": bool(out.depth_used), "method": args.method,
               "local": bool(args.local), "strategy": args.strategy, "out": args.out}
    if args.json:
        print(json.dumps(summary))
    else:
        # epipolar_local runs no clustering (FilterResult.num_clusters is 0 there)
        clusters = "" if args.strategy != "paper" else f", {summary['clusters0']}/{summary['clusters1']} clusters"
        print(f"kept {summary['kept']} of {summary['matches']} matches ({args.method}, {args.strategy}, "
              f"{'depth-guided' if out.depth_used else ('2D-local' if args.local else 'global')}{clusters}) -> {args.out}")
    return 0

