"""Local features and putative matches: kornia SIFT, ratio test, mutual nearest neighbours.

The depth-guided outlier rejection takes *putative* correspondences; this module produces them
from two images, or converts the output of another matcher (LightGlue, kornia's matchers) into
the same padded form, so an SfM pipeline can plug in its own matcher.

Pixel convention:
    Keypoints and correspondences are pixel coordinates ``(x, y)``: ``x`` to the right, ``y``
    down, and integer coordinates are pixel *centres* (the OpenCV convention): the top-left
    pixel covers ``[-0.5, 0.5] x [-0.5, 0.5]`` and its centre is ``(0, 0)``; an image of width
    ``W`` spans ``x`` in ``[-0.5, W - 0.5]``. kornia's LAF centres use this convention; the tests
    check it with a Gaussian blob centred on a known pixel, a horizontal flip
    (``x -> W - 1 - x``) and integer shifts of the image.

Padding convention:
    Batched correspondences are ``(B, N, 2)`` tensors with a ``(B, N)`` bool mask, True for a
    real row. Padded rows hold finite zeros. Keypoints, descriptors and scores of
    :func:`extract_features` follow the same rule, with the real rows first.

Row order of matched coordinates:
    :func:`matched_coordinates`, :func:`matches_from_lightglue` and :func:`matches_from_kornia`
    return, for each pair, one row per match ordered by the index into ``kpts0`` (then by the
    index into ``kpts1`` for the kornia converter, which may hold several matches of one
    keypoint), followed by padding. So the same matches give identical tensors whichever
    converter produced them. ``N`` is the largest number of matches of any pair in the batch.

The way back:
    :func:`filtered_lightglue_matches` and :func:`filtered_kornia_matches` take the filter's
    ``(B, N)`` inliers of those rows back to the matcher's own format: ``matches0`` with ``-1``
    for every rejected match (its score zeroed), or kornia's ``idxs`` / ``batch_indexes`` with
    the rejected rows dropped.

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

from typing import Any, NamedTuple, Optional, Tuple

import torch

from ..core.check import (
    InvalidInputError,
    check_choice,
    check_mask,
    check_points,
    check_positive,
    check_same_device,
    check_unit_images,
    describe,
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
]

#: Feature types accepted by ``features=``:
#:
#: - ``"sift"``: :class:`kornia.feature.SIFTFeatureScaleSpace` with ``descriptor_backend="pyramid"``
#:   (DoG scale-space extrema with sub-pixel refinement, one orientation per keypoint, RootSIFT,
#:   batched; the fastest kornia SIFT on CPU).
#: - ``"sift_patch"``: the same class with ``descriptor_backend="patch"`` (``ScaleSpaceDetector`` and
#:   41 x 41 patches described by ``SIFTDescriptor``).
FEATURE_TYPES: Tuple[str, ...] = ("sift", "sift_patch")

_DESCRIPTOR_DIMS = {"sift": 128, "sift_patch": 128}
_BACKENDS = {"sift": "pyramid", "sift_patch": "patch"}


class Features(NamedTuple):
    """Keypoints of a batch of images, strongest first, real rows before padding.

    Shapes:
        keypoints: ``(B, M, 2)`` float32 pixel coordinates ``(x, y)``, see the module docstring.
        descriptors: ``(B, M, D)`` float32 (``D = 128``, RootSIFT by default, kornia's layout).
        scores: ``(B, M)`` float32 detector responses (absolute DoG), 0 on padding.
        mask: ``(B, M)`` bool, True for a real keypoint.

    ``M`` is the largest number of keypoints found in any image of the batch (at most
    ``num_features``).
    """

    keypoints: torch.Tensor
    descriptors: torch.Tensor
    scores: torch.Tensor
    mask: torch.Tensor


class Matches(NamedTuple):
    """Matches in LightGlue's ``matches0`` form.

    Shapes:
        matches0: ``(B, M0)`` int64, the index into the second set, ``-1`` for unmatched.
        scores: ``(B, M0)`` float, ``1 - ratio`` of each match (higher is better; for a mutual
            match the ratio is the larger of the two directions, as kornia's ``match_smnn``
            reports it), 0 for unmatched rows.
    """

    matches0: torch.Tensor
    scores: torch.Tensor


class MatchedPoints(NamedTuple):
    """Padded matched coordinates; unpacks as ``kpts0_m, kpts1_m, mask = ...``.

    Shapes:
        kpts0: ``(B, N, 2)`` coordinates in image 0, zeros on padding.
        kpts1: ``(B, N, 2)`` the matching coordinates in image 1, zeros on padding.
        mask: ``(B, N)`` bool, True for a real match.
    """

    kpts0: torch.Tensor
    kpts1: torch.Tensor
    mask: torch.Tensor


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


# --------------------------------------------------------------------------------------------
# validation helpers


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise InvalidInputError(f"{name} must be a bool, got {describe(value)}")
    return value


def _check_ratio(value: Any) -> float:
    check_positive("ratio", value)
    if value > 1:
        raise InvalidInputError(f"ratio must be in (0, 1], got {value!r}")
    return float(value)


def check_image_batch(name: str, images: Any) -> torch.Tensor:
    """Return ``(B, C, H, W)`` images, adding a batch dimension to a single ``(C, H, W)`` image."""
    expected = "(B, 3, H, W), (B, 1, H, W), (3, H, W) or (1, H, W)"
    if not isinstance(images, torch.Tensor):
        raise InvalidInputError(f"{name} must be a torch.Tensor of shape {expected}, got {describe(images)}")
    if images.ndim not in (3, 4):
        raise InvalidInputError(f"{name} must have shape {expected}, got {describe(images)}")
    if images.ndim == 3:
        images = images.unsqueeze(0)
    if images.shape[1] not in (1, 3):
        raise InvalidInputError(
            f"{name} must have 1 (grayscale) or 3 (RGB) channels in dimension -3, got {describe(images)}"
        )
    check_unit_images(name, images)
    return images


def _check_descriptors(name: str, value: Any) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise InvalidInputError(f"{name} must be a torch.Tensor of shape (B, M, D), got {describe(value)}")
    if value.ndim != 3:
        raise InvalidInputError(f"{name} must have shape (B, M, D), got {describe(value)}")
    if not value.is_floating_point():
        raise InvalidInputError(f"{name} must be a floating-point tensor, got {describe(value)}")
    if value.numel() > 0 and not bool(torch.isfinite(value).all()):
        raise InvalidInputError(
            f"{name} must be finite (padding holds zeros), got {describe(value)} with NaN or inf"
        )
    return value


def _check_finite_points(name: str, value: Any) -> torch.Tensor:
    check_points(name, value, "(B, M, 2)")
    if value.numel() > 0 and not bool(torch.isfinite(value).all()):
        raise InvalidInputError(
            f"{name} must be finite (padding holds zeros), got {describe(value)} with NaN or inf"
        )
    return value


def _check_index_tensor(name: str, value: Any, expected: str) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise InvalidInputError(
            f"{name} must be an integer torch.Tensor of shape {expected}, got {describe(value)}"
        )
    if value.is_floating_point() or value.is_complex() or value.dtype == torch.bool:
        raise InvalidInputError(f"{name} must be an integer tensor of shape {expected}, got {describe(value)}")
    return value


def _check_range(name: str, value: torch.Tensor, low: int, high: int, what: str) -> None:
    """Every entry of ``value`` lies in ``[low, high)``."""
    if value.numel() == 0:
        return
    lo, hi = int(value.min()), int(value.max())
    if lo < low or hi >= high:
        raise InvalidInputError(
            f"{name} must hold {what} in [{low}, {high - 1}], got {describe(value)} with values in [{lo}, {hi}]"
        )


# --------------------------------------------------------------------------------------------
# features


def _empty_features(batch: int, dim: int, device: torch.device) -> Features:
    return Features(
        keypoints=torch.zeros((batch, 0, 2), dtype=torch.float32, device=device),
        descriptors=torch.zeros((batch, 0, dim), dtype=torch.float32, device=device),
        scores=torch.zeros((batch, 0), dtype=torch.float32, device=device),
        mask=torch.zeros((batch, 0), dtype=torch.bool, device=device),
    )


def extract_features(
    images: torch.Tensor,
    num_features: int = 4000,
    features: str = "sift",
    upright: bool = False,
    rootsift: bool = True,
) -> Features:
    """Detect and describe SIFT keypoints with kornia, for a batch of images of one size.

    RGB images are converted to grayscale (``kornia.color.rgb_to_grayscale``). Computation runs in
    float32 on the images' device, without gradients. An image may yield fewer than
    ``num_features`` keypoints (flat or small images yield none); the output is padded to the
    largest count in the batch.

    kornia runs the batch in one call; its results differ from per-image calls by float rounding
    (below 1e-3 px on the Motorcycle pair) and, rarely, by one borderline detection.

    Args:
        images: ``(B, 3, H, W)`` or ``(B, 1, H, W)`` float in ``[0, 1]``, or one image
            ``(C, H, W)``, which is treated as ``B = 1``.
        num_features: the maximum number of keypoints per image (the strongest are kept).
        features: one of :data:`FEATURE_TYPES`.
        upright: skip the orientation estimation (faster; fine for rectified or upright pairs).
        rootsift: RootSIFT descriptors (default) rather than SIFT.

    Returns:
        :class:`Features` with

        - keypoints: ``(B, M, 2)`` float32 ``(x, y)``, pixel centres at integers.
        - descriptors: ``(B, M, 128)`` float32.
        - scores: ``(B, M)`` float32 detector responses, strongest first.
        - mask: ``(B, M)`` bool, True for real keypoints, which come first.

    Raises:
        InvalidInputError: for a wrong shape, channel count, dtype, values outside ``[0, 1]``,
            non-finite values or an unknown option.
    """
    import kornia

    images = check_image_batch("images", images)
    num_features = check_positive("num_features", num_features, integer=True)
    features = check_choice("features", features, FEATURE_TYPES)
    _check_bool("upright", upright)
    _check_bool("rootsift", rootsift)

    batch, _, height, width = images.shape
    device = images.device
    dim = _DESCRIPTOR_DIMS[features]
    if batch == 0 or height == 0 or width == 0:
        return _empty_features(batch, dim, device)

    gray = images.float()
    if gray.shape[1] == 3:
        gray = kornia.color.rgb_to_grayscale(gray)
    module = kornia.feature.SIFTFeatureScaleSpace(
        num_features,
        upright=upright,
        rootsift=rootsift,
        device=device,
        descriptor_backend=_BACKENDS[features],
    ).eval()
    with torch.no_grad():
        lafs, responses, descriptors = module(gray.contiguous())
        mask = kornia.feature.laf_is_filled(lafs)
        keypoints = kornia.feature.get_laf_center(lafs).float()
        mask = mask & torch.isfinite(keypoints).all(-1)
        # real rows first (kornia already pads at the end; a stable sort keeps its strength order)
        order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)
        mask = mask.gather(1, order)
        keypoints = keypoints.gather(1, order[..., None].expand(-1, -1, 2))
        descriptors = descriptors.float().gather(1, order[..., None].expand(-1, -1, descriptors.shape[-1]))
        responses = responses.float().gather(1, order)
        count = int(mask.sum(1).max()) if mask.numel() else 0
        mask = mask[:, :count]
        keep = mask[..., None]
        keypoints = torch.where(keep, keypoints[:, :count], 0.0)
        descriptors = torch.where(keep, descriptors[:, :count], 0.0)
        responses = torch.where(mask, responses[:, :count], 0.0)
    return Features(keypoints.contiguous(), descriptors.contiguous(), responses.contiguous(), mask.contiguous())


# --------------------------------------------------------------------------------------------
# matching


def _ratio_and_nearest(dist: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Nearest neighbour along the last dim and the first-to-second distance ratio.

    ``dist`` is ``(B, P, Q)`` with ``Q >= 2`` and ``inf`` for invalid pairs. The ratio is ``inf``
    where it is undefined (a non-finite second distance or a zero second distance).
    """
    values, indices = dist.topk(2, dim=-1, largest=False)
    first, second = values[..., 0], values[..., 1]
    defined = torch.isfinite(second) & (second > 0)
    ratio = torch.where(defined, first / torch.where(defined, second, 1.0), float("inf"))
    return ratio, indices[..., 0]


def match_descriptors(
    desc0: torch.Tensor,
    desc1: torch.Tensor,
    mask0: Optional[torch.Tensor] = None,
    mask1: Optional[torch.Tensor] = None,
    ratio: float = 0.8,
    mutual: bool = True,
) -> Matches:
    """Match descriptors by Lowe's ratio test, optionally mutual, batched over pairs.

    Semantics are those of kornia: with ``mutual=False``, :func:`kornia.feature.match_snn` (row
    ``i`` of ``desc0`` matches its nearest row ``j`` of ``desc1`` when ``d1 / d2 <= ratio``, the
    distances to its nearest and second-nearest rows); with ``mutual=True``,
    :func:`kornia.feature.match_smnn` (``i`` and ``j`` are each other's nearest neighbours *and*
    the ratio test passes in both directions). Distances are L2. Like kornia, a ratio equal to
    ``ratio`` passes. A pair with fewer than two valid rows on the searched side (on either side
    when mutual) yields no matches. Masked rows never match or act as neighbours. Descriptors in
    half precision are compared in float32.

    The distance tensor is ``(B, M0, M1)``: 64 MB per pair for 4000 x 4000 in float32.

    Args:
        desc0: ``(B, M0, D)`` descriptors of the first images.
        desc1: ``(B, M1, D)`` descriptors of the second images.
        mask0: ``(B, M0)`` bool, True for real rows (default: all).
        mask1: ``(B, M1)`` bool, True for real rows (default: all).
        ratio: ratio-test threshold in ``(0, 1]``.
        mutual: require mutual nearest neighbours (``match_smnn``) rather than ``match_snn``.

    Returns:
        :class:`Matches` with

        - matches0: ``(B, M0)`` int64, index into ``desc1`` rows, ``-1`` = unmatched.
        - scores: ``(B, M0)`` float (descriptor dtype, at least float32), ``1 - ratio`` of each
          match (the larger ratio of the two directions when mutual), 0 for unmatched.

    Raises:
        InvalidInputError: for wrong shapes, dtypes, devices, non-finite descriptors, mismatched
            batch sizes or descriptor sizes, or bad options.
    """
    _check_descriptors("desc0", desc0)
    _check_descriptors("desc1", desc1)
    device = check_same_device(desc0=desc0, desc1=desc1)
    if desc1.shape[0] != desc0.shape[0]:
        raise InvalidInputError(
            f"desc1 must have the batch size of desc0 ({desc0.shape[0]}), got {describe(desc1)}"
        )
    if desc1.shape[2] != desc0.shape[2]:
        raise InvalidInputError(
            f"desc1 must have the descriptor size of desc0 ({desc0.shape[2]}), got {describe(desc1)}"
        )
    batch, m0, _ = desc0.shape
    m1 = desc1.shape[1]
    mask0 = check_mask("mask0", mask0, (batch, m0), device)
    mask1 = check_mask("mask1", mask1, (batch, m1), device)
    ratio = _check_ratio(ratio)
    _check_bool("mutual", mutual)

    work_dtype = torch.promote_types(torch.promote_types(desc0.dtype, desc1.dtype), torch.float32)
    matches0 = torch.full((batch, m0), -1, dtype=torch.long, device=device)
    scores = torch.zeros((batch, m0), dtype=work_dtype, device=device)
    if batch == 0 or m0 == 0 or m1 < 2 or (mutual and m0 < 2):
        return Matches(matches0, scores)

    with torch.no_grad():
        d0 = desc0.to(work_dtype).masked_fill(~mask0[..., None], 0.0)
        d1 = desc1.to(work_dtype).masked_fill(~mask1[..., None], 0.0)
        dist = torch.cdist(d0, d1)  # (B, M0, M1)
        dist.masked_fill_(~mask0[:, :, None], float("inf")).masked_fill_(~mask1[:, None, :], float("inf"))
        ratio01, nearest1 = _ratio_and_nearest(dist)  # (B, M0)
        keep = mask0 & (ratio01 <= ratio)
        match_ratio = ratio01
        if mutual:
            ratio10, nearest0 = _ratio_and_nearest(dist.transpose(1, 2))  # (B, M1)
            reverse = ratio10.gather(1, nearest1)
            rows = torch.arange(m0, device=device).expand(batch, m0)
            keep = keep & (nearest0.gather(1, nearest1) == rows) & (reverse <= ratio)
            match_ratio = torch.maximum(ratio01, reverse)
        matches0 = torch.where(keep, nearest1, -1)
        scores = torch.where(keep, 1.0 - match_ratio, 0.0).to(work_dtype)
    return Matches(matches0, scores)


def _pad_rows(
    batch_index: torch.Tensor, order_key: torch.Tensor, batch: int
) -> Tuple[torch.Tensor, torch.Tensor, int]:
    """Sort rows by ``(batch_index, order_key)``; return the permutation, each row's slot and ``N``."""
    device = batch_index.device
    perm = torch.argsort(order_key, stable=True)
    perm = perm[torch.argsort(batch_index[perm], stable=True)]
    b_sorted = batch_index[perm]
    counts = torch.bincount(b_sorted, minlength=batch)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(perm.numel(), device=device) - starts[b_sorted]
    n = int(counts.max()) if counts.numel() else 0
    return perm, slot, n


def _scatter_matches(
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    b: torch.Tensor,
    i0: torch.Tensor,
    i1: torch.Tensor,
    slot: torch.Tensor,
    n: int,
) -> MatchedPoints:
    batch = kpts0.shape[0]
    device = kpts0.device
    out0 = torch.zeros((batch, n, 2), dtype=kpts0.dtype, device=device)
    out1 = torch.zeros((batch, n, 2), dtype=kpts1.dtype, device=device)
    mask = torch.zeros((batch, n), dtype=torch.bool, device=device)
    out0[b, slot] = kpts0[b, i0]
    out1[b, slot] = kpts1[b, i1]
    mask[b, slot] = True
    return MatchedPoints(out0, out1, mask)


def _check_pair_points(kpts0: Any, kpts1: Any) -> torch.device:
    _check_finite_points("kpts0", kpts0)
    _check_finite_points("kpts1", kpts1)
    device = check_same_device(kpts0=kpts0, kpts1=kpts1)
    if kpts1.shape[0] != kpts0.shape[0]:
        raise InvalidInputError(f"kpts1 must have the batch size of kpts0 ({kpts0.shape[0]}), got {describe(kpts1)}")
    return device


def _from_matches0(
    kpts0: torch.Tensor, kpts1: torch.Tensor, matches0: Any, name: str
) -> Tuple[MatchedPoints, torch.Tensor, torch.Tensor]:
    """Padded coordinates, plus the (batch, kpts0 index) of each real row in row-major order."""
    device = _check_pair_points(kpts0, kpts1)
    batch, m0 = kpts0.shape[:2]
    expected = f"(B, M0) = {(batch, m0)}"
    _check_index_tensor(name, matches0, expected)
    if tuple(matches0.shape) != (batch, m0):
        raise InvalidInputError(f"{name} must have shape {expected} (the rows of kpts0), got {describe(matches0)}")
    if matches0.device != device:
        raise InvalidInputError(f"{name} must be on {device}, got {describe(matches0)}")
    _check_range(name, matches0, -1, kpts1.shape[1], "indices into kpts1 or -1")
    # nonzero is row-major: rows come sorted by batch, then by index into kpts0
    b, i0 = torch.nonzero(matches0 >= 0, as_tuple=True)
    i1 = matches0[b, i0].long()
    counts = torch.bincount(b, minlength=batch)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(b.numel(), device=device) - starts[b]
    n = int(counts.max()) if counts.numel() else 0
    return _scatter_matches(kpts0, kpts1, b, i0, i1, slot, n), b, i0


def matched_coordinates(kpts0: torch.Tensor, kpts1: torch.Tensor, matches0: torch.Tensor) -> MatchedPoints:
    """Padded matched coordinates from ``matches0`` (the output of :func:`match_descriptors`).

    For each pair, one row per matched keypoint of image 0, in increasing keypoint index,
    then padding (zeros, mask False). ``N`` is the largest match count in the batch.

    Args:
        kpts0: ``(B, M0, 2)`` keypoints of image 0.
        kpts1: ``(B, M1, 2)`` keypoints of image 1.
        matches0: ``(B, M0)`` integer, index into ``kpts1`` rows, ``-1`` = unmatched.

    Returns:
        :class:`MatchedPoints` ``(kpts0_m (B, N, 2), kpts1_m (B, N, 2), mask (B, N))``; each keeps
        the dtype of its keypoints.

    Raises:
        InvalidInputError: for wrong shapes, dtypes, devices or indices out of range.
    """
    return _from_matches0(kpts0, kpts1, matches0, "matches0")[0]


def matches_from_lightglue(kpts0: torch.Tensor, kpts1: torch.Tensor, matches0: torch.Tensor) -> MatchedPoints:
    """Padded matched coordinates from LightGlue-style output.

    LightGlue (and kornia's ``LightGlue`` module) returns ``matches0`` ``(B, M0)``, the index of
    the matching keypoint in image 1 for each keypoint of image 0, ``-1`` = unmatched. This is
    the same operation as :func:`matched_coordinates`; the row order (by index into ``kpts0``)
    is the one of :func:`matches_from_kornia`.

    Args:
        kpts0: ``(B, M0, 2)`` keypoints of image 0 (LightGlue's ``keypoints0``, in pixels).
        kpts1: ``(B, M1, 2)`` keypoints of image 1.
        matches0: ``(B, M0)`` integer, ``-1`` = unmatched.

    Returns:
        :class:`MatchedPoints` ``(kpts0_m (B, N, 2), kpts1_m (B, N, 2), mask (B, N))``.

    Raises:
        InvalidInputError: for wrong shapes, dtypes, devices or indices out of range.
    """
    return _from_matches0(kpts0, kpts1, matches0, "matches0")[0]


def matches_from_kornia(
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    idxs: torch.Tensor,
    batch_indexes: Optional[torch.Tensor] = None,
) -> MatchedPoints:
    """Padded matched coordinates from kornia's ``(idxs, batch_indexes)`` convention.

    kornia's matchers (``match_snn``, ``match_smnn``, ``DescriptorMatcher``, ``LightGlueMatcher``)
    return ``idxs`` ``(K, 2)`` of ``(index into kpts0, index into kpts1)`` for one pair;
    concatenate those of several pairs with ``batch_indexes`` ``(K,)``, the pair of each row.
    ``match_smnn_batched``'s ``(K, 3)`` ``(batch, index0, index1)`` rows are accepted too (with
    ``batch_indexes=None``). Every row of ``idxs`` becomes one output row; for each pair, rows are
    ordered by the index into ``kpts0``, then into ``kpts1``, so matches expressible as LightGlue's
    ``matches0`` give exactly the tensors of :func:`matches_from_lightglue`.

    Args:
        kpts0: ``(B, M0, 2)`` keypoints of image 0 (the rows the indices refer to).
        kpts1: ``(B, M1, 2)`` keypoints of image 1.
        idxs: ``(K, 2)`` or ``(K, 3)`` integer indices.
        batch_indexes: ``(K,)`` integer pair index of each row; required for ``(K, 2)`` idxs
            when ``B > 1``, and ``None`` for ``(K, 3)`` idxs.

    Returns:
        :class:`MatchedPoints` ``(kpts0_m (B, N, 2), kpts1_m (B, N, 2), mask (B, N))``.

    Raises:
        InvalidInputError: for wrong shapes, dtypes, devices, indices out of range, or a
            missing / redundant ``batch_indexes``.
    """
    device = _check_pair_points(kpts0, kpts1)
    batch, m0 = kpts0.shape[:2]
    m1 = kpts1.shape[1]
    _check_index_tensor("idxs", idxs, "(K, 2) or (K, 3)")
    if idxs.ndim != 2 or idxs.shape[1] not in (2, 3):
        raise InvalidInputError(f"idxs must have shape (K, 2) or (K, 3), got {describe(idxs)}")
    if idxs.device != device:
        raise InvalidInputError(f"idxs must be on {device}, got {describe(idxs)}")
    idxs = idxs.long()
    if idxs.shape[1] == 3:
        if batch_indexes is not None:
            raise InvalidInputError(
                "batch_indexes must be None when idxs has shape (K, 3) (its first column is the batch index), "
                f"got {describe(batch_indexes)}"
            )
        b, idxs = idxs[:, 0], idxs[:, 1:]
        name_b = "idxs[:, 0]"
    elif batch_indexes is None:
        if batch != 1:
            raise InvalidInputError(
                f"batch_indexes is required for (K, 2) idxs when kpts0 holds {batch} pairs, got None"
            )
        b = torch.zeros(idxs.shape[0], dtype=torch.long, device=device)
        name_b = "batch_indexes"
    else:
        _check_index_tensor("batch_indexes", batch_indexes, f"(K,) = ({idxs.shape[0]},)")
        if tuple(batch_indexes.shape) != (idxs.shape[0],):
            raise InvalidInputError(
                f"batch_indexes must have shape (K,) = ({idxs.shape[0]},) like idxs, got {describe(batch_indexes)}"
            )
        if batch_indexes.device != device:
            raise InvalidInputError(f"batch_indexes must be on {device}, got {describe(batch_indexes)}")
        b = batch_indexes.long()
        name_b = "batch_indexes"
    _check_range(name_b, b, 0, batch, "pair indices")
    _check_range("idxs[:, -2] (index into kpts0)", idxs[:, 0], 0, m0, "indices into kpts0")
    _check_range("idxs[:, -1] (index into kpts1)", idxs[:, 1], 0, m1, "indices into kpts1")
    key = idxs[:, 0] * max(m1, 1) + idxs[:, 1]
    perm, slot, n = _pad_rows(b, key, batch)
    return _scatter_matches(kpts0, kpts1, b[perm], idxs[perm, 0], idxs[perm, 1], slot, n)


class IndexMatches(NamedTuple):
    """kornia-style index matches after filtering (see :func:`filtered_kornia_matches`).

    Shapes:
        idxs: ``(K', 2)`` or ``(K', 3)`` the kept rows of the input ``idxs``, in their input order.
        batch_indexes: ``(K',)`` the kept rows' pair indices (None when the input had none).
        keep: ``(K,)`` bool, True for the input rows that were kept.
    """

    idxs: torch.Tensor
    batch_indexes: Optional[torch.Tensor]
    keep: torch.Tensor


def _check_inliers(inliers: Any, batch: int, n: int) -> torch.Tensor:
    if not isinstance(inliers, torch.Tensor) or inliers.dtype != torch.bool or inliers.ndim != 2 or inliers.shape[0] != batch:
        raise InvalidInputError(f"inliers must be a (B, N) = ({batch}, N) bool tensor (FilterResult.inliers), got {describe(inliers)}")
    if inliers.shape[1] < n:
        raise InvalidInputError(
            f"inliers must have at least {n} columns (the rows the matches converter produced), got {describe(inliers)}")
    return inliers


def filtered_lightglue_matches(
    matches0: torch.Tensor, inliers: torch.Tensor, scores: Optional[torch.Tensor] = None
) -> Matches:
    """LightGlue's ``matches0`` with the filter's verdict: rejected matches become ``-1``.

    The way back of :func:`matches_from_lightglue`: ``inliers`` is the filter's ``(B, N)`` mask of
    the rows that function produced from the same ``matches0`` (any ``N`` at least as large;
    extra columns are ignored).

    Args:
        matches0: ``(B, M0)`` integer, index into image 1's keypoints, ``-1`` = unmatched.
        inliers: ``(B, N)`` bool, e.g. ``FilterResult.inliers``.
        scores: ``(B, M0)`` float match scores (LightGlue's ``matching_scores0``); None = 1 for
            every match.

    Returns:
        :class:`Matches` ``(matches0 (B, M0) int64, scores (B, M0))``: kept matches unchanged, the
        rejected ones ``-1`` with score 0, unmatched rows ``-1`` with score 0. On the input's device.

    Raises:
        InvalidInputError: wrong shapes, dtypes or devices.
    """
    _check_index_tensor("matches0", matches0, "(B, M0)")
    if matches0.ndim != 2:
        raise InvalidInputError(f"matches0 must have shape (B, M0), got {describe(matches0)}")
    matched = matches0 >= 0
    counts = matched.sum(1)
    n = int(counts.max()) if counts.numel() else 0
    inliers = _check_inliers(inliers, matches0.shape[0], n)
    check_same_device(matches0=matches0, inliers=inliers)
    # the rows of matches_from_lightglue: per pair, the matched keypoints of image 0 in index order
    slot = torch.cumsum(matched.long(), 1) - 1
    kept = matched & inliers.gather(1, slot.clamp(0, max(inliers.shape[1] - 1, 0))) if inliers.shape[1] else matched & False
    if scores is None:
        scores = torch.ones(matches0.shape, dtype=torch.float32, device=matches0.device)
    elif not isinstance(scores, torch.Tensor) or tuple(scores.shape) != tuple(matches0.shape) or not scores.is_floating_point():
        raise InvalidInputError(f"scores must be a float tensor of the shape of matches0 {tuple(matches0.shape)}, got {describe(scores)}")
    check_same_device(matches0=matches0, scores=scores)
    return Matches(torch.where(kept, matches0.long(), -1), torch.where(kept, scores, torch.zeros_like(scores)))


def filtered_kornia_matches(
    idxs: torch.Tensor, inliers: torch.Tensor, batch_indexes: Optional[torch.Tensor] = None
) -> IndexMatches:
    """kornia's index matches with the filter's verdict: the rejected rows dropped.

    The way back of :func:`matches_from_kornia` (the same ``idxs`` and ``batch_indexes``;
    ``inliers`` is the filter's ``(B, N)`` mask of the rows that function produced).

    Args:
        idxs: ``(K, 2)`` ``(index0, index1)`` or ``(K, 3)`` ``(batch, index0, index1)`` integer.
        inliers: ``(B, N)`` bool, e.g. ``FilterResult.inliers``.
        batch_indexes: ``(K,)`` pair of each row, as given to :func:`matches_from_kornia`.

    Returns:
        :class:`IndexMatches` ``(idxs[keep], batch_indexes[keep], keep)``, rows in input order.

    Raises:
        InvalidInputError: wrong shapes, dtypes or devices.
    """
    _check_index_tensor("idxs", idxs, "(K, 2) or (K, 3)")
    if idxs.ndim != 2 or idxs.shape[1] not in (2, 3):
        raise InvalidInputError(f"idxs must have shape (K, 2) or (K, 3), got {describe(idxs)}")
    if not isinstance(inliers, torch.Tensor) or inliers.ndim != 2:
        raise InvalidInputError(f"inliers must be a (B, N) bool tensor (FilterResult.inliers), got {describe(inliers)}")
    batch = inliers.shape[0]
    rows = idxs.long()
    if rows.shape[1] == 3:
        b, rows = rows[:, 0], rows[:, 1:]
    elif batch_indexes is None:
        b = torch.zeros(rows.shape[0], dtype=torch.long, device=rows.device)
    else:
        _check_index_tensor("batch_indexes", batch_indexes, f"(K,) = ({rows.shape[0]},)")
        if tuple(batch_indexes.shape) != (rows.shape[0],):
            raise InvalidInputError(f"batch_indexes must have shape (K,) = ({rows.shape[0]},) like idxs, got {describe(batch_indexes)}")
        b = batch_indexes.long()
    _check_range("the pair index of idxs", b, 0, max(batch, 1), "pair indices of inliers")
    # the same row order as matches_from_kornia: by pair, then index into kpts0, then into kpts1
    m1 = int(rows[:, 1].max()) + 1 if rows.shape[0] else 1
    perm, slot, n = _pad_rows(b, rows[:, 0] * m1 + rows[:, 1], batch)
    inliers = _check_inliers(inliers, batch, n)
    check_same_device(idxs=idxs, inliers=inliers)
    keep = torch.zeros(rows.shape[0], dtype=torch.bool, device=idxs.device)
    keep[perm] = inliers[b[perm], slot]
    return IndexMatches(idxs[keep], None if batch_indexes is None else batch_indexes[keep], keep)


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
    ratio = _check_ratio(ratio)
    _check_bool("mutual", mutual)
    features = check_choice("features", features, FEATURE_TYPES)

    f0 = extract_features(image0, num_features=num_features, features=features)
    f1 = extract_features(image1, num_features=num_features, features=features)
    matches = match_descriptors(f0.descriptors, f1.descriptors, f0.mask, f1.mask, ratio=ratio, mutual=mutual)
    points, b, i0 = _from_matches0(f0.keypoints, f1.keypoints, matches.matches0, "matches0")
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
