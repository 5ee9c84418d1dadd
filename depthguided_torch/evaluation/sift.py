"""Putative SIFT matches of an image pair for evaluation (kornia with the project's own matching, or
OpenCV), with the keypoint attributes AdaLAM needs (:class:`SiftMatches`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.check import InvalidInputError

__all__ = [
    "SiftMatches",
    "sift_matches",
]


@dataclass
class SiftMatches:
    """Putative SIFT matches with what AdaLAM needs about their keypoints.

    Shapes (``N`` matches): ``kpts0, kpts1 (N, 2)`` float32; ``orientation0, orientation1 (N,)``
    degrees; ``scale0, scale1 (N,)`` keypoint scales in pixels; ``ratio (N,)`` the ratio-test value
    (first / second nearest descriptor distance; the larger of both directions for mutual matches);
    ``hw0, hw1`` the image sizes ``(H, W)``; ``backend`` ``"kornia"`` or ``"opencv"``.
    """

    kpts0: np.ndarray
    kpts1: np.ndarray
    orientation0: np.ndarray
    orientation1: np.ndarray
    scale0: np.ndarray
    scale1: np.ndarray
    ratio: np.ndarray
    hw0: tuple
    hw1: tuple
    backend: str

    def subset(self, keep: np.ndarray) -> "SiftMatches":
        """The matches where ``keep`` (``(N,)`` bool) is True."""
        f = lambda a: a[keep]
        return SiftMatches(f(self.kpts0), f(self.kpts1), f(self.orientation0), f(self.orientation1), f(self.scale0),
                           f(self.scale1), f(self.ratio), self.hw0, self.hw1, self.backend)

    def meta(self) -> dict:
        """The keypoint attributes as the ``meta["sift"]`` dict of a :class:`LabelledPair`."""
        return {"orientation0": self.orientation0, "orientation1": self.orientation1, "scale0": self.scale0,
                "scale1": self.scale1, "ratio": self.ratio, "hw0": self.hw0, "hw1": self.hw1, "backend": self.backend}


def _as_float_image(image: np.ndarray, name: str) -> np.ndarray:
    """``(H, W, 3)`` or ``(H, W)`` uint8 / float image -> ``(H, W, 3)`` float32 in [0, 1]."""
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise InvalidInputError(f"{name} must be an (H, W, 3) or (H, W) image, got array of shape {a.shape}")
    a = a[..., :3] if a.shape[2] != 1 else np.repeat(a, 3, axis=2)
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    return np.clip(a, 0.0, 1.0)


def _kornia_sift(image0, image1, num_features: int, ratio: float) -> SiftMatches:
    """kornia SIFT with the settings of :func:`depthguided_torch.matching.features.extract_features`
    (``SIFTFeatureScaleSpace``, pyramid descriptors, RootSIFT, oriented) and the project's mutual
    ratio-test matching: the same matches as :func:`~depthguided_torch.matching.features.extract_and_match`,
    plus the LAF orientations and scales."""
    import kornia
    import torch

    from ..matching.features import match_descriptors

    def detect(img):
        t = torch.from_numpy(img).permute(2, 0, 1)[None].contiguous()
        gray = kornia.color.rgb_to_grayscale(t).contiguous()
        module = kornia.feature.SIFTFeatureScaleSpace(num_features, upright=False, rootsift=True,
                                                      descriptor_backend="pyramid").eval()
        with torch.no_grad():
            lafs, _, desc = module(gray)
            centre = kornia.feature.get_laf_center(lafs).float()
            ok = kornia.feature.laf_is_filled(lafs) & torch.isfinite(centre).all(-1)
            ori = kornia.feature.get_laf_orientation(lafs)[..., 0].float()
            scale = kornia.feature.get_laf_scale(lafs)[..., 0, 0].float()
        order = torch.argsort((~ok[0]).to(torch.int8), stable=True)[: int(ok[0].sum())]
        return centre[0, order], desc[0, order].float(), ori[0, order], scale[0, order]

    k0, d0, o0, s0 = detect(image0)
    k1, d1, o1, s1 = detect(image1)
    m = match_descriptors(d0[None], d1[None], ratio=ratio, mutual=True)
    i0 = torch.nonzero(m.matches0[0] >= 0)[:, 0]
    i1 = m.matches0[0, i0]
    r = (1.0 - m.scores[0, i0]).numpy()
    return SiftMatches(k0[i0].numpy(), k1[i1].numpy(), o0[i0].numpy(), o1[i1].numpy(), s0[i0].numpy(), s1[i1].numpy(),
                       r.astype(np.float32), tuple(image0.shape[:2]), tuple(image1.shape[:2]), "kornia")


def _opencv_sift(image0, image1, num_features: int, ratio: float) -> SiftMatches:
    """OpenCV SIFT (``cv2.SIFT_create(num_features)``) with a mutual ratio test (both directions)."""
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover
        raise ImportError("OpenCV SIFT needs opencv: pip install 'depthguided_torch[eval]'") from exc

    def detect(img):
        gray = cv2.cvtColor((img * 255).round().astype(np.uint8), cv2.COLOR_RGB2GRAY)
        kp, desc = cv2.SIFT_create(num_features).detectAndCompute(gray, None)
        pts = np.array([k.pt for k in kp], np.float32).reshape(-1, 2)
        return pts, desc, np.array([k.angle for k in kp], np.float32), np.array([k.size / 2 for k in kp], np.float32)

    k0, d0, o0, s0 = detect(image0)
    k1, d1, o1, s1 = detect(image1)
    empty = np.zeros(0, np.float32)
    if len(k0) < 2 or len(k1) < 2:
        return SiftMatches(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), empty, empty, empty, empty, empty,
                           tuple(image0.shape[:2]), tuple(image1.shape[:2]), "opencv")
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(d0, d1, k=2)
    bwd = bf.knnMatch(d1, d0, k=2)
    r01 = np.array([a.distance / max(b.distance, 1e-12) for a, b in fwd])
    n01 = np.array([a.trainIdx for a, _ in fwd])
    r10 = np.array([a.distance / max(b.distance, 1e-12) for a, b in bwd])
    n10 = np.array([a.trainIdx for a, _ in bwd])
    i0 = np.arange(len(k0))
    keep = (n10[n01] == i0) & (r01 <= ratio) & (r10[n01] <= ratio)
    i0, i1 = i0[keep], n01[keep]
    r = np.maximum(r01[i0], r10[i1]).astype(np.float32)
    return SiftMatches(k0[i0], k1[i1], o0[i0], o1[i1], s0[i0], s1[i1], r, tuple(image0.shape[:2]),
                       tuple(image1.shape[:2]), "opencv")


def sift_matches(image0: np.ndarray, image1: np.ndarray, num_features: int = 4000, ratio: float = 0.8,
                 backend: str = "kornia") -> SiftMatches:
    """Putative SIFT matches of two images (mutual nearest neighbours passing the ratio test).

    Args:
        image0, image1: ``(H, W, 3)`` uint8 or float in [0, 1] (or ``(H, W)`` grey).
        num_features: keypoints per image at most.
        ratio: ratio-test threshold.
        backend: ``"kornia"`` (the project's SIFT; the same matches as
            :func:`depthguided_torch.matching.features.extract_and_match`) or ``"opencv"`` (``cv2.SIFT``,
            about 10x faster on CPU).

    Returns:
        :class:`SiftMatches`.
    """
    from ..core.check import check_choice, check_positive

    check_choice("sift backend", backend, ("kornia", "opencv"))
    check_positive("num_features", num_features, integer=True)
    im0, im1 = _as_float_image(image0, "image0"), _as_float_image(image1, "image1")
    fn = _kornia_sift if backend == "kornia" else _opencv_sift
    return fn(im0, im1, num_features, float(ratio))
