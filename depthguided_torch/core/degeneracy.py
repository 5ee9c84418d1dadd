"""Kept matches that determine no two-view model: a set that lies, in one image, within a line
or on one point (matches collapsed onto one spot, a row of matches along an edge or a wire).

Any fundamental matrix whose epipole is that point, or whose epipolar line is that line,
explains every such match exactly (``x1^T F x0 = 0`` for all ``x0`` when ``x1`` is the
epipole), and a homography fitted to them is singular; so an epipolar check, and the local
check after it (the matches agree with each other as well), keep them all. The test is
batched and reads nothing back to the host: per pair, the smaller principal standard deviation
of the kept points in each image, against a width in pixels (the pair's gate)."""

from __future__ import annotations

import torch

__all__ = ["narrowest_spread", "within_a_line"]


def narrowest_spread(points: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``(B,)`` float64: the standard deviation of ``points (B, N, 2)`` on ``rows (B, N)`` along
    their narrowest direction (the square root of the smaller eigenvalue of their 2x2
    covariance); 0 for fewer than two rows."""
    w = rows.to(torch.float64)
    count = w.sum(-1, keepdim=True)
    p = points.detach().to(torch.float64)
    centre = (p * w[..., None]).sum(1) / count.clamp_min(1)
    d = (p - centre[:, None]) * w[..., None]  # zero off the rows
    a, c = d[..., 0].square().sum(-1), d[..., 1].square().sum(-1)
    b = (d[..., 0] * d[..., 1]).sum(-1)
    larger = (a + c) / 2 + torch.sqrt(((a - c) / 2).square() + b.square())
    # the determinant over the larger eigenvalue (float64: a thin set's value is exact to far below
    # a pixel for any image size)
    smaller = ((a * c - b * b).clamp_min(0) / larger.clamp_min(1e-300)) / count[:, 0].clamp_min(1)
    return torch.where(count[:, 0] >= 2, smaller.sqrt(), torch.zeros_like(smaller))


def within_a_line(kpts0: torch.Tensor, kpts1: torch.Tensor, rows: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: the matches ``rows (B, N)`` lie within ``width (B,)`` px (standard deviation
    across their narrowest direction) of one line, or one point, in image 0 or in image 1."""
    return (narrowest_spread(kpts0, rows) <= width) | (narrowest_spread(kpts1, rows) <= width)
