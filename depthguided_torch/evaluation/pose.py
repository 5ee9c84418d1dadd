"""Relative pose from kept matches, and pose accuracy (the SuperGlue / LoFTR / LightGlue protocol).

For a pair with intrinsics ``K0, K1`` and a ground-truth relative pose ``x_cam1 = R x_cam0 + t``,
every method's kept matches go through ONE estimator, the same for every method, so that pose
accuracy measures the matches and not the solver:

1. fewer than :data:`MIN_MATCHES` kept matches: no pose (infinite error);
2. the matches are normalised with the intrinsics (``K^-1 [x, y, 1]``) and
   ``cv2.findEssentialMat(..., method=cv2.RANSAC, prob=0.99999, threshold=1 px / mean focal)``
   runs after ``cv2.setRNGSeed(seed)``. It is deterministic; in OpenCV 5.1 its result does not
   change with that seed (ten seeds give the same AUC to 0.01 on synthetic 20), but it does
   change with the order of the matches: on synthetic 20 the AUC@10 of one method's kept
   matches moves by 1.8-2.1 points (standard deviation over ten orders, every method), more
   than the methods differ there (session 17, docs/results.md);
3. ``cv2.recoverPose`` (cheirality) on each returned essential matrix, keeping the one with the
   most points in front of both cameras; no essential matrix or no point in front: infinite error.

Errors (degrees): rotation ``arccos((trace(R_gt^T R) - 1) / 2)``; translation the angle between
``t`` and ``t_gt``, folded to ``min(e, 180 - e)`` (an essential matrix fixes ``t`` only up to sign
and scale); the pose error is ``max(rotation, translation)``. AUC at 5 / 10 / 20 degrees is the
area under the cumulative error curve (the fraction of pairs with error <= x, linear between the
sorted errors, from (0, 0)) up to the threshold, divided by it: :func:`pose_auc`, the definition of
SuperGlue's ``pose_auc`` used by LoFTR and LightGlue. Pairs that failed count with infinite error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..core.check import InvalidInputError

__all__ = [
    "MIN_MATCHES",
    "PIXEL_THRESHOLD",
    "POSE_THRESHOLDS",
    "estimate_relative_pose",
    "kept_pose_error",
    "pair_pose",
    "pose_auc",
    "pose_error",
]

#: AUC thresholds, degrees.
POSE_THRESHOLDS = (5.0, 10.0, 20.0)
#: fewer kept matches than this: no pose (infinite error).
MIN_MATCHES = 5
#: RANSAC threshold of the essential-matrix estimator, pixels (divided by the mean focal length).
PIXEL_THRESHOLD = 1.0
_CONFIDENCE = 0.99999


def pair_pose(pair):
    """``(K0, K1, R, t)`` of a :class:`~depthguided_torch.evaluation.datasets.LabelledPair`, or None.

    From ``meta["K0"], meta["K1"]`` with ``meta["R"], meta["t"]`` (the relative pose of a pairs
    file, ``x_cam1 = R x_cam0 + t``) or ``meta["R0"], meta["t0"], meta["R1"], meta["t1"]``
    (world-to-camera poses of the synthetic renderers: ``R = R1 R0^T``, ``t = t1 - R t0``).
    """
    m = pair.meta
    if "K0" not in m or "K1" not in m:
        return None
    K0, K1 = np.asarray(m["K0"], np.float64), np.asarray(m["K1"], np.float64)
    if "R" in m and "t" in m:
        R, t = np.asarray(m["R"], np.float64), np.asarray(m["t"], np.float64).reshape(3)
    elif all(k in m for k in ("R0", "t0", "R1", "t1")):
        R0, R1 = np.asarray(m["R0"], np.float64), np.asarray(m["R1"], np.float64)
        R = R1 @ R0.T
        t = np.asarray(m["t1"], np.float64).reshape(3) - R @ np.asarray(m["t0"], np.float64).reshape(3)
    else:
        return None
    if np.linalg.norm(t) < 1e-12:
        return None  # no baseline: the translation direction is undefined
    return K0, K1, R, t


def need_cv2():
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("pose accuracy needs OpenCV: pip install 'depthguided_torch[eval]'") from exc
    return cv2


def to_camera_coordinates(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (pts - K[[0, 1], [2, 2]][None]) / K[[0, 1], [0, 1]][None]


def estimate_relative_pose(kpts0, kpts1, K0, K1, *, threshold: float = PIXEL_THRESHOLD, seed: int = 0):
    """The relative pose of two views from matches (the module's estimator).

    Args:
        kpts0, kpts1: ``(N, 2)`` pixel coordinates (integer = pixel centre).
        K0, K1: ``(3, 3)`` intrinsics.
        threshold: RANSAC threshold in pixels (divided by the mean of the four focal lengths).
        seed: ``cv2.setRNGSeed`` before the fit.

    Returns:
        ``(R (3, 3), t (3,) unit, inliers (N,) bool)``, or None (fewer than :data:`MIN_MATCHES`
        matches, no essential matrix, no point in front of both cameras).
    """
    cv2 = need_cv2()
    k0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    k1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if k0.shape != k1.shape:
        raise InvalidInputError(f"kpts0 and kpts1 must have the same shape (N, 2), got {k0.shape} and {k1.shape}")
    if len(k0) < MIN_MATCHES:
        return None
    K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
    n0, n1 = to_camera_coordinates(k0, K0), to_camera_coordinates(k1, K1)
    thr = float(threshold) / float(np.mean([K0[0, 0], K1[0, 0], K0[1, 1], K1[1, 1]]))
    cv2.setRNGSeed(int(seed))
    E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), method=cv2.RANSAC, prob=_CONFIDENCE, threshold=thr)
    if E is None or mask is None:
        return None
    best, best_n = None, 0
    for Ei in np.split(E, len(E) // 3):
        n, R, t = cv2.recoverPose(Ei, n0, n1, np.eye(3), 1e9, mask=mask.copy())[:3]  # no far-point cut
        if n > best_n:
            best_n, best = n, (R, t.reshape(3) / max(np.linalg.norm(t), 1e-300), mask.reshape(-1) > 0)
    return best


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    cos = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def pose_error(R_gt, t_gt, R, t):
    """``(rotation error, translation error)`` in degrees (translation folded to ``min(e, 180 - e)``)."""
    R_gt, R = np.asarray(R_gt, np.float64), np.asarray(R, np.float64)
    cos = (np.trace(R_gt.T @ R) - 1.0) / 2.0
    err_r = math.degrees(math.acos(min(1.0, max(-1.0, float(cos)))))
    err_t = _angle(np.asarray(t, np.float64).reshape(3), np.asarray(t_gt, np.float64).reshape(3))
    return err_r, min(err_t, 180.0 - err_t)


def pose_auc(errors, thresholds: Sequence[float] = POSE_THRESHOLDS) -> list:
    """Area under the cumulative pose-error curve up to each threshold, divided by it (in [0, 1]).

    The curve rises by ``1 / n`` at each sorted error (linear in between, from (0, 0)) and is
    integrated with the trapezoid rule up to the threshold, where it is held at its last value;
    infinite (failed) errors never enter the area. SuperGlue's ``pose_auc`` (also LoFTR's and
    LightGlue's). An empty list gives NaN.

    Raises:
        InvalidInputError: a NaN or negative error, or a threshold <= 0.
    """
    e = np.asarray(list(errors), np.float64).reshape(-1)
    if np.isnan(e).any() or (e < 0).any():
        raise InvalidInputError(f"pose errors must be >= 0 (inf for failures), got {e.tolist()!r}")
    if any(not (float(t) > 0) for t in thresholds):
        raise InvalidInputError(f"pose AUC thresholds must be > 0, got {list(thresholds)!r}")
    if not len(e):
        return [math.nan for _ in thresholds]
    e = np.r_[0.0, np.sort(e)]
    recall = np.r_[0.0, np.arange(1, len(e)) / (len(e) - 1)]
    out = []
    for thr in thresholds:
        last = int(np.searchsorted(e, thr))
        x = np.r_[e[:last], thr]
        y = np.r_[recall[:last], recall[last - 1]]
        out.append(float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0) / thr))
    return out


def kept_pose_error(pair, kept, seed: int = 0, *, pose=None) -> dict:
    """Pose error of the matches ``kept`` (``(N,)`` bool) of a posed pair.

    Returns:
        ``{"error_R", "error_t", "error"}`` in degrees (inf where no pose was estimated) and
        ``"num_matches"`` (the kept matches). ``pose``: the pair's :func:`pair_pose` if known.

    Raises:
        InvalidInputError: the pair has no intrinsics and ground-truth pose.
    """
    pose = pair_pose(pair) if pose is None else pose
    if pose is None:
        raise InvalidInputError(f"pair {pair.name!r} has no intrinsics and ground-truth pose (meta K0, K1 and R, t)")
    K0, K1, R_gt, t_gt = pose
    kept = np.asarray(kept, bool).reshape(-1)
    est = estimate_relative_pose(pair.kpts0[kept], pair.kpts1[kept], K0, K1, seed=seed)
    if est is None:
        err_r = err_t = math.inf
    else:
        err_r, err_t = pose_error(R_gt, t_gt, est[0], est[1])
    return {"error_R": err_r, "error_t": err_t, "error": max(err_r, err_t), "num_matches": int(kept.sum())}
