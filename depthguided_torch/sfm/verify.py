"""Batched geometric verification of image pairs: the filter, then F / E / H and COLMAP's configuration.

:func:`verify_pairs` is a pure function (no file I/O, no pycolmap, no h5py): it takes a list of
:class:`PairInput` (keypoints of the two images in the project's pixel-centre convention, the
putative matches as index pairs, optional depth, optional intrinsics) and returns one
:class:`PairVerification` per pair. It runs as one batch on the device: the pairs are padded to
the largest match count, filtered by :func:`~depthguided_torch.core.filter.depth_guided_filter`
in one call (pairs with depth and pairs without in two calls), and the models of every pair are
taken or fitted in one batched call each. The drivers (:mod:`.drivers`) and the Ray actors of
a scaled-out run call it on their own batches.

The filter runs with its defaults (:data:`~depthguided_torch.default_conf`) but five
(:data:`VERIFY_FILTER_DEFAULTS`; ``filter_conf`` may set them back):

- ``search_noise_bound=True``, so that the fundamental matrix's search stops by the inliers within
  the pair's noise-adaptive gate rather than within its fixed one, which noisy keypoints
  undercount (2 px in the 2D mode: at 1.2 px of noise round 2 planned 655 chunks of hypotheses on
  a 12-image scene, 332 with it). On pycolmap's scenes at 1.2 px verification takes 0.79x the
  time with it, recall 0.9950 against 0.9955 and the same precision; at 0.3 and 0.7 px the same
  matches (docs/performance.md, session 21). The filter keeps the longer search by default: at
  2-3 px of noise it keeps about one point more recall.
- ``planar_ratio=1.0``: no pair is taken as planar by the filter (its 2D mode otherwise keeps only
  the global homography's inliers where that homography explains 95 % of the epipolar
  candidates; with depth it is off already). A plane-dominated pair's few matches off the plane
  are what fixes its relative pose: keeping only the plane's matches left the pose to the planar
  ambiguity (on the rendered urban scenes in the 2D mode pose AUC@10 89.9 -> 95.2 and recall
  0.9894 -> 0.9932 on seeds 20-39, 90.6 -> 95.6 on seeds 0-19; the hard scenes and pycolmap's
  move by at most 0.4 AUC / 0.0004 F1; SUIRD precision 0.9987 -> 0.9935, recall 0.9887 -> 0.9949;
  session 23, ``benchmarks/bench_verify_scenes.py``). COLMAP too keeps the larger of the
  epipolar and the homography inlier sets of a planar pair; the configuration is still
  ``PLANAR_OR_PANORAMIC`` by COLMAP's rule below.
- ``local_without_depth=False``: a pair without depth is decided by the epipolar gate alone (the
  filter's local check, steps 3-5, runs only where depth guides it). Without depth a
  neighbour-motion veto cannot tell a true match's parallax (a facade above the ground, points
  scattered in depth) from an error, and SfM needs those matches: on pycolmap's scenes the 2D
  check cost 0.7-0.8 points of recall for 0.0001-0.0004 of precision, on the rendered urban
  scenes 0.85 points, on the hard ones 1.9-2 points for 1.1-1.4 points of precision (session 23,
  ``benchmarks/bench_verify_scenes.py``, ``benchmarks/bench_verify.py``). On a purely planar
  pair (no matches off the plane) F is not determined, and the gate keeps the few false matches
  near the fitted F's lines, as COLMAP's F does (7 of 125 false matches in the planar pair of
  ``tests/test_sfm_verify.py``).
- ``plane_support=0.1``: the global homography's inliers join the epipolar gate's candidates only
  where it explains at least a tenth of the fundamental matrix's inliers. In a scene without a
  dominant plane the homography is a minimal sample's, and its four sample matches (false ones
  too) have no transfer error: on pycolmap's scenes of about 100 matches a pair they were most of
  the false matches kept (62 of 101 on one scene), and precision fell below COLMAP's; with the
  rule 0.9914 / 0.9925 / 0.9914 against 0.9781 / 0.9845 / 0.9764 (COLMAP 0.984-0.989), recall
  -0.06 to 0 points, the 600-point scenes +0.0006, the rendered urban and hard sets unchanged
  (a half instead of a tenth cost one hard pair six true matches and its pose: a facade plane
  explaining 45 % of F's inliers rescues matches F's gate misses there).
- ``radius_tolerance=0.2`` (the filter's 0.05): with depth, a candidate's local tolerance is at
  least a fifth of its neighbourhood's radius. Where matches are sparse (pycolmap's scenes of
  about 100 matches a pair) the neighbours are far apart and a first-order local model errs by
  a share of their distance: with exact depth the check vetoed 1-2 % of the true matches
  (recall 0.9812 / 0.9903 against COLMAP's 1.0000), with 0.2 0.9984 / 0.9985 at precision
  0.9991 / 0.9985 (COLMAP 0.985-0.988); 600-point scenes 0.9970 -> 0.9999, at 1.5 px of noise
  0.9879 -> 0.9940 (COLMAP 0.9920); the rendered urban and hard sets within 0.0008 F1 and 0.2
  AUC; the dense Motorcycle pair (exact depth) F1 0.9742 -> 0.9718 (precision 0.953 -> 0.947).

How the two-view geometry is decided, mirroring COLMAP's estimator
(``EstimateUncalibratedTwoViewGeometry`` / ``EstimateCalibratedTwoViewGeometry`` in
``colmap/estimators/two_view_geometry.cc``) on the filter's kept matches:

1. fewer than ``min_num_inliers`` kept matches (or neither F nor H can be fitted): ``DEGENERATE``,
   no inlier matches, no models;
2. F and H: with ``strategy="epipolar_local"`` the filter's global models
   (:attr:`~depthguided_torch.core.filter.FilterResult.fundamental` and ``.homography``: it
   fitted them on the pair's matches and kept only matches they explain), F after one
   least-squares step on its inliers among the kept matches; with ``"paper"`` F is fitted
   robustly on the kept matches (:func:`~depthguided_torch.core.epipolar.fit_fundamentals`) and H
   likewise (:func:`~depthguided_torch.core.robust.fit_homographies`, RANSAC). ``n_F`` and
   ``n_H`` count the kept matches with Sampson distance <= ``threshold`` / transfer error <
   ``threshold``;
3. with intrinsics for both images (COLMAP's rule: both cameras have a prior focal length), E is
   fitted on F's inliers: a weighted linear 8-point fit in camera coordinates (``K^-1 x``)
   projected onto the essential manifold, refined by Levenberg-Marquardt on the manifold (rotation
   and unit translation) on the Sampson distances in pixels (of the undistorted image where the
   camera distorts: the database driver undistorts the keypoints first, :mod:`.distortion`);
   ``n_E`` counts the kept matches within ``threshold`` of it (Sampson distance of
   ``K1^-T E K0^-1``, in pixels). The pair is
   ``CALIBRATED`` when ``n_E >= min_E_F_inlier_ratio * n_F`` (COLMAP: 0.95) and ``n_E >=
   min_num_inliers``, else ``UNCALIBRATED`` (E is then not reported);
4. calibrated search (``calibrated_search=True``, the default; COLMAP has no such step), on
   calibrated pairs where the kept matches may not be the one rigid motion they should be. E is
   searched among all the pair's matches (:func:`~.essential.search_essentials`: five-point
   RANSAC, batched over those pairs, at the filter's epipolar gate, ``f_threshold``: 1.5 px with
   depth, 2 px without at the default 3 px) and its inliers are read at the pair's
   noise-adaptive gate (:func:`~depthguided_torch.core.noise.noise_adaptive_gate` on its Sampson
   distances: at 1.2 px of keypoint noise the fixed 2 px gate kept 84-89 % of a UAV pair's true
   matches, ``tests/test_sfm_essential.py``). Two cases:

   - *a rival motion*: E explains fewer than ``min_E_F_inlier_ratio`` of F's inliers. On
     repetitive scenes the filter's F, with two degrees of freedom more than E, can take in a
     shifted facade's false matches together with most true ones (the rendered hard scenes:
     precision 0.69 on one such pair, its E explaining 73 of F's 102 inliers). Where the searched
     model explains more of the pair's matches than the kept matches' E explains of the kept
     matches (at the same gate), its inliers become the kept matches. Where a wrong rigid motion
     has more support than the true one among the kept matches (repetition), the search keeps the
     wrong one and the true matches the filter kept with it are lost (docs/sfm.md, docs/results.md:
     on four sets of rendered hard scenes pose AUC@10 up on seven of eight runs in 2D and with
     exact depth, recall down by up to 7 points on the two sets drawn for the check);
   - *a plane* (without depth): the homography explains more than ``max_H_inlier_ratio`` of F's
     inliers. A fundamental matrix fitted where most matches lie on one plane is degenerate (a
     family of models explains the plane), and the search can stop at one that misses the matches
     off the plane; the five-point E is not degenerate there. Where the searched model explains at
     least ``min_E_F_inlier_ratio`` of the kept matches (the same motion) and others besides,
     those join the kept matches (none is dropped). With depth the filter completes F from the
     plane itself (DEGENSAC's plane and parallax, :mod:`~depthguided_torch.core.parallax`).
     Measured (session 32, docs/results.md): the throughput benchmark's 20 stereo pairs as a
     calibrated database, recall 0.9851 -> 0.9985 (COLMAP 0.9996).

   In 2D the model is first sought among the two rigid motions that carry the pair's plane
   (:func:`~.essential.plane_motion_essentials`: the homography decomposed, the kept matches' E
   beside them, the matches off the plane deciding): every plane pair, and every rival pair where
   that motion explains ``min_E_F_inlier_ratio`` of F's inliers, draws no five-point sample. On a
   plane the kept matches' E and the five-point search can take the plane's other motion, which
   leaves the matches off the plane out (session 33: UAV pairs' recall at 1.0 / 1.5 px 0.9871 /
   0.9843 -> 0.9962 / 0.9959, COLMAP 0.9998 / 0.9921, at 1.1-1.3 instead of 1.8-2.4 times its time).

   E becomes the searched model, F ``K1^-T E K0^-1``, and ``n_F = n_E`` the kept matches' count.
   Pairs whose kept matches E explains and that no plane dominates (every pair of pycolmap's
   generated scenes at 0.3-1.2 px, with and without depth) never run it: their results are bit
   for bit those of COLMAP's rules alone;
5. ``PLANAR_OR_PANORAMIC`` when ``n_H / max(n_F, n_E) > max_H_inlier_ratio`` (COLMAP: 0.8), as
   COLMAP does without a relative pose;
6. the inlier matches are the filter's kept matches in every non-degenerate case but those of
   rule 4 (the filter is the verifier; the models describe them).

F, E and H are returned in the pixel-centre convention (``x1^T F x0 = 0``, ``x1 ~ H x0``, with
``x = (col, row, 1)``); :mod:`.colmap_db` converts them to COLMAP's convention when writing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..core.check import describe
from ..core.epipolar_local import epipolar_threshold, gate_noise_sigmas
from ..core.filter import STRATEGIES, default_conf, depth_guided_filter
from .errors import BadMatchesError, SfmInputError
from .essential import (
    fit_essential,
    pixel_fundamental,
    plane_motion_essentials,
    search_essentials,
)

__all__ = ["CONFIGS", "PairInput", "PairVerification", "resolve_device", "verify_pairs"]

#: the filter options :func:`verify_pairs` sets where ``filter_conf`` does not (see the module doc)
VERIFY_FILTER_DEFAULTS = {"search_noise_bound": True, "planar_ratio": 1.0, "local_without_depth": False, "plane_support": 0.1,
                          "radius_tolerance": 0.2}

#: the two-view configurations :func:`verify_pairs` reports (names of ``pycolmap.TwoViewGeometryConfiguration``)
CONFIGS = ("DEGENERATE", "CALIBRATED", "UNCALIBRATED", "PLANAR_OR_PANORAMIC")


@dataclass
class PairInput:
    """One image pair to verify.

    Attributes:
        kpts0, kpts1: ``(N0, 2)`` / ``(N1, 2)`` keypoints of the two images, ``(x, y)`` with
            integer values at pixel centres (COLMAP keypoints minus 0.5; hloc keypoints as stored),
            of an undistorted image: epipolar geometry holds there only (the database driver
            undistorts the keypoints of cameras with lens distortion, :mod:`.distortion`).
        matches: ``(M, 2)`` integer indices ``(i0, i1)`` into ``kpts0`` / ``kpts1``.
        depth0, depth1: optional depth of each image: per keypoint ``(N0,)`` / ``(N1,)`` (NaN
            invalid), or a map ``(H, W)`` covering the image, sampled bilinearly at the keypoints
            (a map that does not cover the matched keypoints, e.g. a model's output at another
            size, is refused: stretch it to the image, as the database drivers do).
            Depth is used for a pair only when both images have it.
        K0, K1: optional ``(3, 3)`` intrinsics in the pixel-centre convention (principal point
            as a pixel-centre coordinate); with both, E is estimated and the pair may be ``CALIBRATED``.
        name: the pair's name in messages.
    """

    kpts0: Any
    kpts1: Any
    matches: Any
    depth0: Any = None
    depth1: Any = None
    K0: Any = None
    K1: Any = None
    name: str = ""


@dataclass
class PairVerification:
    """The verification of one pair.

    Attributes:
        name: the pair's name.
        inlier_mask: ``(M,)`` bool over the input matches (all False when degenerate).
        inlier_matches: ``(K, 2)`` int64, the kept rows of the input matches.
        config: one of :data:`CONFIGS`.
        F, E, H: ``(3, 3)`` float64 in the pixel-centre convention, or None (E only when calibrated).
        num_inliers: ``K``.
        num_matches: ``M``.
        depth_used: whether depth guided the filter on this pair.
        stats: ``n_F``, ``n_H``, ``n_E`` (-1 without intrinsics), the kept count before the degenerate rule.
    """

    name: str
    inlier_mask: np.ndarray
    inlier_matches: np.ndarray
    config: str
    F: np.ndarray | None
    E: np.ndarray | None
    H: np.ndarray | None
    num_inliers: int
    num_matches: int
    depth_used: bool
    stats: dict[str, int] = field(default_factory=dict)


def resolve_device(device) -> torch.device:
    """``None`` -> CUDA when available, else the CPU; otherwise ``torch.device(device)``."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise SfmInputError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SfmInputError(f"device {device!r}: CUDA is not available on this machine")
    return dev


