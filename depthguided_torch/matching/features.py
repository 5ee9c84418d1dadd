"""Local features and putative matches: kornia SIFT, ratio test, mutual nearest neighbours.

The depth-guided outlier rejection takes *putative* correspondences; this module produces them
from two images (:func:`extract_and_match`), or converts the output of another matcher
(LightGlue, kornia's matchers) into the same padded form, so an SfM pipeline can plug in its own
matcher. Its parts, each in a module of its own and re-exported here:

- :mod:`.extraction`: :func:`extract_features` (the pixel and padding conventions);
- :mod:`.descriptor_matching`: :func:`match_descriptors`;
- :mod:`.converters`: :func:`matched_coordinates`, :func:`matches_from_lightglue`,
  :func:`matches_from_kornia` and the way back (the row order of matched coordinates).

Batching:
    The pairs of a batch share one image size per side: ``image0`` is ``(B, C, H0, W0)`` and
    ``image1`` is ``(B, C, H1, W1)``; the two sides may differ. For images of different sizes,
    call the functions once per size group (or per pair) and pad the results. Descriptor matching
    is batched over the pairs (one distance tensor ``(B, M0, M1)``); no Python loop runs over
    points or pairs.

All functions are pure, keep the input's device, and raise
:class:`~depthguided_torch.core.check.InvalidInputError` for bad input. Timing of the stages is
left to the caller (call :func:`extract_features` and :func:`match_descriptors` separately).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..core.check import (
    InvalidInputError,
    check_choice,
    check_positive,
    check_same_device,
    describe,
)
from .converters import (
    IndexMatches,
    MatchedPoints,
    filtered_kornia_matches,
    filtered_lightglue_matches,
    matched_coordinates,
    matched_rows,
    matches_from_kornia,
    matches_from_lightglue,
)
from .descriptor_matching import Matches, check_ratio, match_descriptors
from .extraction import (
    FEATURE_TYPES,
    Features,
    check_bool,
    check_image_batch,
    extract_features,
)

__all__ = [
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
    "IndexMatches",
    "filtered_lightglue_matches",
    "filtered_kornia_matches",
    "extract_and_match",
    "check_image_batch",
]


class ExtractMatchResult(NamedTuple):
    """Output of :func:`extract_and_match`.

    Shapes:
        features0: :class:`Features` of image 0, ``M0`` keypoints.
        features1: :class:`Features` of image 1, ``M1`` keypoints.
        matches0: ``(B, M0)`` int64 index into ``features1`` rows, ``-1`` = unmatched.
        matching_scores0: ``(B, M0)`` ``1 - ratio`` of each match, 0 for unmatched.
        kpts0_m: ``(B, N, 2)`` matched coordinates in image 0 (rows ordered by keypoint index).
        kpts1_m: ``(B, N, 2)`` matched coordinates in image 1.
        mask: ``(B, N)`` bool, True for a real match.
        scores_m: ``(B, N)`` ``matching_scores0`` of each row, 0 on padding.
    """

    features0: Features
    features1: Features
    matches0: torch.Tensor
    matching_scores0: torch.Tensor
    kpts0_m: torch.Tensor
    kpts1_m: torch.Tensor
    mask: torch.Tensor
    scores_m: torch.Tensor


def extract_and_match(
    image0: torch.Tensor,
    image1: torch.Tensor,
    num_features: int = 4000,
    ratio: float = 0.8,
    mutual: bool = True,
    features: str = "sift",
) -> ExtractMatchResult:
    """Extract features on both images and match them: putative correspondences.

    Equivalent to :func:`extract_features` on each side, :func:`match_descriptors` on the
    descriptors and masks, then :func:`matched_coordinates`. The two sides may differ in size;
    the pairs of a batch share the size of each side. Call the stages separately to time them.

    Args:
        image0: ``(B, C, H0, W0)`` or ``(C, H0, W0)``, ``C`` in {1, 3}, float in ``[0, 1]``.
        image1: ``(B, C, H1, W1)`` or ``(C, H1, W1)``, the same ``B``.
        num_features: maximum keypoints per image.
        ratio: ratio-test threshold in ``(0, 1]``.
        mutual: mutual nearest neighbours (kornia's ``match_smnn``) rather than ``match_snn``.
        features: one of :data:`FEATURE_TYPES`.

    Returns:
        :class:`ExtractMatchResult` with the features of both images, ``matches0`` ``(B, M0)``,
        ``matching_scores0`` ``(B, M0)``, and the padded ``kpts0_m`` ``(B, N, 2)``, ``kpts1_m``
        ``(B, N, 2)``, ``mask`` ``(B, N)`` and ``scores_m`` ``(B, N)``.

    Raises:
        InvalidInputError: for bad images (see :func:`extract_features`), mismatched batch sizes,
            different devices or bad options.
    """
    image0 = check_image_batch("image0", image0)
    image1 = check_image_batch("image1", image1)
    if image1.shape[0] != image0.shape[0]:
        raise InvalidInputError(
            f"image1 must have the batch size of image0 ({image0.shape[0]}), got {describe(image1)}"
        )
    check_same_device(image0=image0, image1=image1)
    num_features = check_positive("num_features", num_features, integer=True)
    ratio = check_ratio(ratio)
    check_bool("mutual", mutual)
    features = check_choice("features", features, FEATURE_TYPES)

    f0 = extract_features(image0, num_features=num_features, features=features)
    f1 = extract_features(image1, num_features=num_features, features=features)
    matches = match_descriptors(f0.descriptors, f1.descriptors, f0.mask, f1.mask, ratio=ratio, mutual=mutual)
    points, b, i0 = matched_rows(f0.keypoints, f1.keypoints, matches.matches0, "matches0")
    scores_m = torch.zeros(points.mask.shape, dtype=matches.scores.dtype, device=points.mask.device)
    scores_m[points.mask] = matches.scores[b, i0]
    return ExtractMatchResult(
        features0=f0,
        features1=f1,
        matches0=matches.matches0,
        matching_scores0=matches.scores,
        kpts0_m=points.kpts0,
        kpts1_m=points.kpts1,
        mask=points.mask,
        scores_m=scores_m,
    )
