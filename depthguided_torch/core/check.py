"""Input checks at the public boundary.

Every public function validates its arguments here and raises :class:`InvalidInputError`
(a ``ValueError``) whose message names the argument and what it received. Nothing inside
the numerical code uses ``assert`` for user input.
"""

from __future__ import annotations

from typing import Any, Iterable, Optional, Sequence

import torch

__all__ = [
    "InvalidInputError",
    "check_choice",
    "check_positive",
    "check_points",
    "check_mask",
    "check_same_device",
    "check_unit_images",
    "describe",
]


class InvalidInputError(ValueError):
    """Raised for bad shapes, dtypes, devices, non-finite values and unknown options."""


def describe(value: Any) -> str:
    """A short description of ``value`` for error messages (shape and dtype for tensors)."""
    if isinstance(value, torch.Tensor):
        return f"tensor of shape {tuple(value.shape)}, dtype {value.dtype}, device {value.device}"
    if hasattr(value, "shape") and hasattr(value, "dtype"):
        return f"array of shape {tuple(value.shape)}, dtype {value.dtype}"
    text = repr(value)
    # a long repr (a dataclass of tensors, a big list) would bury the message: its type is enough
    return f"{type(value).__name__} {text}" if len(text) <= 80 else f"a {type(value).__name__} object"


def check_choice(name: str, value: Any, choices: Iterable[str]) -> str:
    choices = tuple(choices)
    if not isinstance(value, str) or value not in choices:
        raise InvalidInputError(f"{name} must be one of {choices}, got {value!r}")
    return value


def check_positive(name: str, value: Any, *, allow_zero: bool = False, integer: bool = False) -> Any:
    ok_type = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, ok_type):
        kind = "an integer" if integer else "a number"
        raise InvalidInputError(f"{name} must be {kind}, got {describe(value)}")
    if not (value >= 0 if allow_zero else value > 0) or value != value or value == float("inf"):
        bound = ">= 0" if allow_zero else "> 0"
        raise InvalidInputError(f"{name} must be finite and {bound}, got {value!r}")
    return value


def check_points(name: str, value: Any, expected: str = "(B, N, 2)", ndims: Sequence[int] = (3,), last: int = 2) -> torch.Tensor:
    """Check a floating tensor of shape ``(..., last)`` with ``ndim`` in ``ndims``.

    ``expected`` is the shape as the error message should state it, e.g. ``"(P, K, 2)"``.
    """
    if not isinstance(value, torch.Tensor):
        raise InvalidInputError(f"{name} must be a torch.Tensor of shape {expected}, got {describe(value)}")
    if value.ndim not in ndims or value.shape[-1] != last:
        raise InvalidInputError(f"{name} must have shape {expected}, got {describe(value)}")
    if not value.is_floating_point():
        raise InvalidInputError(f"{name} must be a floating-point tensor, got {describe(value)}")
    return value


def check_mask(name: str, mask: Optional[Any], shape: Sequence[int], device: torch.device) -> torch.Tensor:
    """Return a bool mask of ``shape`` (all True when ``mask`` is None)."""
    if mask is None:
        return torch.ones(tuple(shape), dtype=torch.bool, device=device)
    if not isinstance(mask, torch.Tensor):
        raise InvalidInputError(f"{name} must be a bool torch.Tensor of shape {tuple(shape)}, got {describe(mask)}")
    if tuple(mask.shape) != tuple(shape):
        raise InvalidInputError(f"{name} must have shape {tuple(shape)}, got {describe(mask)}")
    if mask.dtype != torch.bool:
        raise InvalidInputError(f"{name} must have dtype torch.bool, got {describe(mask)}")
    if mask.device != device:
        raise InvalidInputError(f"{name} must be on {device}, got {describe(mask)}")
    return mask


def check_unit_images(name: str, images: torch.Tensor) -> None:
    """``images`` (a tensor) is floating-point, finite and within ``[0, 1]`` (float RGB or grey
    images; an empty tensor passes): else an :class:`InvalidInputError` naming ``name``."""
    if not images.is_floating_point():
        raise InvalidInputError(f"{name} must be a floating-point tensor with values in [0, 1] (divide uint8 images by "
                                f"255), got {describe(images)}")
    if images.numel() == 0:
        return
    if not bool(torch.isfinite(images).all()):
        raise InvalidInputError(f"{name} must be finite, got NaN or inf in {describe(images)}")
    lo, hi = float(images.min()), float(images.max())
    if lo < 0.0 or hi > 1.0:
        raise InvalidInputError(f"{name} must have values in [0, 1] (float images; divide uint8 images by 255), got "
                                f"values in [{lo:g}, {hi:g}] in {describe(images)}")


def check_same_device(**tensors: Optional[torch.Tensor]) -> torch.device:
    """All given tensors share one device; returns it."""
    items = [(k, v) for k, v in tensors.items() if v is not None]
    device = items[0][1].device
    for key, value in items[1:]:
        if value.device != device:
            raise InvalidInputError(
                f"{key} must be on the same device as {items[0][0]} ({device}), got {describe(value)}"
            )
    return device
