"""Local features of a batch of images: kornia SIFT keypoints and descriptors, padded.

Pixel convention:
    Keypoints are pixel coordinates ``(x, y)``: ``x`` to the right, ``y`` down, and integer
    coordinates are pixel *centres* (the OpenCV convention): the top-left pixel covers
    ``[-0.5, 0.5] x [-0.5, 0.5]`` and its centre is ``(0, 0)``; an image of width ``W`` spans
    ``x`` in ``[-0.5, W - 0.5]``. kornia's LAF centres use this convention; the tests check it
    with a Gaussian blob centred on a known pixel, a horizontal flip (``x -> W - 1 - x``) and
    integer shifts of the image.

Padding convention:
    Keypoints, descriptors and scores are ``(B, M, ...)`` tensors with a ``(B, M)`` bool mask,
    the real rows first; padded rows hold finite zeros. The images of a batch share one size.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Tuple

import torch

from ..core.check import (
    InvalidInputError,
    check_choice,
    check_positive,
    check_unit_images,
    describe,
)

__all__ = ["FEATURE_TYPES", "Features", "check_bool", "check_image_batch", "extract_features"]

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


def check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise InvalidInputError(f"{name} must be a bool, got {describe(value)}")
    return value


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
    check_bool("upright", upright)
    check_bool("rootsift", rootsift)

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
