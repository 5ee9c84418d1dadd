"""Reading images from files as ``(3, H, W)`` float tensors in ``[0, 1]`` (Pillow, an extra)."""

from __future__ import annotations

import os

import numpy as np
import torch

from ..core.check import InvalidInputError

__all__ = ["ImageFileError", "read_image", "image_to_tensor"]


class ImageFileError(InvalidInputError):
    """A missing or unreadable image file."""


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` or ``(H, W)`` uint8/float array -> ``(3, H, W)`` float32 in ``[0, 1]``."""
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise InvalidInputError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got shape {a.shape}")
    a = np.array(a[..., :3], copy=True)
    t = torch.from_numpy(a).permute(2, 0, 1).float()
    if a.dtype == np.uint8:
        t = t / 255.0
    elif a.dtype == np.uint16:
        t = t / 65535.0
    return t.clamp(0.0, 1.0)


def read_image(path: str) -> torch.Tensor:
    """Read an image file as ``(3, H, W)`` float32 in ``[0, 1]``."""
    if not os.path.isfile(path):
        raise ImageFileError(f"image file {path!r} does not exist")
    try:
        from PIL import Image
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("reading images needs Pillow: pip install 'depthguided_torch[demo]'") from exc
    try:
        with Image.open(path) as im:
            im.load()
            arr = np.asarray(im.convert("RGB"))
    except Exception as exc:
        raise ImageFileError(f"cannot read image file {path!r}: {exc}") from exc
    return image_to_tensor(arr)
