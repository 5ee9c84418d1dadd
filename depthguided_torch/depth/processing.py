"""The depth models' pre- and post-processing, as tensor functions: image batches checked, the network's
input size, normalisation and resizing, predictions resized back to the image, Depth Pro's metric
depth, invalid pixels marked NaN."""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F

from ..core.check import (
    InvalidInputError,
    check_choice,
    check_positive,
    check_unit_images,
    describe,
)
from .errors import DepthModelError
from .families import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["depth_input_size", "depth_pro_metric_depth", "prepare_depth_input", "resize_depth_prediction"]

# Depth Pro's clamp of the (metric) inverse depth before taking the reciprocal.
_DEPTH_PRO_MIN_INVERSE = 1e-4
_DEPTH_PRO_MAX_INVERSE = 1e4

SizeArg = Union[None, int, Tuple[int, int], Sequence[int]]


def check_depth_images(images: Any, name: str = "images") -> Tuple[torch.Tensor, bool]:
    """Validate an RGB batch; returns ``(B, 3, H, W)`` and whether a batch axis was added."""
    if not isinstance(images, torch.Tensor):
        raise InvalidInputError(
            f"{name} must be a float torch.Tensor of shape (B, 3, H, W) or (3, H, W) with values in "
            f"[0, 1], got {describe(images)}"
        )
    unbatched = images.ndim == 3
    if images.ndim not in (3, 4) or images.shape[-3] != 3:
        raise InvalidInputError(
            f"{name} must have shape (B, 3, H, W) or (3, H, W) (RGB), got {describe(images)}"
        )
    check_unit_images(name, images)
    if images.numel() == 0:
        raise InvalidInputError(f"{name} must be non-empty, got {describe(images)}")
    return (images[None] if unbatched else images), unbatched


def check_size_arg(name: str, value: SizeArg) -> Union[None, int, Tuple[int, int]]:
    if value is None:
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        check_positive(name, int(value), integer=True)
        return int(value)
    if isinstance(value, (tuple, list)) and len(value) == 2:
        h, w = value
        for v in (h, w):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise InvalidInputError(
                    f"{name} must be None, a positive int or a (height, width) pair of positive ints, "
                    f"got {value!r}"
                )
        return int(h), int(w)
    raise InvalidInputError(
        f"{name} must be None, a positive int or a (height, width) pair of positive ints, got "
        f"{describe(value)}"
    )


def constrain_to_multiple(x: float, multiple: int, min_value: int) -> int:
    y = int(round(x / multiple)) * multiple
    if y < min_value:
        y = int(math.ceil(x / multiple)) * multiple
    return max(y, multiple)


def depth_input_size(
    height: int,
    width: int,
    *,
    size: Union[int, Tuple[int, int]] = 518,
    resize: str = "lower_bound",
    multiple_of: int = 1,
) -> Tuple[int, int]:
    """Network input size ``(h, w)`` for an image of ``height x width``.

    Args:
        height, width: image size in pixels.
        size: an int bound (see ``resize``) or an exact ``(h, w)``.
        resize: ``"lower_bound"``: keep the aspect ratio and scale so both sides are at least
            ``size`` (the short side becomes ``size``), then round each to a multiple of
            ``multiple_of`` (rounding up where rounding to nearest would drop below ``size``), as
            Depth Anything v2's ``Resize(..., resize_method="lower_bound")``. ``"square"``:
            ``(size, size)``.
        multiple_of: both sides must be multiples of this.

    Returns:
        ``(h, w)`` ints. An exact ``(h, w)`` must already be multiples of ``multiple_of``.
    """
    check_positive("height", height, integer=True)
    check_positive("width", width, integer=True)
    check_positive("multiple_of", multiple_of, integer=True)
    check_choice("resize", resize, ("lower_bound", "square"))
    size = check_size_arg("size", size)
    if size is None:
        raise InvalidInputError("size must be a positive int or a (height, width) pair, got None")
    if isinstance(size, tuple):
        if size[0] % multiple_of or size[1] % multiple_of:
            raise InvalidInputError(
                f"size must be multiples of {multiple_of} for this network, got {size!r}"
            )
        return size
    if resize == "square":
        side = constrain_to_multiple(size, multiple_of, size)
        return side, side
    scale = max(size / height, size / width)
    return (
        constrain_to_multiple(scale * height, multiple_of, size),
        constrain_to_multiple(scale * width, multiple_of, size),
    )


