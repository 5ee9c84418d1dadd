"""Lifting matches to pseudo-3D points: depth sampling and min-max normalisation.

The paper's pseudo-3D point of a keypoint is ``(x, y, d)`` with the image's depth normalised to
``[0, depth_range]`` (0-100 in the paper). Coordinates follow the package's pixel convention
(see :mod:`depthguided_torch.core.geometry`): integer ``(x, y)`` is the centre of pixel
``depth[y, x]``; bilinear sampling interpolates between the four surrounding pixel centres.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch

from .check import InvalidInputError, check_mask, check_points, check_positive, describe

__all__ = ["as_depth_batch", "valid_depth", "sample_depth", "depth_range_of_maps", "normalize_depth", "lift_points"]


def as_depth_batch(name: str, depth: torch.Tensor, batch: int) -> torch.Tensor:
    """Accept ``(B, 1, H, W)``, ``(B, H, W)`` or ``(H, W)`` depth maps; return ``(B, H, W)`` float.

    A single ``(H, W)`` map is accepted only for a batch of one pair.
    """
    if not isinstance(depth, torch.Tensor):
        raise InvalidInputError(f"{name} must be a torch.Tensor of shape (B, 1, H, W), (B, H, W) or (H, W), got {describe(depth)}")
    if depth.ndim == 4 and depth.shape[1] == 1:
        depth = depth[:, 0]
    elif depth.ndim == 2:
        depth = depth[None]
    elif depth.ndim != 3:
        raise InvalidInputError(f"{name} must have shape (B, 1, H, W), (B, H, W) or (H, W), got {describe(depth)}")
    if depth.shape[0] != batch:
        raise InvalidInputError(f"{name} must hold one map per pair ({batch}), got {describe(depth)}")
    if depth.shape[-1] < 1 or depth.shape[-2] < 1:
        raise InvalidInputError(f"{name} must not be empty, got {describe(depth)}")
    if not (depth.is_floating_point() or depth.dtype in (torch.uint8, torch.int16, torch.int32, torch.int64)):
        raise InvalidInputError(f"{name} must be a real-valued tensor, got {describe(depth)}")
    return depth if depth.is_floating_point() else depth.float()


def valid_depth(depth: torch.Tensor) -> torch.Tensor:
    """Valid map pixels: finite and > 0."""
    return torch.isfinite(depth) & (depth > 0)


def sample_depth(depth: torch.Tensor, kpts: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Bilinear depth at sub-pixel keypoints, with a validity mask.

    Args:
        depth: ``(B, H, W)`` maps (invalid pixels: non-finite or <= 0).
        kpts: ``(B, N, 2)`` pixel coordinates.

    Returns:
        values ``(B, N)`` (0 where invalid) and valid ``(B, N)`` bool: the point lies on the map
        (``x`` in ``[-0.5, W - 0.5]``, ``y`` in ``[-0.5, H - 0.5]``) and all four pixels it
        interpolates between are valid, so a point next to a hole never gets a blended value.
    """
    kpts = check_points("kpts", kpts, "(B, N, 2)")
    depth = as_depth_batch("depth", depth, kpts.shape[0])  # also (B, 1, H, W); integer maps -> float
    if depth.device != kpts.device:
        raise InvalidInputError(f"depth must be on {kpts.device} (the keypoints' device), got {describe(depth)}")
    B, H, W = depth.shape
    x, y = kpts[..., 0], kpts[..., 1]
    inside = (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5) & torch.isfinite(x) & torch.isfinite(y)
    xc = torch.nan_to_num(x, 0.0).clamp(0, W - 1)
    yc = torch.nan_to_num(y, 0.0).clamp(0, H - 1)
    x0 = xc.floor().long().clamp(max=max(W - 2, 0))
    y0 = yc.floor().long().clamp(max=max(H - 2, 0))
    x1 = (x0 + 1).clamp(max=W - 1)
    y1 = (y0 + 1).clamp(max=H - 1)
    fx = (xc - x0.to(xc.dtype)).clamp(0, 1)
    fy = (yc - y0.to(yc.dtype)).clamp(0, 1)
    flat = depth.reshape(B, H * W)
    ok = valid_depth(flat)
    values = torch.zeros_like(xc, dtype=depth.dtype)
    valid = inside
    for yy, xx, wgt in ((y0, x0, (1 - fx) * (1 - fy)), (y0, x1, fx * (1 - fy)), (y1, x0, (1 - fx) * fy), (y1, x1, fx * fy)):
        idx = yy * W + xx
        v = flat.gather(1, idx)
        valid = valid & ok.gather(1, idx)
        values = values + wgt.to(depth.dtype) * torch.where(torch.isfinite(v), v, torch.zeros_like(v))
    values = torch.where(valid, values, torch.zeros_like(values))
    return values, valid


