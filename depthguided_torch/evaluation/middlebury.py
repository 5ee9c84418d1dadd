"""The Middlebury 2014 Motorcycle stereo pair that scikit-image ships (real, dense ground-truth
disparity): SIFT matches labelled by disparity, depth up to scale ``1 / (d + doffs)``."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Optional

import numpy as np

from ..core.check import InvalidInputError
from .labelled_pair import LabelledPair, with_monocular_depth
from .sift import SiftMatches, sift_matches

__all__ = [
    "MOTORCYCLE_DOFFS",
    "StereoPair",
    "disparity_labels",
    "disparity_to_depth",
    "load_motorcycle",
    "motorcycle_pair",
    "warp_disparity_to_right",
]


#: ``doffs`` of the down-sampled Motorcycle pair (principal point dx, from scikit-image's docstring).
MOTORCYCLE_DOFFS = 31.086


@dataclass
class StereoPair:
    """A rectified stereo pair with left disparity and the right disparity warped from it."""

    image0: np.ndarray
    image1: np.ndarray
    disparity0: np.ndarray
    disparity1: np.ndarray
    doffs: float


def _need_skimage():
    try:
        import skimage.data  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("the Motorcycle pair needs scikit-image: pip install 'depthguided_torch[demo]'") from exc
    return skimage.data


def warp_disparity_to_right(disparity0: np.ndarray) -> np.ndarray:
    """Forward-warp a left disparity map to the right view (``x_R = x_L - d``), nearest pixel,
    keeping the largest disparity (the nearest surface) where several land; holes are NaN."""
    H, W = disparity0.shape
    ok = np.isfinite(disparity0) & (disparity0 > 0)
    ys, xs = np.nonzero(ok)
    d = disparity0[ys, xs].astype(np.float64)
    xr = np.round(xs - d).astype(np.int64)
    keep = (xr >= 0) & (xr < W)
    out = np.full(H * W, -np.inf)
    np.maximum.at(out, ys[keep] * W + xr[keep], d[keep])
    out = out.reshape(H, W)
    out[~np.isfinite(out)] = np.nan
    return out.astype(np.float32)


@lru_cache(maxsize=1)
def load_motorcycle() -> StereoPair:
    """The Middlebury Motorcycle pair shipped by scikit-image (no download)."""
    data = _need_skimage()
    left, right, disp = data.stereo_motorcycle()
    disp = np.asarray(disp, dtype=np.float32).copy()
    disp[~np.isfinite(disp) | (disp <= 0)] = np.nan
    return StereoPair(np.ascontiguousarray(left), np.ascontiguousarray(right), disp, warp_disparity_to_right(disp), MOTORCYCLE_DOFFS)


def disparity_to_depth(disparity: np.ndarray, doffs: float = MOTORCYCLE_DOFFS, kind: str = "inverse") -> np.ndarray:
    """Depth-like map from disparity: ``"inverse"`` gives depth up to scale ``1 / (d + doffs)``,
    ``"disparity"`` the disparity itself (the paper's recipe only needs an ordering)."""
    if kind == "inverse":
        return (1.0 / (disparity + doffs)).astype(np.float32)
    if kind == "disparity":
        return disparity.astype(np.float32)
    raise InvalidInputError(f"kind must be 'inverse' or 'disparity', got {kind!r}")


def disparity_labels(kpts0: np.ndarray, kpts1: np.ndarray, disparity0: np.ndarray, tol: float = 2.0):
    """Ground truth of rectified-stereo matches from the left disparity (nearest pixel).

    Returns:
        truth ``(N,)`` bool and known ``(N,)`` bool (disparity defined at the left keypoint).
    """
    H, W = disparity0.shape
    xi = np.clip(np.round(kpts0[:, 0]).astype(int), 0, W - 1)
    yi = np.clip(np.round(kpts0[:, 1]).astype(int), 0, H - 1)
    d = disparity0[yi, xi]
    known = np.isfinite(d)
    truth = known & (np.abs((kpts0[:, 0] - kpts1[:, 0]) - np.nan_to_num(d)) < tol) & (np.abs(kpts0[:, 1] - kpts1[:, 1]) < tol)
    return truth, known


@lru_cache(maxsize=4)
def _motorcycle_matches(num_features: int, ratio: float) -> "SiftMatches":
    pair = load_motorcycle()
    return sift_matches(pair.image0, pair.image1, num_features=num_features, ratio=ratio)


def motorcycle_pair(num_features: int = 4000, ratio: float = 0.8, depth: str = "inverse",
                    depth_noise: Optional[float] = None) -> LabelledPair:
    """The Motorcycle pair with kornia-SIFT putative matches labelled by disparity.

    Matches with unknown disparity are left out. ``depth``: ``"inverse"`` (``1 / (d + doffs)``)
    or ``"disparity"``; the right map is the left disparity warped to the right view.
    ``depth_noise``: None for the ground-truth depth, or a strength ``S >= 0`` of simulated
    monocular depth (:func:`with_monocular_depth`, seeds 0 and 1 for the two views); the labels
    always come from the ground-truth disparity. ``meta["sift"]`` holds the keypoint orientations,
    scales and ratios of the matches (for AdaLAM).
    """
    pair = load_motorcycle()
    sm = _motorcycle_matches(num_features, ratio)
    k0, k1 = sm.kpts0, sm.kpts1
    truth, known = disparity_labels(k0, k1, pair.disparity0)
    out = LabelledPair(
        name="motorcycle",
        kpts0=k0[known],
        kpts1=k1[known],
        truth=truth[known],
        image0=pair.image0,
        image1=pair.image1,
        depth0=disparity_to_depth(pair.disparity0, pair.doffs, depth),
        depth1=disparity_to_depth(pair.disparity1, pair.doffs, depth),
        meta={"doffs": pair.doffs, "depth": depth, "left_out_unknown": int((~known).sum()),
              "sift": sm.subset(known).meta()},
    )
    return out if depth_noise is None else with_monocular_depth(out, depth_noise, seed=0)
