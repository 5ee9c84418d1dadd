"""Keypoint noise estimated from a model's residuals, and the gate that follows it.

Used by the filter's epipolar gate (:func:`~depthguided_torch.core.filter.depth_guided_filter`,
``noise_sigmas``) and by the fundamental matrix's iteration bound
(:func:`~depthguided_torch.core.epipolar.fit_fundamentals`, ``bound_sigmas``).
"""

from __future__ import annotations

import torch

__all__ = ["median_over", "noise_adaptive_gate"]


def noise_adaptive_gate(dist_sq: torch.Tensor, valid: torch.Tensor, floor: float, start: float,
                        sigmas: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pair, the epipolar gate in px and the noise estimate, both ``(B, 1)``: the gate is at
    least ``floor`` and ``sigmas`` times the pair's keypoint noise, estimated from the Sampson
    distances ``dist_sq (B, N)`` (squared) of its matches ``valid (B, N)``.

    Under isotropic keypoint noise sigma (both images), a true match's Sampson distance is
    about ``|N(0, sigma^2)|``; the estimate is the MAD scale (1.4826 x median) of the distances
    inside a band that starts at ``start`` px and then narrows to 3.5 estimated sigmas
    (outliers fall in a narrow band around the epipolar lines rarely). The gate grows to at
    most ``1.5 * start`` (COLMAP's default ``max_error`` is 4 px). ``sigmas = 0``: fixed.
    """
    n = dist_sq.shape[0]
    gate = torch.full((n, 1), float(floor), dtype=torch.float64, device=dist_sq.device)
    if sigmas == 0 or dist_sq.shape[-1] == 0:
        return gate, torch.zeros_like(gate)
    d = dist_sq.double().clamp_min(0).sqrt()
    band = torch.full((n, 1), float(start), dtype=torch.float64, device=dist_sq.device)
    sigma = band / 3.5
    for _ in range(3):
        med = median_over(d, valid & (d < band))[:, None]
        sigma = torch.where(torch.isfinite(med), 1.4826 * med, sigma)
        band = (3.5 * sigma).clamp(min=floor / 3.0, max=3.0 * start)
    sigma = sigma.clamp(max=1.5 * start / sigmas)
    return torch.maximum(gate, sigmas * sigma), sigma


def median_over(values: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
    """Per row of ``(B, N)`` values, the median over ``where`` (NaN for an empty row)."""
    if values.shape[-1] == 0:
        return values.new_full(values.shape[:-1], float("nan"))
    return torch.where(where, values, torch.full_like(values, float("nan"))).nanmedian(-1).values
