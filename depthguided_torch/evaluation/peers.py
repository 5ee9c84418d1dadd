"""Peer outlier-rejection methods, each run by its own library, with the harness's signature.

Every function takes a :class:`~depthguided_torch.evaluation.datasets.LabelledPair` (putative matches
``kpts0, kpts1 (N, 2)``), an inlier ``threshold`` in pixels and a ``seed``, and returns the kept
matches as an ``(N,)`` bool numpy array:

- :func:`opencv_homography`: ``cv2.findHomography`` with ``RANSAC``, ``LMEDS`` or ``USAC_MAGSAC``
  (one global homography; confidence 0.999, at most 2000 iterations, as the project's engine);
- :func:`sequential_homographies`: sequential multi-homography RANSAC on the project's engine
  (:func:`~depthguided_torch.core.robust.fit_homographies`): fit, remove the inliers, repeat until a
  model has fewer than ``min_inliers`` inliers; the kept matches are the union of the models'
  inliers;
- :func:`opencv_fundamental`: ``cv2.findFundamentalMat`` with ``USAC_MAGSAC`` (the epipolar check
  of SfM pipelines: keeps every match near its epipolar line, planar or not);
- :func:`poselib_fundamental`: PoseLib's ``estimate_fundamental`` (LO-RANSAC on the 7-point solver
  with a bundle refinement of F on the inliers; threshold = ``max_epipolar_error``, a Sampson
  distance; seeded);
- :func:`degensac_fundamental`: ``pydegensac.findFundamentalMatrix`` (DEGENSAC: LO-RANSAC with the
  plane-and-parallax degeneracy test; Sampson error; seeded);
- :func:`superansac_fundamental` / :func:`superansac_homography`: SupeRANSAC (``pysuperansac``,
  Barath et al. 2025) with its default pipeline (MAGSAC++ scoring, nested-RANSAC local optimisation,
  iterated least squares at the end); F residual: Sampson distance, H residual: reprojection error
  in image 1. It takes no seed: it is stochastic, and the harness averages it over several runs;
- :func:`adalam`: kornia's AdaLAM (``kornia.feature.adalam.AdalamFilter.filter_matches``) on the
  same putative matches, which needs each match's keypoint orientations and scales: only pairs
  whose features the project computed itself carry them (``pair.meta["sift"]``); others raise
  :class:`MethodUnavailable`.

OpenCV, PoseLib, pydegensac and pysuperansac are optional dependencies (``pip install
'depthguided_torch[eval]'``), imported inside the functions; without PoseLib, pydegensac or
pysuperansac their peers raise :class:`MethodUnavailable` (the tables say "n/a").

Coordinates: every library gets the pair's pixel coordinates unchanged (integer = pixel centre, the
project's convention). An epipolar or homography residual is invariant to a common shift of both
images' coordinates, so the libraries' own conventions (pixel centre at 0 or 0.5) do not change
which matches they keep; SupeRANSAC's grid neighbourhood also gets the image sizes.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from ..core.check import InvalidInputError, check_choice, check_positive
from .pose import to_camera_coordinates

__all__ = [
    "MethodUnavailable",
    "OPENCV_HOMOGRAPHY_METHODS",
    "opencv_homography",
    "opencv_fundamental",
    "opencv_essential",
    "sequential_homographies",
    "poselib_fundamental",
    "degensac_fundamental",
    "superansac_fundamental",
    "superansac_homography",
    "adalam",
]

#: ``method`` names of :func:`opencv_homography` and the OpenCV flags they stand for.
OPENCV_HOMOGRAPHY_METHODS = ("ransac", "lmeds", "usac_magsac")


class MethodUnavailable(Exception):
    """A method cannot run on a pair (e.g. AdaLAM without keypoint orientations); ``str`` says why."""


def _cv2():
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("the OpenCV peers need opencv: pip install 'depthguided_torch[eval]'") from exc
    return cv2


def _points(pair):
    """Contiguous float64 ``(N, 2)`` copies of the pair's matches."""
    k0 = np.ascontiguousarray(pair.kpts0, dtype=np.float64).reshape(-1, 2)
    k1 = np.ascontiguousarray(pair.kpts1, dtype=np.float64).reshape(-1, 2)
    return k0, k1


def _mask_from_cv(mask, n: int) -> np.ndarray:
    if mask is None:
        return np.zeros(n, dtype=bool)
    return np.asarray(mask).reshape(-1).astype(bool)