def _as_points(name: str, value, pair: str) -> np.ndarray:
    a = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value)
    if a.ndim != 2 or a.shape[1] < 2 or not np.issubdtype(a.dtype, np.number):
        raise BadMatchesError(f"pair {pair!r}: {name} must be an (N, 2) array of coordinates, got {describe(value)}")
    a = a[:, :2].astype(np.float64)
    if not np.isfinite(a).all():
        raise BadMatchesError(f"pair {pair!r}: {name} holds NaN or infinite coordinates")
    return a


def _as_matches(value, n0: int, n1: int, pair: str) -> np.ndarray:
    a = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value)
    if a.size == 0:
        return np.zeros((0, 2), np.int64)
    if a.ndim != 2 or a.shape[1] != 2 or not np.issubdtype(a.dtype, np.integer):
        raise BadMatchesError(f"pair {pair!r}: matches must be an (M, 2) integer array, got {describe(value)}")
    a = a.astype(np.int64)
    for col, n, which in ((0, n0, "image 0"), (1, n1, "image 1")):
        bad = (a[:, col] < 0) | (a[:, col] >= n)
        if bad.any():
            raise BadMatchesError(f"pair {pair!r}: match index {int(a[bad, col][0])} outside the {n} keypoints of {which}")
    return a


def _match_depth(depth, kpts: np.ndarray, idx: np.ndarray, which: str, pair: str) -> np.ndarray | None:
    """Depth of the matched keypoints ``(M,)`` (NaN invalid) from per-keypoint values or a map."""
    if depth is None:
        return None
    d = depth.detach().cpu() if isinstance(depth, torch.Tensor) else torch.as_tensor(np.asarray(depth, dtype=np.float32))
    d = d.float()
    if d.ndim == 1:
        if d.shape[0] != kpts.shape[0]:
            raise SfmInputError(f"pair {pair!r}: depth of {which} has {d.shape[0]} values for {kpts.shape[0]} keypoints")
        return d.numpy()[idx]
    if d.ndim == 2:
        from ..core.lifting import sample_depth

        H, W = d.shape
        k = kpts[idx]
        if len(k) and ((k < -0.5 - 1e-3).any() or (k[:, 0] > W - 0.5 + 1e-3).any() or (k[:, 1] > H - 0.5 + 1e-3).any()):
            # a map of another size than its image (a model's output size) would leave the
            # keypoints beyond it without depth, silently: the drivers stretch such maps, a caller must
            raise SfmInputError(f"pair {pair!r}: the depth map of {which} ({W}x{H}) does not cover its matched keypoints "
                                f"(x in [{k[:, 0].min():.1f}, {k[:, 0].max():.1f}], y in [{k[:, 1].min():.1f}, {k[:, 1].max():.1f}]): "
                                f"give a map of the image's size, or depth per keypoint")
        values, valid = sample_depth(d[None], torch.from_numpy(k).float()[None])
        return torch.where(valid[0], values[0], torch.full_like(values[0], float("nan"))).numpy()
    raise SfmInputError(f"pair {pair!r}: depth of {which} must be per keypoint (N,) or a map (H, W), got {describe(depth)}")


