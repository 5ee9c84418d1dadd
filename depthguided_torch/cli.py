"""Command line: ``depthguided demo | filter | match | eval``.

Every user error (missing or unreadable file, wrong shape, bad option) prints one clear line
``depthguided: error: ...`` and exits with code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import List, Optional

import numpy as np

from .validation import InvalidInputError

__all__ = ["main", "build_parser"]


class CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


# ----------------------------------------------------------------------------- shared options
def _add_filter_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("filter options (defaults: the paper's)")
    g.add_argument("--method", default="ransac", choices=["ransac", "lmeds", "magsac++"], help="robust estimator")
    g.add_argument("--global", dest="local", action="store_false", help="conventional baseline: one model on all matches")
    g.add_argument("--threshold", type=float, default=3.0, help="inlier threshold in pixels (MAGSAC++: max sigma)")
    g.add_argument("--depth-range", type=float, default=100.0, help="depth is normalised to [0, RANGE]")
    g.add_argument("--eps", type=float, default=None, help="DBSCAN radius (default 0.3 * depth range)")
    g.add_argument("--min-samples", type=int, default=10, help="DBSCAN min_samples")
    g.add_argument("--strategy", default="paper", help="filter strategy (see depthguided_torch.STRATEGIES)")
    g.add_argument("--seed", type=int, default=0, help="random seed of the robust fits")


def _filter_from_args(args):
    from .filter import DepthGuidedFilter

    return DepthGuidedFilter(
        method=args.method, threshold=args.threshold, depth_range=args.depth_range, eps=args.eps,
        min_samples=args.min_samples, local=args.local, strategy=args.strategy, seed=args.seed,
    )


def _require_file(path: str, what: str) -> str:
    if not os.path.exists(path):
        raise CLIError(f"{what} {path!r} does not exist")
    if not os.path.isfile(path):
        raise CLIError(f"{what} {path!r} is not a file")
    return path


def _atomic_savez(path: str, **arrays) -> None:
    from .batch import atomic_savez

    atomic_savez(path, **arrays)


# ----------------------------------------------------------------------------- demo
def _cmd_demo(args) -> int:
    import torch

    from .demo import run_demo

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
    print(f"matching {res['seconds_matching']:.1f} s, filtering (9 runs) {res['seconds_filtering']:.1f} s")
    if res["figure"]:
        print(f"figure (TP / FN / FP / TN, global vs depth-guided RANSAC): {res['figure']}")
    return 0


# ----------------------------------------------------------------------------- filter
def read_matches(path: str):
    """``.npz`` with ``kpts0``, ``kpts1`` (``(N, 2)``), or a text file of ``x0 y0 x1 y1`` lines."""
    _require_file(path, "matches file")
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


def _load_depth_file(path: str, name: str):
    from .depth_io import load_depth

    _require_file(path, f"{name} file")
    return load_depth(path)


def _cmd_filter(args) -> int:
    import torch

    k0, k1 = read_matches(args.matches)
    flt = _filter_from_args(args)
    depth0 = depth1 = None
    if (args.depth0 is None) != (args.depth1 is None):
        raise CLIError("give both --depth0 and --depth1, or neither")
    if args.depth0 is not None:
        depth0, depth1 = _load_depth_file(args.depth0, "--depth0"), _load_depth_file(args.depth1, "--depth1")
    elif args.depth_model is not None:
        if args.image0 is None or args.image1 is None:
            raise CLIError("--depth-model needs --image0 and --image1 (the images the matches come from)")
        from .depth_sources import build_depth_estimator
        from .images import read_image

        est = build_depth_estimator(_require_file(args.depth_model, "depth model"), family=args.depth_family)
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
        _atomic_savez(args.out, kpts0=k0, kpts1=k1, inliers=inl, labels0=out.labels0.numpy(), labels1=out.labels1.numpy(),
                      weights=out.weights.detach().numpy(), depth_used=np.array(out.depth_used))
    except OSError as exc:
        raise CLIError(f"cannot write --out {args.out!r}: {exc.strerror or exc}") from exc
    summary = {"matches": int(len(inl)), "kept": int(inl.sum()), "clusters0": int(out.num_clusters[0]),
               "clusters1": int(out.num_clusters[1]), "depth_used": bool(out.depth_used), "method": args.method,
               "local": bool(args.local), "out": args.out}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"kept {summary['kept']} of {summary['matches']} matches ({args.method}, "
              f"{'depth-guided' if out.depth_used else ('2D-local' if args.local else 'global')}, "
              f"{summary['clusters0']}/{summary['clusters1']} clusters) -> {args.out}")
    return 0


# ----------------------------------------------------------------------------- match
def _match_arrays(res, b: int) -> dict:
    """The saved arrays of pair ``b`` of a :class:`~depthguided_torch.pipeline.MatchResult`."""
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
    from .pipeline import DepthGuidedMatcher

    depth = None
    if args.depth_model is not None:
        from .depth_sources import build_depth_estimator

        depth = build_depth_estimator(_require_file(args.depth_model, "depth model"), family=args.depth_family, device=args.device)
    return DepthGuidedMatcher(depth=depth, num_features=args.num_features, ratio=args.ratio, filter=_filter_from_args(args), device=args.device)


def _cmd_match(args) -> int:
    import torch

    from .images import read_image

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
        d0, d1 = _load_depth_file(args.depth0, "--depth0"), _load_depth_file(args.depth1, "--depth1")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = matcher(im0, im1, d0, d1)
    arrays = _match_arrays(res, 0)
    _atomic_savez(args.out, **arrays)
    if args.plot:
        from .viz import plot_matches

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

    from .batch import read_pairs_file, run_pairs
    from .images import read_image

    if args.out_dir is None:
        raise CLIError("--pairs needs --out-dir DIR")
    pairs = read_pairs_file(args.pairs)

    def load(p):
        im0, im1 = read_image(p.image0), read_image(p.image1)
        d0 = d1 = None
        if p.depth0 is not None:
            d0, d1 = _load_depth_file(p.depth0, "depth0"), _load_depth_file(p.depth1, "depth1")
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


# ----------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="depthguided", description="Depth-guided local outlier rejection of feature matches.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run the method on the Middlebury Motorcycle pair (no download)")
    p.add_argument("--out-dir", default="depthguided_demo", help="folder for the figure")
    p.add_argument("--num-features", type=int, default=4000)
    p.add_argument("--threshold", type=float, default=3.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--depth", choices=["inverse", "disparity"], default="inverse", help="depth value: 1/(d+doffs) or disparity")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-figure", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("filter", help="filter correspondences produced by another tool")
    p.add_argument("matches", help=".npz with kpts0, kpts1 or a text file with x0 y0 x1 y1 per line")
    p.add_argument("--out", required=True, help="result .npz (inliers, labels, weights)")
    p.add_argument("--depth0", help="depth map of image 0 (.npy .npz .pfm 16-bit .png .tif .h5)")
    p.add_argument("--depth1", help="depth map of image 1")
    p.add_argument("--depth-model", help="ONNX monocular depth model (with --image0/--image1)")
    p.add_argument("--depth-family", default="auto", help="depth-anything-v2, midas, depth-pro or auto")
    p.add_argument("--image0", help="image 0 (for --depth-model)")
    p.add_argument("--image1", help="image 1 (for --depth-model)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_filter_options(p)
    p.set_defaults(func=_cmd_filter)

    p = sub.add_parser("match", help="images -> SIFT matches -> depth-guided filter")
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
    _add_filter_options(p)
    p.set_defaults(func=_cmd_match)

    from .evaluation import add_eval_parser

    add_eval_parser(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    return run_parsed(build_parser().parse_args(argv))


def run_parsed(args) -> int:
    """Run a parsed sub-command: user errors print one line and return 2, Ctrl-C returns 130."""
    try:
        return args.func(args)
    except (CLIError, InvalidInputError, OSError, ImportError) as exc:
        print(f"depthguided: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("depthguided: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
