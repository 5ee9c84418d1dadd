"""From two images to verified matches in one call: depth, features, matching, the filter.

::

    matcher = DepthGuidedMatcher(depth=OnnxDepth("depth_anything_v2_vits.onnx"))
    res = matcher(image0, image1)            # (B, 3, H, W) float in [0, 1]
    good0 = res.kpts0[res.inliers]           # (n, 2) kept matches of all pairs

Stages (timed per call): ``depth`` (the estimator, unless maps are given), ``features``
(kornia SIFT on both images), ``matching`` (ratio test + mutual nearest neighbours, batched),
``clustering`` (depth sampling, DBSCAN on the CPU, packing) and ``fit`` (one batched robust fit
of all clusters). Everything but DBSCAN runs on the images' device (or ``device``).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Dict, Optional, Union

import torch
from torch import nn

from ..core.check import InvalidInputError, check_choice, check_positive, describe
from ..core.filter import DepthGuidedFilter, FilterResult
from .converters import matched_coordinates
from .descriptor_matching import match_descriptors
from .extraction import FEATURE_TYPES, Features, check_image_batch, extract_features

__all__ = ["MatchResult", "DepthGuidedMatcher"]


@dataclass
class MatchResult:
    """Output of :class:`DepthGuidedMatcher` for ``B`` pairs.

    Attributes:
        kpts0, kpts1: ``(B, M, 2)`` putative matches (padded; pixel centres at integers).
        mask: ``(B, M)`` bool, real putative matches.
        inliers: ``(B, M)`` bool, the matches the filter keeps.
        filter: the :class:`~depthguided_torch.core.filter.FilterResult` (clusters, weights, models).
        features0, features1: keypoints and descriptors of every image.
        matches0: ``(B, M0)`` index into ``features1`` of each keypoint of image 0, -1 unmatched.
        depth0, depth1: ``(B, 1, H, W)`` depth maps used (None when no depth source was given).
        timings: seconds per stage: ``depth``, ``features``, ``matching``, ``clustering``, ``fit``.
    """

    kpts0: torch.Tensor
    kpts1: torch.Tensor
    mask: torch.Tensor
    inliers: torch.Tensor
    filter: FilterResult
    features0: Features
    features1: Features
    matches0: torch.Tensor
    depth0: Optional[torch.Tensor] = None
    depth1: Optional[torch.Tensor] = None
    timings: Dict[str, float] = field(default_factory=dict)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class DepthGuidedMatcher(nn.Module):
    """Images -> putative SIFT matches -> depth-guided outlier rejection.

    Args:
        depth: a depth estimator (:class:`~depthguided_torch.OnnxDepth`,
            :class:`~depthguided_torch.TorchDepth`, any module mapping ``(B, 3, H, W)`` images to
            ``(B, 1, H, W)`` depth) or None. Explicit ``depth0``/``depth1`` maps override it.
            Without either, the no-depth 2D-local variant runs (with a one-time warning).
        features: ``"sift"`` (kornia's scale-space SIFT) or ``"sift_patch"``.
        num_features: keypoints per image.
        ratio: ratio-test threshold.
        mutual: mutual nearest neighbours.
        filter: a :class:`~depthguided_torch.DepthGuidedFilter` (default: the paper's settings).
        device: where to run (default: the images' device).
    """

    def __init__(
        self,
        depth: Optional[nn.Module] = None,
        features: str = "sift",
        num_features: int = 4000,
        ratio: float = 0.8,
        mutual: bool = True,
        filter: Optional[DepthGuidedFilter] = None,
        device: Union[None, str, torch.device] = None,
    ):
        super().__init__()
        check_choice("features", features, FEATURE_TYPES)
        check_positive("num_features", num_features, integer=True)
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0 < ratio <= 1:
            raise InvalidInputError(f"ratio must be a number in (0, 1], got {ratio!r}")
        if not isinstance(mutual, bool):
            raise InvalidInputError(f"mutual must be a bool, got {describe(mutual)}")
        if depth is not None and not callable(depth):
            raise InvalidInputError(f"depth must be a depth estimator (a callable module) or None, got {describe(depth)}")
        if filter is not None and not isinstance(filter, DepthGuidedFilter):
            raise InvalidInputError(f"filter must be a DepthGuidedFilter or None, got {describe(filter)}")
        self.depth = depth
        self.features = features
        self.num_features = num_features
        self.ratio = float(ratio)
        self.mutual = mutual
        self.filter = filter if filter is not None else DepthGuidedFilter()
        self.device = torch.device(device) if device is not None else None
        self._warned_no_depth = False

    def _depth_maps(self, image0, image1, depth0, depth1, timings):
        if (depth0 is None) != (depth1 is None):
            raise InvalidInputError("give both depth0 and depth1, or neither")
        t = time.perf_counter()
        if depth0 is None and self.depth is not None:
            rgb = lambda im: im.expand(-1, 3, -1, -1) if im.shape[1] == 1 else im
            depth0, depth1 = self.depth(rgb(image0)), self.depth(rgb(image1))
        elif depth0 is None and self.filter.conf["local"] and not self._warned_no_depth:
            warnings.warn("DepthGuidedMatcher: no depth source; running the no-depth 2D-local variant", stacklevel=3)
            self._warned_no_depth = True
        if depth0 is not None:
            depth0 = self._check_depth("depth0", depth0, image0)
            depth1 = self._check_depth("depth1", depth1, image1)
        _sync(image0.device)
        timings["depth"] = time.perf_counter() - t
        return depth0, depth1

    @staticmethod
    def _check_depth(name, depth, image):
        if not isinstance(depth, torch.Tensor):
            raise InvalidInputError(f"{name} must be a tensor (B, 1, H, W), (B, H, W) or (H, W), got {describe(depth)}")
        d = depth
        if d.ndim == 2:
            d = d[None, None]
        elif d.ndim == 3:
            d = d[:, None]
        if d.ndim != 4 or d.shape[1] != 1 or d.shape[0] != image.shape[0] or d.shape[-2:] != image.shape[-2:]:
            raise InvalidInputError(
                f"{name} must be (B, 1, H, W) matching its image {tuple(image.shape[:1]) + (1,) + tuple(image.shape[-2:])}, got {describe(depth)}"
            )
        return d.to(image.device)

    def forward(
        self,
        image0: torch.Tensor,
        image1: torch.Tensor,
        depth0: Optional[torch.Tensor] = None,
        depth1: Optional[torch.Tensor] = None,
    ) -> MatchResult:
        """Match ``image0`` ``(B, C, H0, W0)`` to ``image1`` ``(B, C, H1, W1)`` (or single images)."""
        image0 = check_image_batch("image0", image0)
        image1 = check_image_batch("image1", image1)
        if image0.shape[0] != image1.shape[0]:
            raise InvalidInputError(f"image0 and image1 must hold the same number of images, got {image0.shape[0]} and {image1.shape[0]}")
        device = self.device or image0.device
        image0, image1 = image0.to(device), image1.to(device)
        timings: Dict[str, float] = {}
        depth0, depth1 = self._depth_maps(image0, image1, depth0, depth1, timings)

        t = time.perf_counter()
        f0 = extract_features(image0, num_features=self.num_features, features=self.features)
        f1 = extract_features(image1, num_features=self.num_features, features=self.features)
        _sync(device)
        timings["features"] = time.perf_counter() - t

        t = time.perf_counter()
        matches = match_descriptors(f0.descriptors, f1.descriptors, f0.mask, f1.mask, ratio=self.ratio, mutual=self.mutual)
        pts = matched_coordinates(f0.keypoints, f1.keypoints, matches.matches0)
        _sync(device)
        timings["matching"] = time.perf_counter() - t

        out = self.filter(pts.kpts0, pts.kpts1, depth0, depth1, mask=pts.mask)
        timings.update(out.timings)
        return MatchResult(pts.kpts0, pts.kpts1, pts.mask, out.inliers, out, f0, f1, matches.matches0, depth0, depth1, timings)