def depth_range_of_maps(depth: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Min and max over the valid pixels of each map ``(B, H, W)`` -> ``(B,)``, ``(B,)``
    (NaN where a map has no valid pixel)."""
    ok = valid_depth(depth)
    inf = torch.tensor(float("inf"), dtype=depth.dtype, device=depth.device)
    lo = torch.where(ok, depth, inf).amin(dim=(-1, -2))
    hi = torch.where(ok, depth, -inf).amax(dim=(-1, -2))
    none = ~ok.any(-1).any(-1)
    nan = torch.full_like(lo, float("nan"))
    return torch.where(none, nan, lo), torch.where(none, nan, hi)


def normalize_depth(
    values: torch.Tensor,
    valid: torch.Tensor,
    depth_range: float = 100.0,
    lo: Optional[torch.Tensor] = None,
    hi: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Min-max normalise depth values to ``[0, depth_range]`` per pair.

    Args:
        values, valid: ``(B, N)``.
        lo, hi: ``(B,)`` range to map to ``[0, depth_range]``; by default the min and max of the
            valid values (for depth maps pass :func:`depth_range_of_maps`, the paper's "image's
            depth"). A constant depth maps to 0.

    Returns:
        ``(B, N)`` normalised depth, 0 where not valid.
    """
    if not isinstance(values, torch.Tensor) or values.ndim != 2 or not values.is_floating_point():
        raise InvalidInputError(f"values must be a floating-point tensor of shape (B, N), got {describe(values)}")
    valid = check_mask("valid", valid, values.shape, values.device)
    check_positive("depth_range", depth_range)
    if depth_range > torch.finfo(values.dtype).max:
        raise InvalidInputError(f"depth_range must be at most {torch.finfo(values.dtype).max:g} for {values.dtype} values, got {depth_range!r}")
    for name, bound in (("lo", lo), ("hi", hi)):
        if bound is not None and (not isinstance(bound, torch.Tensor) or tuple(bound.shape) != (values.shape[0],)):
            raise InvalidInputError(f"{name} must be a tensor of shape ({values.shape[0]},), got {describe(bound)}")
    inf = torch.tensor(float("inf"), dtype=values.dtype, device=values.device)
    if lo is None:
        lo = torch.where(valid, values, inf).amin(-1) if values.shape[-1] else values.new_zeros(values.shape[0])
    if hi is None:
        hi = torch.where(valid, values, -inf).amax(-1) if values.shape[-1] else values.new_zeros(values.shape[0])
    # halves: ``hi - lo`` and ``values - lo`` overflow for finite values of opposite sign near the max
    lo = torch.nan_to_num(lo.to(values.dtype), 0.0, 0.0, 0.0) / 2
    span = torch.nan_to_num(hi.to(values.dtype), 0.0, 0.0, 0.0) / 2 - lo
    span = torch.where(span > 0, span, torch.ones_like(span))
    out = ((values / 2 - lo[:, None]) / span[:, None]).clamp(0.0, 1.0) * depth_range
    return torch.where(valid, out, torch.zeros_like(out))


def lift_points(kpts: torch.Tensor, depth_norm: Optional[torch.Tensor]) -> torch.Tensor:
    """Pseudo-3D points ``(B, N, 3)`` = ``(x, y, d)``; ``(B, N, 2)`` when no depth is given."""
    if depth_norm is None:
        return kpts
    dtype = torch.promote_types(kpts.dtype, torch.float32)  # float16 holds depth_range <= 65504 only
    return torch.cat([kpts.to(dtype), depth_norm[..., None].to(dtype)], dim=-1)
