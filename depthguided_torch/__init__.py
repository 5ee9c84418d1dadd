"""depthguided_torch: depth-guided local outlier rejection for feature matches.

Pixel convention: coordinates are ``(x, y)`` with integer values at pixel centres (OpenCV's);
see :mod:`depthguided_torch.core.geometry`.
"""
from .allocator import keep_freed_memory
from .core.check import InvalidInputError
from .core.filter import STRATEGIES, DepthGuidedFilter, FilterResult, default_conf, depth_guided_filter
from .core.lifting import normalize_depth, sample_depth
from .core.robust import METHODS, HomographyFit, fit_homographies
from .depth.errors import DepthModelError, DepthModelNotFoundError
from .depth.families import DEPTH_FAMILIES
from .depth.files import DepthFileError, DepthFileNotFoundError, load_depth, save_depth
from .depth.onnx_models import detect_depth_family
from .depth.sources import OnnxDepth, TorchDepth, build_depth_estimator
from .matching.features import (
    FEATURE_TYPES,
    ExtractMatchResult,
    IndexMatches,
    Features,
    MatchedPoints,
    Matches,
    extract_and_match,
    extract_features,
    filtered_kornia_matches,
    filtered_lightglue_matches,
    match_descriptors,
    matched_coordinates,
    matches_from_kornia,
    matches_from_lightglue,
)
from .matching.pipeline import DepthGuidedMatcher, MatchResult
from .sfm.drivers import VerifySummary, verify_colmap_database, verify_hloc  # pycolmap / h5py load only when called

__version__ = "0.1.0"

__all__ = [
    "InvalidInputError",
    "METHODS",
    "HomographyFit",
    "fit_homographies",
    "STRATEGIES",
    "DepthGuidedFilter",
    "FilterResult",
    "default_conf",
    "depth_guided_filter",
    "sample_depth",
    "normalize_depth",
    "OnnxDepth",
    "TorchDepth",
    "build_depth_estimator",
    "detect_depth_family",
    "DEPTH_FAMILIES",
    "DepthModelError",
    "DepthModelNotFoundError",
    "load_depth",
    "save_depth",
    "DepthFileError",
    "DepthFileNotFoundError",
    "FEATURE_TYPES",
    "Features",
    "Matches",
    "MatchedPoints",
    "ExtractMatchResult",
    "extract_features",
    "match_descriptors",
    "matched_coordinates",
    "matches_from_lightglue",
    "matches_from_kornia",
    "filtered_lightglue_matches",
    "filtered_kornia_matches",
    "IndexMatches",
    "extract_and_match",
    "DepthGuidedMatcher",
    "MatchResult",
    "verify_colmap_database",
    "verify_hloc",
    "VerifySummary",
    "keep_freed_memory",
]
