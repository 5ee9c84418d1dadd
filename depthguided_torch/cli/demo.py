"""``depthguided demo``: the Motorcycle pair, the recommended strategy and the peers (no download)."""

from __future__ import annotations

import argparse
import json
import os

from .common import CLIError

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``demo``."""
    p = subparsers.add_parser("demo", help="run the method on the Middlebury Motorcycle pair (no download)")
    p.add_argument("--out-dir", default="depthguided_demo", help="folder for the figure")
    p.add_argument("--num-features", type=int, default=4000)
    p.add_argument("--threshold", type=float, default=3.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--depth", choices=["inverse", "disparity"], default="inverse", help="depth value: 1/(d+doffs) or disparity")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-figure", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    import torch

    from ..evaluation.demo import run_demo

    # checked before the (slow) matching step
    try:
        dev = torch.device(args.device)
    except (RuntimeError, TypeError) as exc:
        raise CLIError(f"--device must be 'cpu' or 'cuda[:N]', got {args.device!r}") from exc
    if dev.type not in ("cpu", "cuda"):
        raise CLIError(f"--device must be 'cpu' or 'cuda[:N]', got {args.device!r}")
    if dev.type == "cuda" and (not torch.cuda.is_available() or (dev.index or 0) >= torch.cuda.device_count()):
        raise CLIError(f"--device {args.device!r}: no such CUDA device (torch.cuda.is_available() is {torch.cuda.is_available()})")
    if os.path.exists(args.out_dir) and not os.path.isdir(args.out_dir):
        raise CLIError(f"--out-dir {args.out_dir!r} exists and is not a folder")

    res = run_demo(args.out_dir, num_features=args.num_features, threshold=args.threshold, seed=args.seed,
                   depth=args.depth, device=args.device, figure=not args.no_figure)
    if args.json:
        print(json.dumps({k: v for k, v in res.items() if k != "table"}, indent=1, default=float))
        return 0
    print(f"Middlebury Motorcycle (scikit-image), kornia SIFT: {res['num_putative']} putative matches, "
          f"{res['num_true']} true by the ground-truth disparity; depth = "
          f"{'1 / (d + doffs)' if res['depth'] == 'inverse' else 'disparity'}; threshold {args.threshold} px")
    print(res["table"])
    print(f"matching {res['seconds_matching']:.1f} s, filtering ({res['num_filter_runs']} runs) {res['seconds_filtering']:.1f} s")
    if res["figure"]:
        print(f"figure (TP / FN / FP / TN: global RANSAC, the paper's recipe, the recommended strategy): {res['figure']}")
    print(res["recommendation"])
    return 0

