"""Putative matches from descriptors: Lowe's ratio test, optionally mutual nearest neighbours,
batched over pairs (one distance tensor ``(B, M0, M1)``; no Python loop over points or pairs),
in LightGlue's ``matches0`` form."""

from __future__ import annotations

from typing import Any, NamedTuple, Optional, Tuple

import torch

from ..core.check import (
    InvalidInputError,
    check_mask,
    check_positive,
    check_same_device,
    describe,
)
from .extraction import check_bool

__all__ = ["Matches", "check_ratio", "match_descriptors"]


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


def check_ratio(value: Any) -> float:
    check_positive("ratio", value)
    if value > 1:
        raise InvalidInputError(f"ratio must be in (0, 1], got {value!r}")
    return float(value)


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
    ratio = check_ratio(ratio)
    check_bool("mutual", mutual)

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