def _as_intrinsics(value, which: str, pair: str) -> np.ndarray | None:
    if value is None:
        return None
    K = np.asarray(value, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or abs(np.linalg.det(K)) < 1e-12:
        raise SfmInputError(f"pair {pair!r}: {which} must be an invertible (3, 3) intrinsics matrix, got {describe(value)}")
    return K


def _polish_fundamental(F, x0, x1, kept, inliers, thr2: float):
    """One least-squares step on F's inliers: an 8-point fit on their Hartley-normalised
    points (rank 2 enforced); per pair the polished F replaces F where it has more inliers among
    the kept matches (Sampson distance <= threshold) and F had 8 inliers at least. Returns F
    and its inliers."""
    from ..core.epipolar import (
        eight_point_system,
        sampson_distance_sq,
        solve_eight_point,
    )

    w = inliers.to(x0.dtype)
    n = w.sum(-1).clamp_min(1)[:, None]

    def normaliser(x):
        c = (x * w[..., None]).sum(1) / n
        s = (((x - c[:, None]) ** 2).sum(-1).sqrt() * w).sum(-1, keepdim=True) / n
        s = 2 ** 0.5 / s.clamp_min(1e-12)
        T = torch.zeros(x.shape[0], 3, 3, dtype=x.dtype, device=x.device)
        T[:, 0, 0] = T[:, 1, 1] = s[:, 0]
        T[:, :2, 2] = -s * c
        T[:, 2, 2] = 1
        return (x - c[:, None]) * s[:, None], T

    (y0, T0), (y1, T1) = normaliser(x0), normaliser(x1)
    F2 = T1.transpose(-1, -2) @ solve_eight_point(eight_point_system(y0, y1), w).to(x0.dtype) @ T0  # the filter's 8-point solve
    in2 = (sampson_distance_sq(F2, x0, x1) <= thr2) & kept
    better = (in2.sum(-1) > inliers.sum(-1)) & (inliers.sum(-1) >= 8) & torch.isfinite(F2).flatten(1).all(-1)
    return torch.where(better[:, None, None], F2, F), torch.where(better[:, None], in2, inliers)


def verify_pairs(
    pairs: Sequence[PairInput],
    *,
    strategy: str = "epipolar_local",
    method: str = "magsac++",
    threshold: float = 3.0,
    device=None,
    min_num_inliers: int = 15,
    min_E_F_inlier_ratio: float = 0.95,
    max_H_inlier_ratio: float = 0.8,
    seed: int | None = 0,
    filter_conf: dict | None = None,
    calibrated_search: bool = True,
) -> list[PairVerification]:
    """Verify a batch of pairs on ``device`` (see the module doc for the decision rules).

    Args:
        pairs: the pairs (:class:`PairInput`).
        strategy, method, threshold, seed: the filter's options (:data:`~depthguided_torch.default_conf`);
            ``threshold`` is also the inlier threshold of the F / E / H fits, in pixels.
        device: where the filter runs (None: CUDA when available, else the CPU).
        min_num_inliers: fewer kept matches make the pair ``DEGENERATE`` (COLMAP's default 15).
        min_E_F_inlier_ratio, max_H_inlier_ratio: COLMAP's configuration rules (defaults as COLMAP's).
        filter_conf: further filter options (unknown ones are errors); :data:`VERIFY_FILTER_DEFAULTS`
            where it does not set them.
        calibrated_search: with intrinsics, where E explains fewer than ``min_E_F_inlier_ratio``
            of the kept matches F explains, search E among all the pair's matches and keep its
            inliers where it explains more (rule 4 of the module doc); False: COLMAP's rules only.

    Returns:
        one :class:`PairVerification` per pair, in order.

    Raises:
        BadMatchesError: matches outside the keypoints, non-finite keypoints.
        InvalidInputError: bad filter options.
    """
    from ..core.check import check_positive

    conf = {**VERIFY_FILTER_DEFAULTS, **(filter_conf or {})}
    for key in ("strategy", "method", "threshold", "seed"):
        if key in conf:
            raise SfmInputError(f"filter_conf must not hold {key!r}: pass it as the argument {key}=")
    if strategy not in STRATEGIES:
        raise SfmInputError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    check_positive("threshold", threshold)
    check_positive("min_num_inliers", min_num_inliers, integer=True, allow_zero=True)
    for key, v in (("min_E_F_inlier_ratio", min_E_F_inlier_ratio), ("max_H_inlier_ratio", max_H_inlier_ratio)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
            raise SfmInputError(f"{key} must be a number in [0, 1], got {v!r}")
    dev = resolve_device(device)
    conf.update(strategy=strategy, method=method, threshold=float(threshold), seed=seed)

    prepared = []
    for i, p in enumerate(pairs):
        if not isinstance(p, PairInput):
            raise SfmInputError(f"pairs[{i}] must be a PairInput, got {describe(p)}")
        name = p.name or f"pairs[{i}]"
        k0, k1 = _as_points("kpts0", p.kpts0, name), _as_points("kpts1", p.kpts1, name)
        m = _as_matches(p.matches, len(k0), len(k1), name)
        d0 = _match_depth(p.depth0, k0, m[:, 0], "image 0", name)
        d1 = _match_depth(p.depth1, k1, m[:, 1], "image 1", name)
        if d0 is None or d1 is None:
            d0 = d1 = None
        K0, K1 = _as_intrinsics(p.K0, "K0", name), _as_intrinsics(p.K1, "K1", name)
        if K0 is None or K1 is None:
            K0 = K1 = None
        prepared.append({"name": name, "x0": k0[m[:, 0]], "x1": k1[m[:, 1]], "matches": m, "d0": d0, "d1": d1, "K0": K0, "K1": K1})

    results: list[PairVerification | None] = [None] * len(prepared)
    for with_depth in (False, True):
        ids = [i for i, q in enumerate(prepared) if (q["d0"] is not None) == with_depth]
        if ids:
            for i, r in zip(ids, _verify_group([prepared[i] for i in ids], dev, conf, threshold, min_num_inliers, calibrated_search,
                                               min_E_F_inlier_ratio, max_H_inlier_ratio)):
                results[i] = r
    return results  # type: ignore[return-value]


def _pad(rows: list[np.ndarray], width: int, B: int, N: int, fill=0.0) -> np.ndarray:
    out = np.full((B, N) + ((width,) if width else ()), fill, dtype=np.float64)
    for b, r in enumerate(rows):
        out[b, : len(r)] = r
    return out


def _global_models(out, x0, x1, kept, threshold: float, conf):
    """F and H of every pair (float64), whether each exists, and their inliers among the kept
    matches (Sampson distance <= ``threshold``; transfer error < ``threshold``).

    ``"epipolar_local"`` already fitted both on the pair's matches (:attr:`FilterResult.fundamental`,
    :attr:`FilterResult.homography`) and kept only matches they explain: F and H are its models
    (F after one least-squares step on its inliers among the kept matches, see
    :func:`_polish_fundamental`) instead of a second robust fit; ``tests/test_sfm_verify.py``
    checks that a refit on the kept matches agrees. The ``"paper"`` recipe has no global models:
    F and H are fitted robustly on the kept matches. A model needs its minimal number of kept
    matches (8 for F, 4 for H) either way.
    """
    from ..core.epipolar import sampson_distance_sq

    thr2 = float(threshold) ** 2
    n_kept = kept.sum(-1)
    reuse = out.fundamental is not None and out.homography is not None
    if reuse:
        F, H = out.fundamental.to(x0.dtype), out.homography.to(x0.dtype)
        f_ok = torch.isfinite(F).flatten(1).all(-1) & (n_kept >= 8)
        h_ok = torch.isfinite(H).flatten(1).all(-1) & (n_kept >= 4)
        eye = torch.eye(3, dtype=x0.dtype, device=x0.device).expand_as(H)
        F, H = torch.where(f_ok[:, None, None], F, torch.zeros_like(F)), torch.where(h_ok[:, None, None], H, eye)
    else:
        from ..core.epipolar import fit_fundamentals
        from ..core.robust import fit_homographies

        fit_kw = {"confidence": conf.get("confidence", 0.999), "max_iters": conf.get("max_iters", 2000), "seed": conf["seed"]}
        ffit = fit_fundamentals(x0, x1, kept, threshold=float(threshold), **fit_kw)
        hfit = fit_homographies(x0, x1, kept, method="ransac", threshold=float(threshold), **fit_kw)
        F, H, f_ok, h_ok = ffit.F.to(x0.dtype), hfit.H.to(x0.dtype), ffit.success, hfit.success
    f_in = (sampson_distance_sq(F, x0, x1) <= thr2) & kept & f_ok[:, None]
    if reuse:  # the filter fitted F on all matches (or its seeds) at its gate: one step on the kept ones
        F, f_in = _polish_fundamental(F, x0, x1, kept, f_in, thr2)
    return F, H, f_ok, h_ok, f_in, _homography_inliers(H, h_ok, x0, x1, kept, thr2)


def _homography_inliers(H, h_ok, x0, x1, kept, thr2: float):
    """The kept matches with a transfer error below the threshold under ``H`` (where it exists)."""
    h0 = torch.cat([x0, torch.ones_like(x0[..., :1])], -1) @ H.transpose(-1, -2)
    h_err2 = ((h0[..., :2] / h0[..., 2:].clamp_min(1e-300) - x1) ** 2).sum(-1)
    return (h_err2 < thr2) & kept & h_ok[:, None]


@torch.inference_mode()  # nothing is differentiated: less per-op overhead, the same arithmetic
def _verify_group(group, dev, conf, threshold, min_num_inliers, calibrated_search, min_ef, max_h) -> list[PairVerification]:
    B = len(group)
    counts = [len(q["matches"]) for q in group]
    N = max(max(counts), 1)
    dtype = torch.float64
    x0 = torch.from_numpy(_pad([q["x0"] for q in group], 2, B, N)).to(dev, dtype)
    x1 = torch.from_numpy(_pad([q["x1"] for q in group], 2, B, N)).to(dev, dtype)
    mask = torch.arange(N, device=dev)[None] < torch.tensor(counts, device=dev)[:, None]
    depth = {}
    if group[0]["d0"] is not None:
        depth = {f"point_depth{v}": torch.from_numpy(_pad([q[f"d{v}"] for q in group], 0, B, N, np.nan)).to(dev, torch.float32)
                 for v in (0, 1)}
    out = depth_guided_filter(x0.float(), x1.float(), mask=mask, **depth, **conf)
    kept = out.inliers & mask

    thr2 = float(threshold) ** 2
    F, H, f_ok, h_ok, f_in, h_in = _global_models(out, x0, x1, kept, threshold, conf)
    n_f, n_h = f_in.sum(-1), h_in.sum(-1)

    calib = [i for i, q in enumerate(group) if q["K0"] is not None]
    n_e = torch.full((B,), -1, dtype=torch.long, device=dev)
    E = torch.zeros(B, 3, 3, dtype=dtype, device=dev)
    if calib:
        ci = torch.tensor(calib, device=dev)
        K0 = torch.from_numpy(np.stack([group[i]["K0"] for i in calib])).to(dev, dtype)
        K1 = torch.from_numpy(np.stack([group[i]["K1"] for i in calib])).to(dev, dtype)
        Ec, e_in = fit_essential(x0[ci], x1[ci], K0, K1, f_in[ci], thr2)
        n_e[ci] = e_in.sum(-1)
        E[ci] = Ec
        if calibrated_search:
            kept, E, F, f_in, n_e = _calibrated_search(x0, x1, mask, K0, K1, ci, kept, E, F, H, f_ok, f_in, n_e, n_h, min_ef, max_h,
                                                       conf, bool(depth))
            n_f, n_h = f_in.sum(-1), _homography_inliers(H, h_ok, x0, x1, kept, thr2).sum(-1)

    # one host transfer for the whole batch
    kept_h, n_kept = kept.cpu().numpy(), kept.sum(-1).cpu().numpy()
    n_f, n_h, n_e = n_f.cpu().numpy(), n_h.cpu().numpy(), n_e.cpu().numpy()
    f_ok, h_ok = f_ok.cpu().numpy(), h_ok.cpu().numpy()
    F, E, H = F.cpu().numpy(), E.cpu().numpy(), H.cpu().numpy()
    results = []
    for b, q in enumerate(group):
        M = counts[b]
        stats = {"n_kept": int(n_kept[b]), "n_F": int(n_f[b]), "n_H": int(n_h[b]), "n_E": int(n_e[b])}
        degenerate = n_kept[b] < min_num_inliers or n_kept[b] == 0 or not (f_ok[b] or h_ok[b])
        if degenerate:
            results.append(PairVerification(q["name"], np.zeros(M, bool), np.zeros((0, 2), np.int64), "DEGENERATE", None, None, None,
                                            0, M, bool(out.depth_used), stats))
            continue
        calibrated = q["K0"] is not None and f_ok[b] and n_e[b] >= min_ef * n_f[b] and n_e[b] >= min_num_inliers
        config = "CALIBRATED" if calibrated else "UNCALIBRATED"
        best = max(int(n_f[b]) if f_ok[b] else 0, int(n_e[b]) if calibrated else 0)
        if not f_ok[b] or (best > 0 and n_h[b] / best > max_h):
            config = "PLANAR_OR_PANORAMIC"
        inl = kept_h[b, :M].copy()
        results.append(PairVerification(
            q["name"], inl, q["matches"][inl], config,
            F[b] / np.abs(F[b]).max() if f_ok[b] else None,
            E[b] if calibrated else None,
            H[b] / H[b, 2, 2] if h_ok[b] and abs(H[b, 2, 2]) > 1e-12 else (H[b] if h_ok[b] else None),
            int(inl.sum()), M, bool(out.depth_used), stats))
    return results


def _calibrated_search(x0, x1, mask, K0, K1, ci, kept, E, F, H, f_ok, f_in, n_e, n_h, min_ef, max_h, conf, with_depth):
    """Rule 4 of the module doc on the calibrated pairs ``ci`` (intrinsics ``K0``, ``K1`` of
    those pairs): where E explains fewer than ``min_ef`` of F's inliers among the kept matches (a
    rival motion's), and in 2D where the homography ``H`` explains more than ``max_h`` of F's
    inliers (a plane, on which F is degenerate), a model is sought among all the pair's matches:
    :func:`_sought_essentials`. Its inliers are read at the pair's noise-adaptive gate
    (:func:`~depthguided_torch.core.noise.noise_adaptive_gate` on their Sampson distances,
    floored at the filter's epipolar gate). Rival pairs: where it explains more matches than the
    kept matches' E explains of the kept matches (at the same gate), its inliers become the kept
    matches. Plane pairs: where it explains at least ``min_ef`` of the kept matches (the same
    motion) and others besides, those join them. Either way E becomes that model, F
    ``K1^-T E K0^-1``, and F's and E's inliers the kept matches. Returns the updated ``kept, E,
    F, f_in, n_e``."""
    from ..core.epipolar import sampson_distance_sq
    from ..core.noise import noise_adaptive_gate

    n_f = f_in.sum(-1)
    rival = f_ok[ci] & (n_e[ci] < min_ef * n_f[ci])
    planar = f_ok[ci] & (n_h[ci] > max_h * n_f[ci]) & ~rival & (not with_depth)  # with depth the filter completes F from the plane
    local = torch.nonzero(rival | planar).flatten()  # one host read
    if not local.numel():
        return kept, E, F, f_in, n_e
    at, planar = ci[local], planar[local]
    Ka, Kb = K0[local], K1[local]
    full = {**default_conf, **conf}
    gate = epipolar_threshold(full, with_depth)  # the filter's gate before noise widens it
    sigmas = gate_noise_sigmas(full, with_depth)
    found, ok = _sought_essentials(x0[at], x1[at], mask[at], Ka, Kb, H[at], E[at], f_in[at], planar, gate, sigmas, min_ef,
                                   full, with_depth)
    to_F = lambda E_: pixel_fundamental(E_, Ka, Kb)
    F_found = to_F(found)
    err2 = sampson_distance_sq(F_found, x0[at], x1[at])
    real = mask[at] & ok[:, None]
    noisy_gate, _ = noise_adaptive_gate(err2, real, gate, full["threshold"], sigmas)  # (m, 1) px
    inl = (err2 <= noisy_gate.square()) & real
    kept_at = kept[at]
    own = ((sampson_distance_sq(to_F(E[at]), x0[at], x1[at]) <= noisy_gate.square()) & kept_at).sum(-1)
    wins = ok & (inl.sum(-1) > own)
    extends = ok & ((inl & kept_at).sum(-1) >= min_ef * kept_at.sum(-1)) & (inl & ~kept_at).any(-1)
    wins = torch.where(planar, extends, wins)
    inl = torch.where(planar[:, None], inl | kept_at, inl)
    F_new = F_found / F_found.flatten(1).abs().amax(-1).clamp_min(1e-300)[:, None, None]
    kept, E, F, f_in, n_e = kept.clone(), E.clone(), F.clone(), f_in.clone(), n_e.clone()
    kept[at] = torch.where(wins[:, None], inl, kept_at)
    f_in[at] = torch.where(wins[:, None], inl, f_in[at])
    E[at] = torch.where(wins[:, None, None], found, E[at])
    F[at] = torch.where(wins[:, None, None], F_new.to(F.dtype), F[at])
    n_e[at] = torch.where(wins, inl.sum(-1), n_e[at])
    return kept, E, F, f_in, n_e


def _sought_essentials(x0, x1, mask, K0, K1, H, E, f_in, planar, gate: float, sigmas: float, min_ef: float, full: dict,
                       with_depth: bool):
    """The model rule 4 seeks among all the matches of its pairs ``(m, K, 2)`` (``planar (m,)``:
    the plane pairs, the others rival pairs; ``E``, ``f_in``: the kept matches' E and F's
    inliers): ``(E (m, 3, 3), ok (m,))``.

    In 2D, first the two rigid motions that carry the pair's plane (its homography ``H``,
    :func:`~.essential.plane_motion_essentials`, no sample drawn), the kept matches' E beside
    them, the matches off the plane deciding: the answer of every plane pair, and of a rival pair
    where it explains ``min_ef`` of F's inliers at its noise-adaptive gate. On a plane the kept
    matches' E, like a five-point search, can take the plane's other motion, which leaves the
    matches off the plane (a UAV pair's roofs) out of the gate: the pair then looks like a rival
    motion's. The other rival pairs, and every rival pair with depth, run the five-point search
    (:func:`~.essential.search_essentials`) at the filter's gate; in 2D the plane's motion
    stays where it explains at least as many matches as the search's model."""
    from ..core.epipolar import sampson_distance_sq
    from ..core.noise import noise_adaptive_gate
    from ..core.sampling import resolve_seed

    search = lambda rows: search_essentials(x0[rows], x1[rows], mask[rows], K0[rows], K1[rows], threshold=gate,
                                            seed=resolve_seed(full["seed"]))
    if with_depth:  # every pair a rival one
        found, _, ok = search(slice(None))
        return found, ok
    found, _, ok = plane_motion_essentials(x0, x1, mask, K0, K1, H, E, threshold=gate)
    err2 = sampson_distance_sq(pixel_fundamental(found, K0, K1), x0, x1)
    noisy_gate, _ = noise_adaptive_gate(err2, mask & ok[:, None], gate, full["threshold"], sigmas)  # (m, 1) px
    resolved = planar | (ok & (((err2 <= noisy_gate.square()) & f_in).sum(-1) >= min_ef * f_in.sum(-1)))
    rows = torch.nonzero(~resolved).flatten()  # one host read
    if rows.numel():
        searched, _, s_ok = search(rows)
        support = lambda d2, ok_: ((d2 <= gate * gate) & mask[rows] & ok_[:, None]).sum(-1)
        s_err2 = sampson_distance_sq(pixel_fundamental(searched, K0[rows], K1[rows]), x0[rows], x1[rows])
        take = support(s_err2, s_ok) >= support(err2[rows], ok[rows])
        found[rows] = torch.where(take[:, None, None], searched, found[rows])
        ok[rows] = torch.where(take, s_ok, ok[rows])
    return found, ok
