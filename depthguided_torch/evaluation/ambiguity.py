"""Pairs that support cannot decide: a rigid motion other than the true one explains as many matches.

On a scene built of repeated blocks, facades and window grids, the false matches that repetition
makes need not be scattered: a whole group of them can be shifted by one period of the scene, and
such a group is consistent with a real camera motion, the true one displaced by that period.
Where that motion explains at least as many matches as the true one does, every verifier that
keeps the model with the most support (RANSAC, MAGSAC++, COLMAP's verification, and this
project's filters) can be expected to pick it, and depth cannot tell the two apart where the
scene repeats in depth too (the displaced motion sees the same depths). Which model a method
lands on in such a pair is luck, not quality, so the evaluation reports such pairs apart
(``benchmarks/hard_ambiguity.py``, ``benchmarks/goal.py``).

:func:`rigid_alternative` measures it with the ground truth of a posed pair: the support of the
true motion (every match within ``threshold`` px of the true essential matrix's epipolar lines,
in Sampson distance, true or false) against the strongest rigid motion among the remaining
false matches (an essential matrix with the pair's true intrinsics, OpenCV's five-point RANSAC on
them, the most inliers over ``runs`` seeds). The pair is *ambiguous* where the alternative's
support is at least the true motion's.
"""

from __future__ import annotations

import numpy as np
import torch

from ..core.check import InvalidInputError, check_positive
from ..core.epipolar import sampson_distance_sq
from ..core.geometry import cross_matrix
from .pose import need_cv2, pair_pose, pose_error, to_camera_coordinates

__all__ = ["rigid_alternative"]

#: five-point RANSAC confidence of the alternative's search (the pose estimator's)
_CONFIDENCE = 0.99999


def rigid_alternative(pair, *, threshold: float = 1.5, runs: int = 3) -> dict:
    """The true motion's support against the strongest other rigid motion's (see module doc).

    Args:
        pair: a posed :class:`~depthguided_torch.evaluation.datasets.LabelledPair` (intrinsics
            and ground-truth poses in ``meta``, as the synthetic renderers write them).
        threshold: inlier threshold in pixels (Sampson distance for the true motion; the
            five-point RANSAC's, divided by the mean focal length, for the alternative).
        runs: RANSAC seeds (``cv2.setRNGSeed``) of the alternative's search; the best is kept.

    Returns:
        ``{"num_true", "true_support", "alternative_support", "alternative_error", "ambiguous"}``:
        the labelled true matches; the matches within ``threshold`` of the true motion; the
        inliers of the alternative (0 where fewer than five false matches remain or no model is
        found); its pose error against the truth in degrees (``max(rotation, translation)``,
        None without a model); whether ``alternative_support >= true_support``.

    Raises:
        InvalidInputError: a pair without intrinsics and poses, a bad threshold or run count.
    """
    check_positive("threshold", threshold)
    check_positive("runs", runs, integer=True)
    pose = pair_pose(pair)
    if pose is None:
        raise InvalidInputError(f"pair {getattr(pair, 'name', '?')!r} has no intrinsics and ground-truth pose in meta")
    cv2 = need_cv2()
    K0, K1, R, t = pose
    k0, k1 = np.asarray(pair.kpts0, np.float64), np.asarray(pair.kpts1, np.float64)
    truth = np.asarray(pair.truth, bool)
    F = np.linalg.inv(K1).T @ cross_matrix(torch.from_numpy(t)).numpy() @ R @ np.linalg.inv(K0)
    as_batch = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float64))[None]
    on_true = (sampson_distance_sq(as_batch(F), as_batch(k0), as_batch(k1))[0] <= threshold**2).numpy()
    rest = ~on_true & ~truth  # false matches the true motion does not explain
    out = {"num_true": int(truth.sum()), "true_support": int(on_true.sum()), "alternative_support": 0, "alternative_error": None}
    if rest.sum() >= 5:
        n0, n1 = to_camera_coordinates(k0[rest], K0), to_camera_coordinates(k1[rest], K1)
        thr = float(threshold) / float(np.mean([K0[0, 0], K1[0, 0], K0[1, 1], K1[1, 1]]))
        for seed in range(int(runs)):
            cv2.setRNGSeed(seed)
            E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), method=cv2.RANSAC, prob=_CONFIDENCE, threshold=thr)
            if E is None or mask is None or int(mask.sum()) <= out["alternative_support"]:
                continue
            _, Ra, ta, _ = cv2.recoverPose(E[:3], n0, n1, np.eye(3), mask=mask.copy())
            out["alternative_support"] = int(mask.sum())
            out["alternative_error"] = float(max(pose_error(R, t, Ra, ta.reshape(3))))
    out["ambiguous"] = out["alternative_support"] >= out["true_support"]
    return out
