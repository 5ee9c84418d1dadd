"""The options of the verification drivers, defined once.

:func:`~depthguided_torch.sfm.drivers.verify_colmap_database`,
:func:`~depthguided_torch.sfm.drivers.verify_hloc` and
:func:`~depthguided_torch.distributed.ray_verify.verify_hloc_on_ray` take the keyword options of
:class:`VerifyOptions` (each entry point's signature lists them, built from the fields here). The
options are checked once, when they are parsed, before any file is read: an unknown option is an
error that names it, and so are bad values of the filter's options.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass
from typing import Any

from ..core.check import check_positive
from .errors import SfmInputError

__all__ = ["VerifyOptions", "check_depth_choice"]


def check_depth_choice(depth_dir, depth_model, point_depth) -> None:
    """One depth source at most; ``point_depth`` a callable."""
    given = [n for n, v in (("depth_dir", depth_dir), ("depth_model", depth_model), ("point_depth", point_depth)) if v is not None]
    if len(given) > 1:
        raise SfmInputError(f"give one depth source, not {' and '.join(given)}")
    if point_depth is not None and not callable(point_depth):
        raise SfmInputError(f"point_depth must be a callable (name, keypoints, image_wh) -> depth, got {type(point_depth).__name__}")


@dataclass(frozen=True)
class VerifyOptions:
    """The keyword options of the verification drivers (see the module doc).

    Build them with :meth:`parse` (unknown names are errors); the values are checked when built.
    """

    depth_dir: Any = None  # folder of depth maps matched by image name (see .image_depth)
    depth_model: Any = None  # or an ONNX monocular depth model (or a depth module) run over image_dir
    image_dir: Any = None  # the images, for depth_model
    point_depth: Any = None  # or a callable (image name, keypoints (N, 2) in pixel centres, (width, height) or None) -> (N,) depth, NaN invalid
    depth_family: str = "auto"  # depth_model's output: "auto", or the family of depth_model (see .image_depth)
    strategy: str = "epipolar_local"  # the filter's strategy (core.filter.STRATEGIES)
    method: str = "magsac++"  # the filter's robust estimator
    threshold: float = 3.0  # px: the filter's threshold, and the inlier threshold of F / E / H
    seed: int | None = 0  # the filter's seed (an int: reproducible results)
    filter_conf: dict | None = None  # further filter options (depthguided_torch.default_conf; not strategy, method, threshold, seed)
    device: Any = None  # where the filter runs: None = CUDA when available, else the CPU (the CPU with processes > 1)
    batch_size: int = 256  # pairs per batch at most
    batch_matches: int = 60000  # putative matches per batch at most (a pair with more is a batch of its own): about 46 pairs of 1,300 matches, at most batch_size small ones; on the CPU lowered so that the default pool gets two batches per worker (see .drivers._batches)
    processes: int | None = None  # CPU processes verifying batches side by side: None = one per torch thread where the run is on the CPU and workers fork (Linux), else 1; > 1: a local pool, the CPU only (see .processes)
    min_num_inliers: int = 15  # fewer kept matches make a pair DEGENERATE (COLMAP's default)
    calibrated_search: bool = True  # with intrinsics: where E explains fewer than 95 % of F's kept inliers, E searched among all the pair's matches, its inliers kept where it explains more (see .verify)
    undistort: bool = True  # databases: keypoints of cameras with lens distortion verified in the undistorted image (see .distortion); hloc files have no cameras
    overwrite: bool = False  # re-verify pairs verified before (default: keep them; resume)
    progress: bool = True  # show a progress bar (tqdm)

    def __post_init__(self):
        from ..core.check import InvalidInputError
        from ..core.filter import DepthGuidedFilter

        check_depth_choice(self.depth_dir, self.depth_model, self.point_depth)
        check_positive("batch_size", self.batch_size, integer=True)
        check_positive("batch_matches", self.batch_matches, integer=True)
        if self.processes is not None:
            check_positive("processes", self.processes, integer=True)
        check_positive("min_num_inliers", self.min_num_inliers, integer=True, allow_zero=True)
        for key in ("calibrated_search", "undistort", "overwrite", "progress"):
            if not isinstance(getattr(self, key), bool):
                raise SfmInputError(f"{key} must be a bool, got {getattr(self, key)!r}")
        conf = self.filter_conf
        if conf is not None and not isinstance(conf, dict):
            raise SfmInputError(f"filter_conf must be a dict of filter options, got {type(conf).__name__}")
        for key in ("strategy", "method", "threshold", "seed"):
            if key in (conf or {}):
                raise SfmInputError(f"filter_conf must not hold {key!r}: pass it as the argument {key}=")
        try:  # the filter's own checks, once: unknown filter options and bad values name the option
            DepthGuidedFilter(strategy=self.strategy, method=self.method, threshold=self.threshold, seed=self.seed, **(conf or {}))
        except InvalidInputError as exc:
            raise SfmInputError(str(exc)) from None

    @classmethod
    def parse(cls, options: dict, caller: str, **defaults) -> VerifyOptions:
        """The options of ``caller`` from its keyword arguments; ``defaults`` override the fields' defaults."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(options) - set(names))
        if unknown:
            raise SfmInputError(f"{caller}: unknown option{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                                f"valid options: {', '.join(names)}")
        return cls(**{**defaults, **options})

    def verify_kwargs(self) -> dict:
        """The keyword arguments of :func:`~depthguided_torch.sfm.verify.verify_pairs` (but ``device``)."""
        return {"strategy": self.strategy, "method": self.method, "threshold": self.threshold,
                "min_num_inliers": self.min_num_inliers, "seed": self.seed, "filter_conf": self.filter_conf,
                "calibrated_search": self.calibrated_search}

    @classmethod
    def signature_of(cls, func, **defaults) -> inspect.Signature:
        """``func``'s signature with its ``**options`` spelled out as these keyword-only options
        (``defaults`` override the fields' defaults), after its positional parameters."""
        sig = inspect.signature(func)
        own = [p for p in sig.parameters.values() if p.kind != p.VAR_KEYWORD]
        positional = [p for p in own if p.kind != p.KEYWORD_ONLY]
        options = [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=defaults.get(f.name, f.default))
                   for f in dataclasses.fields(cls)]
        return sig.replace(parameters=positional + options + [p for p in own if p.kind == p.KEYWORD_ONLY])
