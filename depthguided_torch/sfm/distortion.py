"""Lens distortion: a camera's keypoints in its undistorted (pinhole) image, and F / H back in the raw one.

Epipolar geometry and homographies hold between *undistorted* images only. A COLMAP camera whose
model has distortion parameters (``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV``, ``FULL_OPENCV``,
``OPENCV_FISHEYE``, ... with any of them non-zero) moves its keypoints away from their epipolar
lines by its distortion, tens of pixels near the corners of a wide-angle lens (a UAV camera).
COLMAP's verification fits E on undistorted camera coordinates (``Camera.cam_from_img``) and F and
H on the raw pixels. Here the filter sees every keypoint where the camera's pinhole part (its
``calibration_matrix()``) would put it without distortion, so its fundamental matrix, homography,
local check and E are all exact. Depth is sampled at the raw keypoints (depth maps are of the
raw image).

The F and H a :class:`pycolmap.TwoViewGeometry` holds are in the raw pixels by COLMAP's
convention; there no exact F or H exists under distortion, so :func:`raw_models` writes
least-squares fits on the raw coordinates of the kept matches that each undistorted model
explains (normalised 8-point with the rank-2 projection, normalised DLT), as COLMAP's own fits
on raw pixels describe them. E lives in camera coordinates: the same in both.

A camera without distortion (pinhole models, or every distortion parameter 0, as in the
cameras that hloc and ``pycolmap.import_images`` create before mapping) is left alone: the
keypoints are not touched and the results are those of a run without this module.
"""

from __future__ import annotations

import numpy as np

__all__ = ["distorts", "raw_models", "undistort_keypoints"]


def distorts(camera) -> bool:
    """Whether a ``pycolmap.Camera``'s keypoints are moved by distortion (a perspective model
    with a non-zero distortion parameter). Non-perspective models are left alone (their
    keypoints have no pinhole image)."""
    return bool(camera.is_perspective()) and not bool(camera.is_undistorted())


def undistort_keypoints(camera, kpts: np.ndarray) -> np.ndarray:
    """``(N, 2)`` keypoints in the pixel-centre convention -> where the camera's pinhole part
    puts them without distortion (the same convention, float64). A keypoint the model cannot
    undistort (beyond the range where its distortion is invertible: NaN from ``cam_from_img``)
    keeps its raw coordinates."""
    kpts = np.asarray(kpts, dtype=np.float64).reshape(-1, 2)
    if len(kpts) == 0:
        return kpts.copy()
    normalised = np.asarray(camera.cam_from_img(kpts + 0.5), dtype=np.float64).reshape(-1, 2)  # COLMAP's corner convention
    K = np.asarray(camera.calibration_matrix(), dtype=np.float64)
    out = normalised @ K[:2, :2].T + K[:2, 2] - 0.5
    bad = ~np.isfinite(out).all(1)
    out[bad] = kpts[bad]
    return out


def _hartley(x: np.ndarray) -> np.ndarray:
    """The similarity that moves ``x`` to its centroid with mean distance sqrt(2)."""
    c = x.mean(0)
    d = np.sqrt(((x - c) ** 2).sum(1)).mean()
    s = np.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _homogeneous(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.c_[x, np.ones(len(x))] @ T.T


def _fundamental_lstsq(x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    T0, T1 = _hartley(x0), _hartley(x1)
    a, b = _homogeneous(T0, x0), _homogeneous(T1, x1)
    A = (b[:, :, None] * a[:, None, :]).reshape(-1, 9)  # x1^T F x0 = 0, row-major F
    F = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 3)
    u, s, vt = np.linalg.svd(F)
    F = (u * np.array([s[0], s[1], 0.0])) @ vt
    F = T1.T @ F @ T0
    return F / np.abs(F).max()


def _homography_lstsq(x0: np.ndarray, x1: np.ndarray) -> np.ndarray | None:
    T0, T1 = _hartley(x0), _hartley(x1)
    a, b = _homogeneous(T0, x0), _homogeneous(T1, x1)
    z = np.zeros_like(a)
    A = np.concatenate([np.concatenate([z, -b[:, 2:] * a, b[:, 1:2] * a], 1),
                        np.concatenate([b[:, 2:] * a, z, -b[:, :1] * a], 1)])
    H = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 3)
    H = np.linalg.inv(T1) @ H @ T0
    return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else None


def _sampson_sq(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    a, b = np.c_[x0, np.ones(len(x0))], np.c_[x1, np.ones(len(x1))]
    Fa, Ftb = a @ F.T, b @ F
    num = (b * Fa).sum(1) ** 2
    return num / np.maximum(Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2, 1e-300)


def _transfer_sq(H: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    h = np.c_[x0, np.ones(len(x0))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        e = ((h[:, :2] / h[:, 2:] - x1) ** 2).sum(1)
    return np.where(np.isfinite(e), e, np.inf)


def raw_models(raw: tuple, undistorted: tuple, inlier_matches: np.ndarray, F, H, threshold: float):
    """F and H of a pair in its raw pixels (pixel-centre convention), given the pair's models
    ``F`` / ``H`` in the undistorted images: least-squares fits on the raw keypoints of the kept
    matches that the undistorted model explains (Sampson distance <= ``threshold``, transfer
    error < ``threshold``, as :mod:`.verify` counts them). ``raw`` / ``undistorted``: the two
    images' keypoints ``(kpts0, kpts1)``. None stays None, as does a model with too few such
    matches (8 for F, 4 for H)."""
    m = np.asarray(inlier_matches, dtype=np.int64).reshape(-1, 2)
    r0, r1 = np.asarray(raw[0], np.float64)[m[:, 0]], np.asarray(raw[1], np.float64)[m[:, 1]]
    u0, u1 = np.asarray(undistorted[0], np.float64)[m[:, 0]], np.asarray(undistorted[1], np.float64)[m[:, 1]]
    thr2 = float(threshold) ** 2
    F_raw = H_raw = None
    if F is not None:
        f_in = _sampson_sq(np.asarray(F, np.float64), u0, u1) <= thr2
        F_raw = _fundamental_lstsq(r0[f_in], r1[f_in]) if f_in.sum() >= 8 else None
    if H is not None:
        h_in = _transfer_sq(np.asarray(H, np.float64), u0, u1) < thr2
        H_raw = _homography_lstsq(r0[h_in], r1[h_in]) if h_in.sum() >= 4 else None
    return F_raw, H_raw
