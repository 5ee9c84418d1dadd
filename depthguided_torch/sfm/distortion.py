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
import torch

from ..core.epipolar import eight_point_system, sampson_distance_sq, solve_eight_point
from ..core.geometry import (
    apply_transform,
    normalization_transform,
    transfer_error_sq,
    weighted_dlt,
)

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


def raw_models(raw: tuple, undistorted: tuple, inlier_matches: np.ndarray, F, H, threshold: float):
    """F and H of a pair in its raw pixels (pixel-centre convention), given the pair's models
    ``F`` / ``H`` in the undistorted images: least-squares fits (the filter's normalised 8-point
    solve with rank 2, :func:`~depthguided_torch.core.geometry.weighted_dlt`) on the raw keypoints
    of the kept matches that the undistorted model explains (Sampson distance <= ``threshold``,
    transfer error < ``threshold``, as :mod:`.verify` counts them). ``raw`` / ``undistorted``: the
    two images' keypoints ``(kpts0, kpts1)``. None stays None, as does a model with too few such
    matches (8 for F, 4 for H). Float64 on the CPU, once per pair written."""
    m = np.asarray(inlier_matches, dtype=np.int64).reshape(-1, 2)
    rows = lambda k, j: torch.from_numpy(np.asarray(k, np.float64)[m[:, j]])[None]  # (1, M, 2)
    r0, r1, u0, u1 = rows(raw[0], 0), rows(raw[1], 1), rows(undistorted[0], 0), rows(undistorted[1], 1)
    model = lambda X: torch.as_tensor(np.asarray(X, np.float64))[None]
    thr2 = float(threshold) ** 2
    F_raw = H_raw = None
    if F is not None:
        w = (sampson_distance_sq(model(F), u0, u1) <= thr2).double()
        if w.sum() >= 8:
            T0, T1 = normalization_transform(r0, w), normalization_transform(r1, w)
            Fn = solve_eight_point(eight_point_system(apply_transform(T0, r0), apply_transform(T1, r1)), w)
            F_raw = (T1.transpose(-1, -2) @ Fn @ T0)[0].numpy()
            F_raw = F_raw / np.abs(F_raw).max()
    if H is not None:
        w = (transfer_error_sq(model(H), u0, u1) < thr2).double()
        if w.sum() >= 4:
            Hr, ok = weighted_dlt(r0, r1, w)
            H_raw = Hr[0].numpy() if bool(ok[0]) else None
    return F_raw, H_raw
