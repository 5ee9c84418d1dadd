"""``pairs:FILE.json``: a generic MegaDepth-like list of pairs with images, depth maps, intrinsics
and relative pose; matches from a file or SIFT, labels from reprojection with depth or the Sampson
distance (:func:`load_pairs`, :func:`label_by_pose`)."""

from __future__ import annotations

import json
import os
from typing import Iterator, List, Optional

import numpy as np

from ..core.check import InvalidInputError
from .labelled_pair import LabelledPair, PairItem
from .pair_files import read_pair_depth, read_pair_image
from .sift import sift_matches

__all__ = [
    "label_by_pose",
    "load_pairs",
    "pairs_items",
    "sampson_distance",
]


def _matrix(entry: dict, key: str, shapes, where: str) -> np.ndarray:
    a = np.asarray(entry[key], dtype=np.float64)
    if a.shape not in shapes or not np.isfinite(a).all():
        raise InvalidInputError(f"{where}: {key!r} must be a finite matrix of shape {' or '.join(map(str, shapes))}, got {a.shape}")
    return a


def _relative_pose(entry: dict, where: str):
    """``(R, t)`` with ``x_cam1 = R @ x_cam0 + t`` from ``T_0to1`` or ``pose0`` / ``pose1``."""
    if "T_0to1" in entry:
        T = _matrix(entry, "T_0to1", [(4, 4), (3, 4)], where)
    elif "pose0" in entry and "pose1" in entry:
        P0 = _matrix(entry, "pose0", [(4, 4)], where)
        P1 = _matrix(entry, "pose1", [(4, 4)], where)
        T = P1 @ np.linalg.inv(P0)
    else:
        raise InvalidInputError(f"{where}: give the relative pose as 'T_0to1' (4x4 or 3x4) or as 'pose0' and 'pose1' (4x4 world-to-camera)")
    return T[:3, :3], T[:3, 3]


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def sampson_distance(kpts0: np.ndarray, kpts1: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Sampson distance in pixels, ``sqrt((x1' F x0)^2 / (|F x0|_12^2 + |F' x1|_12^2))``, ``(N,)``."""
    x0 = np.c_[kpts0, np.ones(len(kpts0))]
    x1 = np.c_[kpts1, np.ones(len(kpts1))]
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.sum(x1 * Fx0, axis=1) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def _depth_at(depth: Optional[np.ndarray], pts: np.ndarray, edge_tolerance: float = 0.02) -> np.ndarray:
    """Depth at sub-pixel points ``(N, 2)``: bilinear where the 4 neighbouring pixels are valid and
    agree within ``edge_tolerance`` (relative), else the nearest pixel (so a point at a depth edge
    takes one surface's depth, never a blend); NaN off the map or on an invalid pixel."""
    out = np.full(len(pts), np.nan)
    if depth is None or not len(pts):
        return out
    d = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float64)
    H, W = d.shape
    x, y = pts[:, 0], pts[:, 1]
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(x) & np.isfinite(y) & (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5)
    x, y = np.clip(x[inside], 0, W - 1), np.clip(y[inside], 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(W - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(H - 2, 0))
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = x - x0, y - y0
    q = np.stack([d[y0, x0], d[y0, x1], d[y1, x0], d[y1, x1]], axis=1)
    with np.errstate(invalid="ignore"):
        agree = np.isfinite(q).all(1) & (q.max(1) <= q.min(1) * (1.0 + edge_tolerance))
    bil = q[:, 0] * (1 - fx) * (1 - fy) + q[:, 1] * fx * (1 - fy) + q[:, 2] * (1 - fx) * fy + q[:, 3] * fx * fy
    near = d[np.clip(np.floor(y + 0.5).astype(np.int64), 0, H - 1), np.clip(np.floor(x + 0.5).astype(np.int64), 0, W - 1)]
    out[inside] = np.where(agree, bil, near)
    return out


def _reproject(pts, z, Ka, Kb, R, t):
    """Points of image a with depth ``z`` into image b (``x_b = R x_a + t``): uv ``(N, 2)`` and depth in b."""
    rays = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(Ka).T
    X = (rays * z[:, None]) @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        p = X @ Kb.T
        return p[:, :2] / p[:, 2:3], X[:, 2]


def _depth_check(src, dst, d_src, d_dst, Ka, Kb, R, t, threshold, tol):
    """True matches among those with valid depth at ``src``: in front, within ``threshold`` px, and
    consistent with ``d_dst`` at the projection where that map is valid."""
    z = _depth_at(d_src, src)
    has = np.isfinite(z)
    uv, zb = _reproject(src, np.where(has, z, 1.0), Ka, Kb, R, t)
    seen = _depth_at(d_dst, np.where(np.isfinite(uv), uv, -1e6))
    with np.errstate(invalid="ignore"):
        close = np.linalg.norm(uv - dst, axis=1) < threshold
        consistent = ~np.isfinite(seen) | (np.abs(seen - zb) <= tol * zb)
        return has, has & (zb > 0) & close & consistent


def label_by_pose(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray,
                  depth0: Optional[np.ndarray] = None, depth1: Optional[np.ndarray] = None, threshold: float = 3.0,
                  depth_tolerance: float = 0.1):
    """Ground truth of matches from depth, intrinsics and relative pose (``x_cam1 = R x_cam0 + t``).

    Per match, the first rule that applies:

    1. depth0 is valid at ``kpts0`` (bilinear, or the nearest pixel at depth edges where the 4
       neighbours disagree by more than 2 %): true iff the back-projected
       point lies in front of camera 1, projects within ``threshold`` px of ``kpts1``, and, where
       depth1 is valid at the projection, agrees with it within ``depth_tolerance`` (relative; an
       occluded point fails);
    2. else depth1 is valid at ``kpts1``: the same test from image 1 to image 0;
    3. else (no depth at either end): true iff the Sampson distance to the epipolar geometry
       ``F = K1^-T [t]x R K0^-1`` is below ``threshold`` px.

    Depth must be metric in the units of ``t`` (as MegaDepth's), along each optical axis.

    Returns:
        truth ``(N,)`` bool and source ``(N,)`` int8: 0 = depth0, 1 = depth1, 2 = Sampson.
    """
    k0, k1 = np.asarray(kpts0, np.float64), np.asarray(kpts1, np.float64)
    Rinv, tinv = R.T, -R.T @ t
    has0, ok0 = _depth_check(k0, k1, depth0, depth1, K0, K1, R, t, threshold, depth_tolerance)
    has1, ok1 = _depth_check(k1, k0, depth1, depth0, K1, K0, Rinv, tinv, threshold, depth_tolerance)
    F = np.linalg.inv(K1).T @ _skew(t) @ R @ np.linalg.inv(K0)
    ok2 = sampson_distance(k0, k1, F) < threshold if len(k0) else np.zeros(0, bool)
    source = np.where(has0, 0, np.where(has1, 1, 2)).astype(np.int8)
    truth = np.where(has0, ok0, np.where(has1, ok1, ok2))
    return truth.astype(bool), source


def _pair_path(base: str, entry: dict, key: str, where: str) -> Optional[str]:
    if entry.get(key) is None:
        return None
    path = os.path.join(base, str(entry[key]))
    if not os.path.isfile(path):
        raise InvalidInputError(f"{where}: {key} file {path!r} does not exist")
    return path


def _read_matches_npz(path: str, where: str):
    try:
        z = np.load(path)
    except Exception as exc:  # corrupt, truncated or not an npz
        raise InvalidInputError(f"{where}: cannot read matches file {path!r}: {exc}") from exc
    if not hasattr(z, "files"):
        raise InvalidInputError(f"{where}: matches file {path!r} must be an .npz with arrays 'kpts0' and 'kpts1'")
    with z:
        if "kpts0" not in z or "kpts1" not in z:
            raise InvalidInputError(f"{where}: matches file {path!r} must hold arrays 'kpts0' and 'kpts1', found {sorted(z.files)}")
        k0, k1 = np.asarray(z["kpts0"], np.float32), np.asarray(z["kpts1"], np.float32)
    if k0.ndim != 2 or k0.shape[1:] != (2,) or k0.shape != k1.shape or not (np.isfinite(k0).all() and np.isfinite(k1).all()):
        raise InvalidInputError(f"{where}: matches file {path!r}: kpts0 and kpts1 must be finite (N, 2) arrays, got {k0.shape} and {k1.shape}")
    return k0, k1


def load_pairs(path: str, *, num_features: int = 4000, ratio: float = 0.8, sift: str = "kornia",
               label_threshold: float = 3.0, depth_tolerance: float = 0.1) -> Iterator[LabelledPair]:
    """Posed image pairs from a JSON file (MegaDepth-like), labelled by reprojection.

    Format (paths relative to the JSON file's folder; optional keys in brackets)::

        {"pairs": [
          {"name": "0015_a_b",                         # [default "pair_<index>"]
           "image0": "images/a.jpg", "image1": "images/b.jpg",   # [needed without "matches"]
           "depth0": "depth/a.h5",   "depth1": "depth/b.h5",     # [any load_depth format]
           "K0": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "K1": [[...]],
           "T_0to1": [[r, r, r, tx], [r, r, r, ty], [r, r, r, tz], [0, 0, 0, 1]],
                   # or "pose0", "pose1": 4x4 world-to-camera (T_0to1 = pose1 @ inv(pose0))
           "matches": "matches/0015_a_b.npz"}           # [npz with kpts0, kpts1 (N, 2)]
        ]}

    A bare list of pair objects is accepted too. Conventions: pixel centres at integer
    coordinates; ``x_cam1 = R x_cam0 + t``; depth along the optical axis in the units of ``t``
    (NaN, 0 or negative = unknown); depth maps of another size than their image are resized
    (nearest) to it. Matches: the ``matches`` file when given, else :func:`sift_matches` on the
    images. Labels: :func:`label_by_pose` (reprojection error < ``label_threshold`` with a
    relative depth-consistency check of ``depth_tolerance``, Sampson distance where depth is
    missing); ``meta["label_source"]`` says which rule labelled each match.

    Raises:
        InvalidInputError: unreadable JSON, a missing key or file, a malformed matrix.
    """
    for _, read in pairs_items(path, num_features=num_features, ratio=ratio, sift=sift,
                                label_threshold=label_threshold, depth_tolerance=depth_tolerance):
        yield read()


def pairs_items(path: str, **kwargs) -> List[PairItem]:
    """The entries of a pairs file as ``(name, read)`` items (:data:`PairItem`); ``kwargs`` as :func:`load_pairs`."""
    if not isinstance(path, str) or not os.path.isfile(path):
        raise InvalidInputError(f"pairs file (pairs:FILE) {path!r} does not exist")
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"pairs file {path!r} is not readable JSON: {exc}") from exc
    entries = doc.get("pairs") if isinstance(doc, dict) else doc
    if not isinstance(entries, list) or not entries:
        raise InvalidInputError(f"pairs file {path!r} must hold a non-empty list 'pairs' of pair objects")
    name = lambda i, e: str(e.get("name", f"pair_{i}")) if isinstance(e, dict) else f"pair_{i}"
    return [(name(i, e), lambda i=i, e=e: _posed_pair(path, i, e, **kwargs)) for i, e in enumerate(entries)]


def _posed_pair(path: str, i: int, entry, *, num_features: int = 4000, ratio: float = 0.8, sift: str = "kornia",
                label_threshold: float = 3.0, depth_tolerance: float = 0.1) -> LabelledPair:
    """Entry ``i`` of the pairs file ``path`` (see :func:`load_pairs`)."""
    base = os.path.dirname(os.path.abspath(path))
    where = f"{path} pair {i}"
    if not isinstance(entry, dict):
        raise InvalidInputError(f"{where} must be an object, got {type(entry).__name__}")
    for key in ("K0", "K1"):
        if key not in entry:
            raise InvalidInputError(f"{where}: missing {key!r} (3x3 intrinsics)")
    K0, K1 = _matrix(entry, "K0", [(3, 3)], where), _matrix(entry, "K1", [(3, 3)], where)
    R, t = _relative_pose(entry, where)
    p_im0, p_im1 = _pair_path(base, entry, "image0", where), _pair_path(base, entry, "image1", where)
    im0 = read_pair_image(p_im0, where) if p_im0 else None
    im1 = read_pair_image(p_im1, where) if p_im1 else None
    d0 = read_pair_depth(_pair_path(base, entry, "depth0", where), im0)
    d1 = read_pair_depth(_pair_path(base, entry, "depth1", where), im1)
    if (d0 is None) != (d1 is None):
        raise InvalidInputError(f"{where}: give both depth0 and depth1 or neither")
    meta = {"K0": K0, "K1": K1, "R": R, "t": t}
    p_m = _pair_path(base, entry, "matches", where)
    if p_m is not None:
        k0, k1 = _read_matches_npz(p_m, where)
    elif im0 is not None and im1 is not None:
        sm = sift_matches(im0, im1, num_features=num_features, ratio=ratio, backend=sift)
        k0, k1 = sm.kpts0, sm.kpts1
        meta["sift"] = sm.meta()
    else:
        raise InvalidInputError(f"{where}: give a 'matches' file or both images ('image0', 'image1') to match")
    truth, source = label_by_pose(k0, k1, K0, K1, R, t, d0, d1, label_threshold, depth_tolerance)
    meta["label_source"] = source
    return LabelledPair(str(entry.get("name", f"pair_{i}")), k0, k1, truth, im0, im1, d0, d1, meta)
