"""The monocular depth families the project knows (Depth Anything v2, MiDaS v2.1, Depth Pro): what each
expects as input and what its output means (:class:`FamilySpec`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

from ..core.check import check_choice

__all__ = ["DEPTH_FAMILIES", "DEPTH_OUTPUT_KINDS", "IMAGENET_MEAN", "IMAGENET_STD", "FamilySpec", "family_spec"]

DEPTH_FAMILIES: Tuple[str, ...] = ("depth-anything-v2", "midas", "depth-pro")
DEPTH_OUTPUT_KINDS: Tuple[str, ...] = ("inverse", "depth")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class FamilySpec:
    """Pre- and post-processing of one depth network family, as its public exports expect.

    Attributes:
        name: family name, one of :data:`DEPTH_FAMILIES`.
        mean, std: per-channel normalisation applied *outside* the graph to RGB in ``[0, 1]``
            (``(0, 0, 0)`` / ``(1, 1, 1)`` when the graph normalises itself).
        interpolation: resize mode of the image to the network size (``"bicubic"`` or
            ``"bilinear"``, ``align_corners=False``, no antialiasing, as OpenCV's resize).
        resize: ``"lower_bound"`` (keep the aspect ratio, both sides at least ``default_size``,
            each a multiple of ``multiple_of``) or ``"square"`` (``default_size`` squared).
            Used only when the graph's spatial size is dynamic.
        default_size: network side used for dynamic graphs when ``input_size`` is not given.
        multiple_of: network input sides must be multiples of this (14 for ViT/14 backbones).
        output_kind: ``"inverse"`` or ``"depth"``, what the estimator returns.
        output_interpolation, output_align_corners: how the prediction is resized back.
    """

    name: str
    mean: Tuple[float, float, float]
    std: Tuple[float, float, float]
    interpolation: str
    resize: str
    default_size: int
    multiple_of: int
    output_kind: str
    output_interpolation: str
    output_align_corners: bool


_SPECS: Dict[str, FamilySpec] = {
    # Depth Anything v2: RGB / 255, ImageNet mean/std, bicubic resize so the short side is 518 and
    # both sides are multiples of 14 (its ``Resize(..., "lower_bound", ensure_multiple_of=14)``);
    # prediction upsampled with bilinear, align_corners=True as in ``infer_image``.
    "depth-anything-v2": FamilySpec(
        "depth-anything-v2", IMAGENET_MEAN, IMAGENET_STD, "bicubic", "lower_bound", 518, 14,
        "inverse", "bilinear", True,
    ),
    # MiDaS v2.1 ONNX releases normalise inside the graph (``MidasNet_preprocessing``); the
    # images go in as RGB in [0, 1], square 256 (small) or 384 (large), bicubic both ways.
    "midas": FamilySpec(
        "midas", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), "bicubic", "square", 256, 32,
        "inverse", "bicubic", False,
    ),
    # Depth Pro: mean = std = 0.5, bilinear to 1536 x 1536 and back; canonical inverse depth and
    # field of view (degrees) -> metric depth.
    "depth-pro": FamilySpec(
        "depth-pro", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), "bilinear", "square", 1536, 1,
        "depth", "bilinear", False,
    ),
}


def family_spec(family: str) -> FamilySpec:
    """The :class:`FamilySpec` of ``family`` (one of :data:`DEPTH_FAMILIES`)."""
    check_choice("family", family, DEPTH_FAMILIES)
    return _SPECS[family]
