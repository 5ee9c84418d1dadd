"""Matches as padded coordinates, and back: LightGlue's ``matches0`` and kornia's
``(idxs, batch_indexes)`` to the filter's ``(B, N, 2)`` rows with a ``(B, N)`` mask, and the
filter's ``(B, N)`` inliers back to each matcher's own format.

Row order of matched coordinates:
    :func:`matched_coordinates`, :func:`matches_from_lightglue` and :func:`matches_from_kornia`
    return, for each pair, one row per match ordered by the index into ``kpts0`` (then by the
    index into ``kpts1`` for the kornia converter, which may hold several matches of one
    keypoint), followed by padding (finite zeros, mask False). So the same matches give
    identical tensors whichever converter produced them. ``N`` is the largest number of matches
    of any pair in the batch.

The way back:
    :func:`filtered_lightglue_matches` and :func:`filtered_kornia_matches` take the filter's
    ``(B, N)`` inliers of those rows back to the matcher's own format: ``matches0`` with ``-1``
    for every rejected match (its score zeroed), or kornia's ``idxs`` / ``batch_indexes`` with
    the rejected rows dropped.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional, Tuple

import torch

from ..core.check import InvalidInputError, check_points, check_same_device, describe
from .descriptor_matching import Matches

__all__ = ["IndexMatches", "MatchedPoints", "filtered_kornia_matches", "filtered_lightglue_matches", "matched_coordinates",
           "matched_rows", "matches_from_kornia", "matches_from_lightglue"]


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


def matched_rows(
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
    return matched_rows(kpts0, kpts1, matches0, "matches0")[0]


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
    return matched_rows(kpts0, kpts1, matches0, "matches0")[0]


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