def opencv_homography(pair, threshold: float = 3.0, seed: int = 0, method: str = "ransac") -> np.ndarray:
    """``cv2.findHomography`` inliers (one global homography).

    Args:
        pair: the :class:`~depthguided_torch.evaluation.datasets.LabelledPair`.
        threshold: ``ransacReprojThreshold`` in pixels (ignored by LMedS, which sets its own).
        seed: ``cv2.setRNGSeed`` before the call (RANSAC, LMedS; USAC has its own fixed state).
        method: ``"ransac"``, ``"lmeds"`` or ``"usac_magsac"``.

    Returns:
        ``(N,)`` bool; all False with fewer than 4 matches or when OpenCV finds no model.
    """
    cv2 = _cv2()
    check_choice("method", method, OPENCV_HOMOGRAPHY_METHODS)
    check_positive("threshold", threshold)
    flag = {"ransac": cv2.RANSAC, "lmeds": cv2.LMEDS, "usac_magsac": cv2.USAC_MAGSAC}[method]
    k0, k1 = _points(pair)
    if len(k0) < 4:
        return np.zeros(len(k0), dtype=bool)
    cv2.setRNGSeed(int(seed))
    H, mask = cv2.findHomography(k0, k1, flag, float(threshold), maxIters=2000, confidence=0.999)
    return _mask_from_cv(mask, len(k0)) if H is not None else np.zeros(len(k0), dtype=bool)


def opencv_fundamental(pair, threshold: float = 3.0, seed: int = 0) -> np.ndarray:
    """``cv2.findFundamentalMat(..., cv2.USAC_MAGSAC, threshold, 0.999, 2000)`` inliers.

    Returns:
        ``(N,)`` bool; all False with fewer than 8 matches or when OpenCV finds no model.
    """
    cv2 = _cv2()
    check_positive("threshold", threshold)
    k0, k1 = _points(pair)
    if len(k0) < 8:
        return np.zeros(len(k0), dtype=bool)
    cv2.setRNGSeed(int(seed))
    F, mask = cv2.findFundamentalMat(k0, k1, cv2.USAC_MAGSAC, float(threshold), 0.999, 2000)
    return _mask_from_cv(mask, len(k0)) if F is not None else np.zeros(len(k0), dtype=bool)


def opencv_essential(pair, threshold: float = 3.0, seed: int = 0) -> np.ndarray:
    """``cv2.findEssentialMat(..., cv2.USAC_MAGSAC, prob=0.999)`` inliers on camera coordinates
    (``K^-1 x`` with the pair's ``meta["K0"]``, ``meta["K1"]``), the threshold divided by the
    mean of the four focal lengths (OpenCV's own convention for calibrated points).

    Returns:
        ``(N,)`` bool; all False with fewer than 5 matches or when OpenCV finds no model.

    Raises:
        MethodUnavailable: the pair has no intrinsics.
    """
    cv2 = _cv2()
    check_positive("threshold", threshold)
    if "K0" not in pair.meta or "K1" not in pair.meta:
        raise MethodUnavailable("no intrinsics (meta K0 / K1)")
    K0, K1 = (np.asarray(pair.meta[k], np.float64) for k in ("K0", "K1"))
    k0, k1 = _points(pair)
    if len(k0) < 5:
        return np.zeros(len(k0), dtype=bool)
    focal = float(np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]))
    cv2.setRNGSeed(int(seed))
    E, mask = cv2.findEssentialMat(to_camera_coordinates(k0, K0), to_camera_coordinates(k1, K1), np.eye(3), method=cv2.USAC_MAGSAC, prob=0.999,
                                   threshold=float(threshold) / focal)
    return _mask_from_cv(mask, len(k0)) if E is not None else np.zeros(len(k0), dtype=bool)


def sequential_homographies(
    pair,
    threshold: float = 3.0,
    seed: int = 0,
    method: str = "ransac",
    min_inliers: int = 15,
    max_models: int = 10,
) -> np.ndarray:
    """Sequential multi-homography fitting on the project's engine.

    Fit one homography (:func:`~depthguided_torch.core.robust.fit_homographies`, seed ``seed + k`` for
    the ``k``-th model) to the matches not yet explained, keep its inliers, remove them, and repeat
    while the new model has at least ``min_inliers`` inliers (and at most ``max_models`` times).

    Returns:
        ``(N,)`` bool, the union of the accepted models' inliers.
    """
    from ..core.robust import METHODS, fit_homographies

    check_choice("method", method, METHODS)
    check_positive("threshold", threshold)
    check_positive("min_inliers", min_inliers, integer=True)
    check_positive("max_models", max_models, integer=True)
    k0, k1 = _points(pair)
    kept = np.zeros(len(k0), dtype=bool)
    left = np.arange(len(k0))
    for k in range(max_models):
        if len(left) < max(min_inliers, 4):
            break
        src = torch.from_numpy(k0[left])[None]
        dst = torch.from_numpy(k1[left])[None]
        fit = fit_homographies(src, dst, method=method, threshold=float(threshold), seed=int(seed) + k)
        inl = fit.inliers[0].numpy()
        if not bool(fit.success[0]) or int(inl.sum()) < min_inliers:
            break
        kept[left[inl]] = True
        left = left[~inl]
    return kept


