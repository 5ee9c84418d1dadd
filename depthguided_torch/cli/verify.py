"""``depthguided verify``: geometric verification of a COLMAP database or of hloc match files."""

from __future__ import annotations

import argparse
import json
import sys

from .common import CLIError, add_filter_options
from .ray_options import add_ray_options, ray_settings, wants_ray

__all__ = ["add_parser", "add_sfm_options", "run", "sfm_options_from_args"]


def add_sfm_options(p: argparse.ArgumentParser) -> None:
    """Depth, device, batch and filter options shared by ``verify`` and ``sfm``."""
    p.add_argument("--depth-dir", help="folder of depth maps matched by image name (any load_depth format)")
    p.add_argument("--depth-model", help="ONNX monocular depth model run over --image-dir")
    p.add_argument("--depth-family", default="auto", help="depth-anything-v2, midas, depth-pro or auto")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--batch-size", type=int, default=256, help="pairs per batch at most")
    p.add_argument("--batch-matches", type=int, default=60000,
                   help="putative matches per batch at most (a pair with more is a batch of its own)")
    p.add_argument("--processes", default="auto",
                   help="CPU processes verifying batches side by side (default auto: one per torch thread when verifying "
                        "on the CPU on Linux, else 1; more than 1 runs on the CPU)")
    p.add_argument("--min-num-inliers", type=int, default=15, help="fewer kept matches make a pair DEGENERATE")
    p.add_argument("--no-calibrated-search", action="store_true",
                   help="with intrinsics, keep COLMAP's rules only: no essential-matrix search where the kept matches are not one "
                        "rigid motion (default: search)")
    p.add_argument("--no-undistort", action="store_true",
                   help="databases: verify the raw keypoints of cameras with lens distortion (default: in the undistorted image)")
    p.add_argument("--overwrite", action="store_true", help="re-verify pairs verified before (default: keep them)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_filter_options(p)
    p.set_defaults(method="magsac++", strategy="epipolar_local")


def sfm_options_from_args(args) -> dict:
    """The keyword options of ``verify_colmap_database`` / ``verify_hloc`` from parsed arguments."""
    if args.depth_dir is not None and args.depth_model is not None:
        raise CLIError("give --depth-dir or --depth-model, not both")
    if args.batch_size < 1:
        raise CLIError(f"--batch-size must be at least 1, got {args.batch_size}")
    if args.batch_matches < 1:
        raise CLIError(f"--batch-matches must be at least 1, got {args.batch_matches}")
    processes = None if args.processes == "auto" else _processes_count(args.processes)
    if args.min_num_inliers < 0:
        raise CLIError(f"--min-num-inliers must be at least 0, got {args.min_num_inliers}")
    filter_conf = {"depth_range": args.depth_range, "min_samples": args.min_samples, "local": args.local}
    if args.eps is not None:
        filter_conf["eps"] = args.eps
    return {"depth_dir": args.depth_dir, "depth_model": args.depth_model, "depth_family": args.depth_family,
                "strategy": args.strategy, "method": args.method, "threshold": args.threshold, "device": args.device,
                "batch_size": args.batch_size, "batch_matches": args.batch_matches, "processes": processes, "min_num_inliers": args.min_num_inliers,
                "calibrated_search": not args.no_calibrated_search, "undistort": not args.no_undistort, "overwrite": args.overwrite, "seed": args.seed, "filter_conf": filter_conf, "progress": not args.json}


def _processes_count(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise CLIError(f"--processes must be 'auto' or a whole number, got {value!r}") from None
    if n < 1:
        raise CLIError(f"--processes must be at least 1, got {value}")
    return n


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``verify``."""
    p = subparsers.add_parser(
        "verify", help="verify the matches of a COLMAP database or of hloc match files with the filter",
        description="Either DATABASE.db (writes its two-view geometries; pairs verified before are kept unless "
                    "--overwrite), or --features F.h5 --matches M.h5 --pairs PAIRS.txt --out FILTERED.h5 "
                    "(hloc's layout; rejected matches -1).")
    p.add_argument("database", nargs="?", help="COLMAP database with keypoints and matches")
    p.add_argument("--pairs", help="pairs file of image names ('NAME0 NAME1' per line); default for a database: every matched pair")
    p.add_argument("--features", help="hloc features.h5")
    p.add_argument("--matches", help="hloc matches.h5")
    p.add_argument("--out", help="filtered matches .h5 (hloc mode)")
    p.add_argument("--image-dir", help="the images (for --depth-model)")
    add_sfm_options(p)
    add_ray_options(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..sfm.drivers import verify_colmap_database, verify_hloc

    hloc = [args.features, args.matches, args.out]
    options = sfm_options_from_args(args)
    if args.depth_model is not None and args.image_dir is None:
        raise CLIError("--depth-model needs --image-dir (the folder of the images it runs on)")
    on_ray = wants_ray(args)
    if on_ray and options["processes"] not in (None, 1):
        raise CLIError("--processes runs a local pool; on Ray, --workers sets how many verify side by side")
    if on_ray and args.database is not None:
        raise CLIError("--ray and --ray-address run hloc mode (--features/--matches/--pairs/--out); "
                       "a COLMAP database takes one writer: verify it without Ray")
    if args.database is not None:
        if any(h is not None for h in hloc):
            raise CLIError("give DATABASE.db, or --features/--matches/--out (hloc mode), not both")
        summary = verify_colmap_database(args.database, pairs=args.pairs, image_dir=args.image_dir, **options)
    else:
        if any(h is None for h in hloc) or args.pairs is None:
            raise CLIError("give DATABASE.db, or --features F.h5 --matches M.h5 --pairs PAIRS.txt --out FILTERED.h5")
        if on_ray:
            from ..distributed.ray_verify import verify_hloc_on_ray

            summary = verify_hloc_on_ray(args.features, args.matches, args.pairs, args.out, image_dir=args.image_dir,
                                         **options, **ray_settings(args))
        else:
            summary = verify_hloc(args.features, args.matches, args.pairs, args.out, image_dir=args.image_dir, **options)
    if args.json:
        print(json.dumps(summary.as_dict()))
    else:
        print(summary.line())
        print(f"  {summary.details()}", file=sys.stderr)
    return 0
