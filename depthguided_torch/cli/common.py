"""What the command groups share: the user-error type, file checks, the filter options."""

from __future__ import annotations

import argparse
import os

__all__ = ["CLIError", "add_filter_options", "filter_from_args", "require_file", "load_depth_file", "atomic_savez"]


class CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def add_filter_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("filter options (defaults: the paper's)")
    g.add_argument("--method", default="ransac", choices=["ransac", "lmeds", "magsac++"], help="robust estimator")
    g.add_argument("--global", dest="local", action="store_false", help="conventional baseline: one model on all matches")
    g.add_argument("--threshold", type=float, default=3.0, help="inlier threshold in pixels (MAGSAC++: max sigma)")
    g.add_argument("--depth-range", type=float, default=100.0, help="depth is normalised to [0, RANGE]")
    g.add_argument("--eps", type=float, default=None, help="DBSCAN radius (default 0.3 * depth range)")
    g.add_argument("--min-samples", type=int, default=10, help="DBSCAN min_samples")
    g.add_argument("--strategy", default="paper", help="filter strategy (see depthguided_torch.STRATEGIES)")
    g.add_argument("--seed", type=int, default=0, help="random seed of the robust fits")




def filter_from_args(args):
    from ..core.filter import DepthGuidedFilter

    return DepthGuidedFilter(
        method=args.method, threshold=args.threshold, depth_range=args.depth_range, eps=args.eps,
        min_samples=args.min_samples, local=args.local, strategy=args.strategy, seed=args.seed,
    )



def require_file(path: str, what: str) -> str:
    if not os.path.exists(path):
        raise CLIError(f"{what} {path!r} does not exist")
    if not os.path.isfile(path):
        raise CLIError(f"{what} {path!r} is not a file")
    return path



def load_depth_file(path: str, name: str):
    from ..depth.files import load_depth

    require_file(path, f"{name} file")
    return load_depth(path)



def atomic_savez(path: str, **arrays) -> None:
    """Write ``arrays`` to ``path`` as ``.npz`` atomically (temporary file, then rename)."""
    from ..batch import atomic_savez as _savez

    _savez(path, **arrays)
