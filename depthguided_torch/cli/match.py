"""``depthguided match``: images -> SIFT matches -> depth-guided filter, one pair or a pairs file."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .common import CLIError, add_filter_options, atomic_savez, filter_from_args, load_depth_file, require_file

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``match``."""
    p = subparsers.add_parser("match", help="images -> SIFT matches -> depth-guided filter")
    p.add_argument("image0", nargs="?", help="image 0")
    p.add_argument("image1", nargs="?", help="image 1")
    p.add_argument("--out", help="result .npz (single pair)")
    p.add_argument("--pairs", help="pairs file: 'IMAGE0 IMAGE1 [DEPTH0 DEPTH1]' per line")
    p.add_argument("--out-dir", help="results folder for --pairs")
    p.add_argument("--resume", action="store_true", help="skip pairs whose result exists")
    p.add_argument("--keep-going", action="store_true", help="report a failing pair and continue")
    p.add_argument("--batch-size", type=int, default=4, help="pairs of equal size per batch")
    p.add_argument("--depth-model", help="ONNX monocular depth model")
    p.add_argument("--depth-family", default="auto", help="depth-anything-v2, midas, depth-pro or auto")
    p.add_argument("--depth0", help="depth map of image 0")
    p.add_argument("--depth1", help="depth map of image 1")
    p.add_argument("--num-features", type=int, default=4000)
    p.add_argument("--ratio", type=float, default=0.8, help="ratio test")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--plot", help="figure of kept and rejected matches (.png)")
    p.add_argument("--json", action="store_true")
    add_filter_options(p)
    p.set_defaults(func=run)
    return p


def _match_arrays(res, b: int) -> dict:
    """The saved arrays of pair ``b`` of a :class:`~depthguided_torch.matching.pipeline.MatchResult`."""
    m = res.mask[b].cpu()
    f = res.filter
    cpu = lambda t: t[b].detach().cpu()[m].numpy()
    keys0 = res.features0.keypoints[b][res.features0.mask[b]].cpu().numpy()
    keys1 = res.features1.keypoints[b][res.features1.mask[b]].cpu().numpy()
    return {
        "kpts0": cpu(res.kpts0), "kpts1": cpu(res.kpts1), "inliers": cpu(res.inliers),
        "labels0": cpu(f.labels0), "labels1": cpu(f.labels1), "weights": cpu(f.weights),
        "keypoints0": keys0, "keypoints1": keys1, "depth_used": np.array(f.depth_used),
        "timings": np.array(json.dumps(res.timings)),
    }


def _build_matcher(args):
    from ..matching.pipeline import DepthGuidedMatcher

    depth = None
    if args.depth_model is not None:
        from ..depth.sources import build_depth_estimator

        depth = build_depth_estimator(require_file(args.depth_model, "depth model"), family=args.depth_family, device=args.device)
    return DepthGuidedMatcher(depth=depth, num_features=args.num_features, ratio=args.ratio, filter=filter_from_args(args), device=args.device)


def run(args) -> int:
    import torch

    from ..matching.images import read_image

    if args.pairs is None and (args.image0 is None or args.image1 is None):
        raise CLIError("give IMAGE0 IMAGE1, or --pairs PAIRS.txt with --out-dir DIR")
    if args.pairs is not None and (args.image0 is not None or args.out is not None):
        raise CLIError("--pairs takes its images from the pairs file and writes to --out-dir; drop IMAGE0 IMAGE1 and --out")
    if (args.depth0 is None) != (args.depth1 is None):
        raise CLIError("give both --depth0 and --depth1, or neither")
    if args.depth_model is not None and args.depth0 is not None:
        raise CLIError("give --depth-model or --depth0/--depth1, not both")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise CLIError(f"--device {args.device}: CUDA is not available on this machine")
    matcher = _build_matcher(args)
    if matcher.depth is None and args.depth0 is None and (args.pairs is None):
        print("depthguided: warning: no depth source; running the no-depth 2D-local variant", file=sys.stderr)
    if args.pairs is not None:
        return _match_pairs(args, matcher)
    if args.out is None:
        raise CLIError("give --out RESULT.npz")
    im0, im1 = read_image(args.image0), read_image(args.image1)
    d0 = d1 = None
    if args.depth0 is not None:
        d0, d1 = load_depth_file(args.depth0, "--depth0"), load_depth_file(args.depth1, "--depth1")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = matcher(im0, im1, d0, d1)
    arrays = _match_arrays(res, 0)
    atomic_savez(args.out, **arrays)
    if args.plot:
        from ..viz import plot_matches

        plot_matches(im0.permute(1, 2, 0).numpy(), im1.permute(1, 2, 0).numpy(), arrays["kpts0"], arrays["kpts1"], arrays["inliers"], save=args.plot)
    summary = {"putative": int(len(arrays["inliers"])), "kept": int(arrays["inliers"].sum()), "depth_used": bool(res.filter.depth_used),
               "timings": res.timings, "out": args.out, "plot": args.plot}
    if args.json:
        print(json.dumps(summary))
    else:
        stages = ", ".join(f"{k} {v:.2f}s" for k, v in res.timings.items())
        print(f"kept {summary['kept']} of {summary['putative']} putative matches -> {args.out} ({stages})")
    return 0


def _match_pairs(args, matcher) -> int:
    import warnings

    import torch

    from ..batch import read_pairs_file, run_pairs
    from ..matching.images import read_image

    if args.out_dir is None:
        raise CLIError("--pairs needs --out-dir DIR")
    pairs = read_pairs_file(args.pairs)

    def load(p):
        im0, im1 = read_image(p.image0), read_image(p.image1)
        d0 = d1 = None
        if p.depth0 is not None:
            d0, d1 = load_depth_file(p.depth0, "depth0"), load_depth_file(p.depth1, "depth1")
        return {"im0": im0, "im1": im1, "d0": d0, "d1": d1,
                "size_key": (tuple(im0.shape), tuple(im1.shape), d0 is not None)}

    def process(items):
        stack = lambda key: torch.stack([it[key] for it in items]) if items[0][key] is not None else None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = matcher(stack("im0"), stack("im1"), stack("d0"), stack("d1"))
        return [_match_arrays(res, b) for b in range(len(items))]

    summary = run_pairs(pairs, load, process, args.out_dir, resume=args.resume, keep_going=args.keep_going,
                        batch_size=args.batch_size, progress=not args.json)
    if args.json:
        print(json.dumps(summary.as_dict()))
    else:
        print(summary.line(args.out_dir))
        for name, err in summary.errors.items():
            print(f"  failed {name}: {err}", file=sys.stderr)
    return 0 if summary.failed == 0 else 1