def channel_vector(name: str, value: Any) -> Tuple[float, float, float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (value, value, value)
    try:
        vals = tuple(float(v) for v in value)
    except TypeError:
        raise InvalidInputError(f"{name} must be 3 numbers (one per RGB channel), got {describe(value)}")
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise InvalidInputError(f"{name} must be 3 finite numbers (one per RGB channel), got {value!r}")
    return vals  # type: ignore[return-value]


def prepare_depth_input(
    images: torch.Tensor,
    size: Tuple[int, int],
    *,
    mean: Sequence[float] = IMAGENET_MEAN,
    std: Sequence[float] = IMAGENET_STD,
    interpolation: str = "bicubic",
) -> torch.Tensor:
    """Resize and normalise an RGB batch for a depth network.

    Args:
        images: ``(B, 3, H, W)`` float RGB in ``[0, 1]``.
        size: network input ``(h, w)``.
        mean, std: per-channel normalisation, ``(x - mean) / std``.
        interpolation: ``"bicubic"`` or ``"bilinear"`` (``align_corners=False``, no antialias).

    Returns:
        ``(B, 3, h, w)`` float32 tensor on ``images``' device.
    """
    images, _ = check_depth_images(images)
    check_choice("interpolation", interpolation, ("bicubic", "bilinear"))
    mean = channel_vector("mean", mean)
    std = channel_vector("std", std)
    if any(s == 0 for s in std):
        raise InvalidInputError(f"std must be non-zero, got {std!r}")
    size = check_size_arg("size", size)
    if not isinstance(size, tuple):
        raise InvalidInputError(f"size must be a (height, width) pair, got {size!r}")
    return resize_and_normalise(images, size, mean, std, interpolation)


def resize_and_normalise(images: torch.Tensor, size: Tuple[int, int], mean: Tuple[float, float, float],
             std: Tuple[float, float, float], interpolation: str) -> torch.Tensor:
    x = images.float()
    if tuple(x.shape[-2:]) != size:
        x = F.interpolate(x, size=size, mode=interpolation, align_corners=False)
    if mean != (0.0, 0.0, 0.0) or std != (1.0, 1.0, 1.0):
        m = torch.tensor(mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        s = torch.tensor(std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        x = (x - m) / s
    return x


def resize_depth_prediction(
    prediction: torch.Tensor,
    size: Tuple[int, int],
    *,
    mode: str = "bilinear",
    align_corners: bool = False,
) -> torch.Tensor:
    """Resize a ``(B, 1, h, w)`` prediction to ``size = (H, W)`` (no-op when equal)."""
    if not isinstance(prediction, torch.Tensor) or prediction.ndim != 4 or prediction.shape[1] != 1:
        raise InvalidInputError(f"prediction must have shape (B, 1, h, w), got {describe(prediction)}")
    check_choice("mode", mode, ("bicubic", "bilinear", "nearest"))
    pred = prediction.float()
    if tuple(pred.shape[-2:]) == tuple(size):
        return pred
    kwargs = {} if mode == "nearest" else {"align_corners": align_corners}
    return F.interpolate(pred, size=tuple(size), mode=mode, **kwargs)


def depth_pro_metric_depth(
    canonical_inverse_depth: torch.Tensor,
    image_size: Tuple[int, int],
    *,
    fov_deg: Optional[torch.Tensor] = None,
    focal_px: Union[None, float, torch.Tensor] = None,
    mode: str = "bilinear",
) -> torch.Tensor:
    """Depth Pro's metric depth from its canonical inverse depth, as ``DepthPro.infer`` does.

    ``f = 0.5 W / tan(fov / 2)`` (unless ``focal_px`` is given), ``inverse = canonical * W / f``,
    resized back to the image with bilinear interpolation, then
    ``depth = 1 / clamp(inverse, 1e-4, 1e4)`` (metres).

    Args:
        canonical_inverse_depth: ``(B, 1, h, w)`` network output.
        image_size: ``(H, W)`` of the original image (``W`` enters the formula).
        fov_deg: ``(B,)`` horizontal field of view in degrees, from the network's FOV head.
        focal_px: known focal length in pixels of the original image (float or ``(B,)``); wins
            over ``fov_deg``.

    Returns:
        ``(B, 1, H, W)`` float32 metric depth.
    """
    can = canonical_inverse_depth
    if not isinstance(can, torch.Tensor) or can.ndim != 4 or can.shape[1] != 1:
        raise InvalidInputError(
            f"canonical_inverse_depth must have shape (B, 1, h, w), got {describe(can)}"
        )
    b = can.shape[0]
    width = float(image_size[1])
    can = can.float()
    if focal_px is not None:
        if isinstance(focal_px, torch.Tensor):
            f = focal_px.to(device=can.device, dtype=torch.float32).reshape(-1)
            if f.numel() not in (1, b) or not bool(torch.isfinite(f).all()) or bool((f <= 0).any()):
                raise InvalidInputError(
                    f"focal_px must hold 1 or B={b} finite positive values, got {describe(focal_px)}"
                )
        else:
            check_positive("focal_px", focal_px)
            f = torch.tensor([float(focal_px)], device=can.device)
    elif fov_deg is not None:
        fov = fov_deg.to(device=can.device, dtype=torch.float32).reshape(-1)
        if fov.numel() == 1:
            fov = fov.expand(b)
        if fov.numel() != b:
            raise InvalidInputError(f"fov_deg must hold B={b} values, got {describe(fov_deg)}")
        f = 0.5 * width / torch.tan(0.5 * torch.deg2rad(fov))
    else:
        raise InvalidInputError(
            "Depth Pro needs the field of view or the focal length: this graph has no FOV output, "
            "so pass focal_px= (pixels)"
        )
    f = f.expand(b) if f.numel() == 1 else f
    inverse = can * (width / f).view(b, 1, 1, 1)
    inverse = resize_depth_prediction(inverse, image_size, mode=mode, align_corners=False)
    return 1.0 / inverse.clamp(min=_DEPTH_PRO_MIN_INVERSE, max=_DEPTH_PRO_MAX_INVERSE)


def mark_invalid(depth: torch.Tensor, output_kind: str) -> torch.Tensor:
    bad = ~torch.isfinite(depth)
    if output_kind == "depth":
        bad |= depth <= 0
    if bool(bad.any()):
        depth = depth.masked_fill(bad, float("nan"))
    return depth


def as_b1hw(pred: torch.Tensor, batch: int, what: str) -> torch.Tensor:
    """Bring a prediction of shape (B, 1, h, w), (B, h, w) or (h, w) (B = 1) to (B, 1, h, w)."""
    if pred.ndim >= 2 and (pred.shape[-1] == 0 or pred.shape[-2] == 0):
        raise DepthModelError(f"{what} is empty: shape {tuple(pred.shape)}")
    if pred.ndim == 4 and pred.shape[0] == batch and pred.shape[1] == 1:
        return pred
    if pred.ndim == 3 and pred.shape[0] == batch:
        return pred[:, None]
    if pred.ndim == 2 and batch == 1:
        return pred[None, None]
    raise DepthModelError(
        f"{what} has shape {tuple(pred.shape)} for a batch of {batch}; expected (B, 1, h, w) or "
        f"(B, h, w)"
    )