def _optional(module: str, what: str):
    """Import an optional peer library, or raise :class:`MethodUnavailable` naming the extra."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MethodUnavailable(f"{what} needs the {module} package: pip install 'depthguided_torch[eval]'") from exc


def _mask_from_indices(indices, n: int) -> np.ndarray:
    kept = np.zeros(n, dtype=bool)
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    kept[idx[(idx >= 0) & (idx < n)]] = True
    return kept


def poselib_fundamental(pair, threshold: float = 3.0, seed: int = 0) -> np.ndarray:
    """PoseLib's ``estimate_fundamental`` inliers (LO-RANSAC, then bundle refinement of F).

    ``RansacOptions``: ``max_epipolar_error = threshold`` (PoseLib compares it with the Sampson
    distance), ``seed = seed``, PoseLib's defaults otherwise (success probability 0.9999, 1000 to
    100000 iterations); ``BundleOptions``: PoseLib's defaults (Cauchy loss, 100 iterations).

    Raises:
        MethodUnavailable: PoseLib is not installed.

    Returns:
        ``(N,)`` bool; all False with fewer than 8 matches or when PoseLib finds no model.
    """
    poselib = _optional("poselib", "the PoseLib peer")
    check_positive("threshold", threshold)
    k0, k1 = _points(pair)
    if len(k0) < 8:
        return np.zeros(len(k0), dtype=bool)
    _, info = poselib.estimate_fundamental(k0, k1, {"max_epipolar_error": float(threshold), "seed": int(seed)}, {})
    kept = np.asarray(info.get("inliers", []), dtype=bool).reshape(-1)
    return kept if kept.shape == (len(k0),) else np.zeros(len(k0), dtype=bool)


def degensac_fundamental(pair, threshold: float = 3.0, seed: int = 0) -> np.ndarray:
    """``pydegensac.findFundamentalMatrix(k0, k1, threshold, 0.9999, 100000, seed=seed)`` inliers.

    DEGENSAC with its defaults: Sampson error (``error_type="sampson"``), the symmetric-error
    check and the degeneracy (dominant plane) test on.

    Raises:
        MethodUnavailable: pydegensac is not installed.

    Returns:
        ``(N,)`` bool; all False with fewer than 8 matches or when DEGENSAC finds no model.
    """
    pydegensac = _optional("pydegensac", "the DEGENSAC peer")
    check_positive("threshold", threshold)
    k0, k1 = _points(pair)
    if len(k0) < 8:
        return np.zeros(len(k0), dtype=bool)
    F, mask = pydegensac.findFundamentalMatrix(k0, k1, float(threshold), 0.9999, 100000, seed=int(seed))
    return _mask_from_cv(mask, len(k0)) if F is not None else np.zeros(len(k0), dtype=bool)


def _image_sizes(pair, k0: np.ndarray, k1: np.ndarray) -> list:
    """``[w0, h0, w1, h1]`` of the pair's images (their arrays, ``meta["sift"]["hw*"]`` or
    ``meta["frame_wh"]``), else the points' bounding boxes (what SupeRANSAC's grid needs)."""
    meta = pair.meta if isinstance(pair.meta, dict) else {}
    sift = meta.get("sift") or {}
    out = []
    for view, (img, pts) in enumerate(((pair.image0, k0), (pair.image1, k1))):
        if img is not None:
            out += [float(img.shape[1]), float(img.shape[0])]
        elif sift.get(f"hw{view}") is not None:
            h, w = sift[f"hw{view}"]
            out += [float(w), float(h)]
        elif meta.get("frame_wh") is not None:
            out += [float(v) for v in meta["frame_wh"]]
        else:
            out += [float(max(pts[:, 0].max(), 0.0) + 1.0), float(max(pts[:, 1].max(), 0.0) + 1.0)]
    return out


def _superansac(pair, threshold: float, model: str) -> np.ndarray:
    sr = _optional("pysuperansac", "the SupeRANSAC peer")
    check_positive("threshold", threshold)
    k0, k1 = _points(pair)
    n = len(k0)
    if n < (8 if model == "F" else 4):
        return np.zeros(n, dtype=bool)
    # a fresh settings object per call: pysuperansac normalises the threshold in place
    config = sr.RANSACSettings()
    config.inlier_threshold = float(threshold)
    config.confidence = 0.9999
    # PROSAC wants the matches best first: order them by the ratio test where the pair has it
    ratio = (pair.meta.get("sift") or {}).get("ratio") if isinstance(pair.meta, dict) else None
    order = np.arange(n)
    if ratio is not None and np.shape(ratio) == (n,):
        order = np.argsort(np.asarray(ratio, dtype=np.float64), kind="stable")
        config.sampler = sr.SamplerType.PROSAC
    else:
        config.sampler = sr.SamplerType.Uniform
    data = np.ascontiguousarray(np.c_[k0[order], k1[order]])
    sizes = _image_sizes(pair, k0, k1)
    fn = sr.estimateFundamentalMatrix if model == "F" else sr.estimateHomography
    M, inliers, _, _ = fn(data, sizes, config=config)
    if M is None or not np.all(np.isfinite(M)):
        return np.zeros(n, dtype=bool)
    return _mask_from_indices(order[_mask_from_indices(inliers, n)], n)


def superansac_fundamental(pair, threshold: float = 3.0, seed: int = 0) -> np.ndarray:
    """SupeRANSAC's ``estimateFundamentalMatrix`` inliers (Sampson distance below ``threshold``).

    Its default pipeline (MAGSAC++ scoring, nested-RANSAC local optimisation, iterated least
    squares), confidence 0.9999, at most 5000 iterations; PROSAC on matches ordered by their
    ratio-test value where the pair has it, uniform sampling otherwise. ``seed`` is unused:
    pysuperansac takes none, so repeated runs differ (the harness averages them).

    Raises:
        MethodUnavailable: pysuperansac is not installed.
    """
    return _superansac(pair, threshold, "F")


def superansac_homography(pair, threshold: float = 3.0, seed: int = 0) -> np.ndarray:
    """SupeRANSAC's ``estimateHomography`` inliers (one global homography; as
    :func:`superansac_fundamental`, reprojection error in image 1)."""
    return _superansac(pair, threshold, "H")


def _adalam_inputs(pair):
    """Keypoints, orientations, scales and squared ratios of the pair's matches (AdaLAM's inputs)."""
    sift = pair.meta.get("sift") if isinstance(pair.meta, dict) else None
    if not sift:
        raise MethodUnavailable(
            "AdaLAM needs each match's keypoint orientation and scale; this dataset supplies only putative "
            "matches (the project did not compute the features), so AdaLAM cannot run on them"
        )
    n = len(pair.kpts0)
    for key in ("orientation0", "orientation1", "scale0", "scale1", "ratio"):
        if np.asarray(sift[key]).shape != (n,):
            raise InvalidInputError(f"pair {pair.name!r}: meta['sift'][{key!r}] must have shape ({n},), got {np.shape(sift[key])}")
    f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))
    return f(pair.kpts0), f(pair.kpts1), f(sift["orientation0"]), f(sift["orientation1"]), f(sift["scale0"]), \
        f(sift["scale1"]), f(sift["ratio"]) ** 2, sift["hw0"], sift["hw1"]


def adalam(pair, threshold: float = 3.0, seed: int = 0, config: Optional[dict] = None) -> np.ndarray:
    """kornia's AdaLAM on the pair's putative matches.

    AdaLAM is given the putative matches as its nearest-neighbour list (keypoint ``i`` of image 0
    matched to keypoint ``i`` of image 1), the squared ratio-test values as its scores (lower is
    better, as its own matcher computes them), all matches as mutual, and the image sizes; it then
    verifies each match by local affine models around seed matches, using orientations and scales.
    It has no pixel threshold of its own: ``threshold`` is unused (kornia's default configuration,
    or ``config``); ``seed`` seeds torch's generator for its RANSACs.

    Raises:
        MethodUnavailable: the pair has no keypoint orientations and scales (``meta["sift"]``).

    Returns:
        ``(N,)`` bool.
    """
    from kornia.feature.adalam import AdalamFilter, get_adalam_default_config

    k0, k1, o0, o1, s0, s1, score, hw0, hw1 = _adalam_inputs(pair)
    n = len(k0)
    if n < 2:
        return np.zeros(n, dtype=bool)
    cfg = get_adalam_default_config()
    cfg["device"] = torch.device("cpu")
    cfg.update(config or {})
    flt = AdalamFilter(cfg)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        idxs = flt.filter_matches(k0, k1, torch.arange(n), score, torch.ones(n, dtype=torch.bool),
                                  tuple(int(v) for v in hw0), tuple(int(v) for v in hw1), o0, o1, s0, s1)
    kept = np.zeros(n, dtype=bool)
    idxs = idxs.reshape(-1, 2).long().numpy()
    kept[idxs[idxs[:, 0] == idxs[:, 1], 0]] = True
    return kept
