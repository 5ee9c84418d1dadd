"""Synthetic urban UAV image pairs with exact depth and ground-truth correspondences.

The paper's aerial data are not public, so the evaluation harness renders its own: a
textured ground plane (world ``z = 0``) with box buildings (textured roofs and facades
with windows), seen by two pinhole cameras of a UAV survey (60-200 m altitude, nadir to
45 degrees oblique, a baseline that leaves 60-80 % overlap, a yaw difference of up to 30
degrees, small roll/pitch jitter). Images and depth maps are ray-cast analytically and
vectorised (one ray per pixel centre), so the depth is exact.

Conventions
-----------
* World frame: ``x`` east, ``y`` north, ``z`` up; the ground is the plane ``z = 0``.
* Cameras: OpenCV pinhole, ``x_cam = R @ x_world + t`` (world-to-camera), camera ``x``
  right, ``y`` down, ``z`` forward. Pixel coordinates are ``(x, y)`` with integer values
  at pixel centres: pixel ``(col, row)`` has its centre at ``(x=col, y=row)``; the image
  covers ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
* Depth is the ``z`` coordinate in the camera frame (along the optical axis), in metres,
  ``NaN`` where the ray hits nothing (only rays above the horizon; the ground is infinite).
* Textures are functions of the surface point (world coordinates), so both views see the
  same surface pattern; they are mip-mapped (filtered by the pixel footprint), so distant
  surfaces do not alias. Shading is Lambertian per face orientation (no cast shadows),
  hence view independent. Each image gets its own small sensor noise.

The scene and its cameras are :mod:`.synthetic_scene`, the textures :mod:`.synthetic_textures`,
the ray casting and shading :mod:`.synthetic_render`; this module makes pairs of views, labels
matches and simulates monocular depth, and re-exports the public names of the other three.

Main entry points: :func:`render_pair`, :func:`label_matches`, :func:`project_points`,
:func:`keypoint_depth` and :func:`simulate_monocular_depth` (a stand-in for a monocular
depth network). Arrays are numpy; functions that take points also accept torch tensors
and always return numpy arrays.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from ..core.check import InvalidInputError, check_choice, check_positive, describe
from .synthetic_render import (
    cast_rays,
    gaussian_blur,
    raycast_depth,
    render_unchecked,
    render_view,
)
from .synthetic_scene import (
    SyntheticPair,
    UrbanScene,
    as_array,
    check_camera,
    check_camera_outside,
    check_pair,
    check_real,
    check_scene,
    check_seed,
    check_size,
    intrinsics,
    make_urban_scene,
    uav_pose,
)
from .synthetic_textures import resolve_texture_source

__all__ = [
    "UrbanScene",
    "SyntheticPair",
    "make_urban_scene",
    "intrinsics",
    "uav_pose",
    "render_view",
    "raycast_depth",
    "make_pair",
    "render_pair",
    "project_points",
    "keypoint_depth",
    "label_matches",
    "simulate_monocular_depth",
]

_DEPTH_LOOKUPS = ("raycast", "map")


_MONO_OUTPUTS = ("depth", "inverse_depth")


def make_pair(scene: UrbanScene, K0: Any, R0: Any, t0: Any, K1: Any, R1: Any, t1: Any,
              size: Sequence[int] = (800, 600), *, seed: int = 0, image_noise: float = 0.01,
              info: Optional[Dict[str, Any]] = None) -> SyntheticPair:
    """Render a :class:`SyntheticPair` of ``scene`` from two given cameras (see :func:`render_view`)."""
    scene = check_scene(scene)
    K0, R0, t0 = check_camera(K0, R0, t0, "0")
    K1, R1, t1 = check_camera(K1, R1, t1, "1")
    w, h = check_size(size)
    seed = check_seed("seed", seed)
    image_noise = check_real("image_noise", image_noise, 0.0, 1.0)
    check_camera_outside(scene, -R0.T @ t0, "camera 0")
    check_camera_outside(scene, -R1.T @ t1, "camera 1")
    ss = np.random.SeedSequence(seed).spawn(2)
    im0, d0 = render_unchecked(scene, K0, R0, t0, w, h, image_noise, int(ss[0].generate_state(1)[0]))
    im1, d1 = render_unchecked(scene, K1, R1, t1, w, h, image_noise, int(ss[1].generate_state(1)[0]))
    return SyntheticPair(image0=im0, image1=im1, depth0=d0, depth1=d1, K0=K0, K1=K1, R0=R0, t0=t0,
                         R1=R1, t1=t1, seed=seed, scene=scene, info=dict(info or {}))


def ground_points(K: np.ndarray, R: np.ndarray, t: np.ndarray, w: int, h: int, n: int = 24) -> np.ndarray:
    """Ground-plane (z = 0) points seen through an n x n grid of pixels, (M, 3)."""
    u, v = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
    M = R.T @ np.linalg.inv(K)
    D = u.reshape(-1, 1) * M[:, 0] + v.reshape(-1, 1) * M[:, 1] + M[:, 2]
    C = -R.T @ t
    ok = D[:, 2] < -1e-6
    s = -C[2] / D[ok, 2]
    return C + s[:, None] * D[ok]


def in_image(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray, w: int, h: int) -> np.ndarray:
    cam = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        p = cam @ K.T
        u, v = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    return (cam[:, 2] > 0) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)


def render_pair(seed: int = 0, *, size: Sequence[int] = (800, 600), altitude: Optional[float] = None,
                oblique: Optional[float] = None, yaw_difference: Optional[float] = None,
                overlap: Optional[float] = None, hfov: Optional[float] = None,
                baseline_direction: Optional[float] = None, jitter: float = 2.0,
                num_buildings: Optional[int] = None, scene: Optional[UrbanScene] = None,
                image_noise: float = 0.01, texture_source: str = "auto") -> SyntheticPair:
    """Render a random urban UAV survey pair with exact depth.

    Parameters left ``None`` are drawn from ``seed``:

    Args:
        seed: non-negative integer; the pair is a deterministic function of all arguments.
        size: ``(width, height)`` of both images.
        altitude: flying height above the ground in metres (default uniform 60..200).
        oblique: camera tilt from nadir in degrees, [0, 60] (default uniform 0..45).
        yaw_difference: heading difference of camera 1 w.r.t. camera 0 in degrees,
            [-90, 90] (default uniform -30..30).
        overlap: fraction (0, 1) of each image whose ground-plane point is also inside the
            other image (the smaller of the two fractions; default uniform 0.6..0.8); the
            baseline length is solved for it (bisection on a 24 x 24 pixel grid, ignoring
            buildings). With a large yaw difference the overlap at zero baseline can
            already be lower; the baseline is then 0 (the camera centres still differ for
            oblique views, which rotate about their look-at point).
        hfov: horizontal field of view in degrees (default uniform 55..75).
        baseline_direction: direction of the baseline in degrees relative to camera 0's
            heading (default uniform 0..360).
        jitter: maximum roll and pitch jitter in degrees per camera, [0, 10].
        num_buildings: number of buildings (default uniform 5..40); ignored with ``scene``.
        scene: an :class:`UrbanScene` to use instead of a generated one (cameras must end
            up above the ground and outside every building).
        image_noise: std of each image's sensor noise.
        texture_source: see :func:`make_urban_scene`; ignored with ``scene``.

    Returns:
        :class:`SyntheticPair`. When the scene is generated, buildings are placed in the
        bounding box of the ground region both cameras see, with footprint sides of 8 to
        22 % of the altitude (within 8..60 m) and heights of 5 m up to ``min(80, altitude / 2)`` m,
        and the texel size is half the nadir ground sampling distance.
    """
    seed = check_seed("seed", seed)
    w, h = check_size(size)
    rng = np.random.default_rng(seed)
    draws = {  # always drawn, so that fixing one parameter keeps the others
        "altitude": rng.uniform(60.0, 200.0), "oblique": rng.uniform(0.0, 45.0),
        "yaw_difference": rng.uniform(-30.0, 30.0), "overlap": rng.uniform(0.6, 0.8),
        "hfov": rng.uniform(55.0, 75.0), "baseline_direction": rng.uniform(0.0, 360.0),
        "heading": rng.uniform(0.0, 360.0), "jit": rng.uniform(-1.0, 1.0, 4),
        "scene_seed": int(rng.integers(0, 2 ** 31 - 1)),
    }
    altitude = draws["altitude"] if altitude is None else check_real("altitude", altitude, 0.0, 1e5, lo_open=True)
    oblique = draws["oblique"] if oblique is None else check_real("oblique", oblique, 0.0, 60.0)
    yaw_difference = draws["yaw_difference"] if yaw_difference is None else check_real("yaw_difference", yaw_difference, -90.0, 90.0)
    overlap = draws["overlap"] if overlap is None else check_real("overlap", overlap, 0.0, 1.0, lo_open=True, hi_open=True)
    hfov = draws["hfov"] if hfov is None else check_real("hfov", hfov, 10.0, 120.0)
    baseline_direction = draws["baseline_direction"] if baseline_direction is None else check_real("baseline_direction", baseline_direction)
    jitter = check_real("jitter", jitter, 0.0, 10.0)
    image_noise = check_real("image_noise", image_noise, 0.0, 1.0)
    if scene is not None:
        check_scene(scene)
    else:
        resolve_texture_source(texture_source)
        if num_buildings is not None and (isinstance(num_buildings, bool) or not isinstance(num_buildings, (int, np.integer))
                                          or not 0 <= num_buildings <= 500):
            raise InvalidInputError(f"num_buildings must be None or an integer in [0, 500], got {describe(num_buildings)}")

    K = intrinsics((w, h), hfov)
    heading0 = draws["heading"]
    headings = (heading0, heading0 + yaw_difference)
    jit = draws["jit"] * jitter
    tilt = altitude * math.tan(math.radians(oblique))

    def pose(i: int, look_at: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        psi = math.radians(headings[i])
        pos = np.array([look_at[0] - tilt * math.cos(psi), look_at[1] - tilt * math.sin(psi), altitude])
        return uav_pose(pos, heading=headings[i], oblique=oblique, roll=jit[2 * i], pitch=jit[2 * i + 1])

    g0 = np.zeros(2)
    R0, t0 = pose(0, g0)
    phi = math.radians(heading0 + baseline_direction)
    d = np.array([math.cos(phi), math.sin(phi)])
    grid0 = ground_points(K, R0, t0, w, h)

    def image_overlap(b: float) -> float:
        R1_, t1_ = pose(1, g0 + b * d)
        grid1 = ground_points(K, R1_, t1_, w, h)
        if not len(grid0) or not len(grid1):
            return 0.0
        return min(float(in_image(K, R1_, t1_, grid0, w, h).mean()), float(in_image(K, R0, t0, grid1, w, h).mean()))

    # bisection for the baseline giving the requested overlap (overlap decreases with it)
    lo_b, hi_b = 0.0, 2.0 * altitude * (1.0 + math.tan(math.radians(oblique)))
    while image_overlap(hi_b) > overlap and hi_b < 1e3 * altitude:
        hi_b *= 2.0
    if image_overlap(lo_b) <= overlap:
        hi_b = 0.0
    for _ in range(30):
        mid = 0.5 * (lo_b + hi_b)
        if image_overlap(mid) > overlap:
            lo_b = mid
        else:
            hi_b = mid
    baseline = 0.5 * (lo_b + hi_b)
    R1, t1 = pose(1, g0 + baseline * d)

    if scene is None:
        pts = np.vstack([ground_points(K, R0, t0, w, h), ground_points(K, R1, t1, w, h)])
        both = in_image(K, R0, t0, pts, w, h) & in_image(K, R1, t1, pts, w, h)
        pts = pts[both] if both.sum() >= 4 else pts
        lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        pad = 0.1 * (hi - lo) + 1.0
        gsd = altitude / K[0, 0]
        scene = make_urban_scene(
            draws["scene_seed"], num_buildings=num_buildings,
            region=(float(lo[0] - pad[0]), float(lo[1] - pad[1]), float(hi[0] + pad[0]), float(hi[1] + pad[1])),
            height_range=(5.0, max(5.0, min(80.0, 0.5 * altitude))),
            size_range=(float(np.clip(0.08 * altitude, 8.0, 60.0)), float(np.clip(0.22 * altitude, 10.0, 60.0))),
            texel_size=0.5 * gsd, texture_source=texture_source)
    info = {"altitude": altitude, "oblique": oblique, "yaw_difference": yaw_difference, "overlap": overlap,
            "hfov": hfov, "heading": heading0, "baseline": baseline, "baseline_direction": baseline_direction,
            "roll0": jit[0], "pitch0": jit[1], "roll1": jit[2], "pitch1": jit[3],
            "center0": -R0.T @ t0, "center1": -R1.T @ t1}
    return make_pair(scene, K, R0, t0, K, R1, t1, (w, h), seed=seed, image_noise=image_noise, info=info)


def _project(K0: np.ndarray, R0: np.ndarray, t0: np.ndarray, K1: np.ndarray, R1: np.ndarray, t1: np.ndarray,
             pts: np.ndarray, z: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    ray = np.column_stack([pts, np.ones(len(pts))]) @ np.linalg.inv(K0).T  # camera-0 z = 1
    X = (ray * z[:, None] - t0) @ R0  # R0^T (x_cam - t0)
    cam = X @ R1.T + t1
    with np.errstate(divide="ignore", invalid="ignore"):
        p = cam @ K1.T
        uv = p[:, :2] / p[:, 2:3]
    return uv, cam[:, 2]


def project_points(kpts0: Any, depth0_values: Any, pair: SyntheticPair) -> Tuple[np.ndarray, np.ndarray]:
    """Exact reprojection of image-0 points with their depth into image 1.

    Args:
        kpts0: ``(N, 2)`` pixel coordinates in image 0 (numpy or torch).
        depth0_values: ``(N,)`` depth along camera 0's optical axis, positive or NaN.
        pair: the :class:`SyntheticPair` whose cameras are used.

    Returns:
        ``kpts_in_1 (N, 2)`` float64 pixel coordinates in image 1 and ``z1 (N,)`` float64
        depth in camera 1 (NaN where the depth is NaN; points behind camera 1 have
        ``z1 <= 0`` and meaningless coordinates). Occlusion is not checked (see
        :func:`label_matches`).
    """
    pair = check_pair(pair)
    pts = as_array("kpts0", kpts0, "(N, 2)", 2, 2)
    z = as_array("depth0_values", depth0_values, "(N,)", 1, allow_nan=True)
    if z.shape[0] != pts.shape[0]:
        raise InvalidInputError(f"depth0_values must have shape ({pts.shape[0]},) to match kpts0, got {describe(depth0_values)}")
    if (z[np.isfinite(z)] <= 0).any():
        raise InvalidInputError(f"depth0_values must be positive or NaN, got {describe(depth0_values)} with values <= 0")
    return _project(pair.K0, pair.R0, pair.t0, pair.K1, pair.R1, pair.t1, pts, z)


def _inside(pts: np.ndarray, w: int, h: int) -> np.ndarray:
    return (pts[:, 0] >= -0.5) & (pts[:, 0] <= w - 0.5) & (pts[:, 1] >= -0.5) & (pts[:, 1] <= h - 0.5)


def _sample_depth_map(depth: np.ndarray, pts: np.ndarray, edge_tolerance: float) -> np.ndarray:
    """Edge-aware depth lookup at sub-pixel points (local helper).

    Bilinear interpolation where the 4 neighbouring pixel centres are all valid and agree
    within ``edge_tolerance`` (relative: max / min - 1); elsewhere (depth edges, NaN
    neighbours) the nearest pixel's depth, which may be NaN. Points outside the image give NaN.
    """
    h, w = depth.shape
    out = np.full(len(pts), np.nan)
    ok = _inside(pts, w, h)
    if not ok.any():
        return out
    x = np.clip(pts[ok, 0], 0.0, w - 1.0)
    y = np.clip(pts[ok, 1], 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(h - 2, 0))
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    d = depth.astype(np.float64)
    q = np.stack([d[y0, x0], d[y0, x1], d[y1, x0], d[y1, x1]], axis=1)
    with np.errstate(invalid="ignore"):
        consistent = np.isfinite(q).all(axis=1) & (q.max(axis=1) <= q.min(axis=1) * (1.0 + edge_tolerance))
    bil = (q[:, 0] * (1 - fx) * (1 - fy) + q[:, 1] * fx * (1 - fy) + q[:, 2] * (1 - fx) * fy + q[:, 3] * fx * fy)
    xn = np.clip(np.floor(x + 0.5).astype(np.int64), 0, w - 1)
    yn = np.clip(np.floor(y + 0.5).astype(np.int64), 0, h - 1)
    out[ok] = np.where(consistent, bil, d[yn, xn])
    return out


def keypoint_depth(pair: SyntheticPair, points: Any, *, view: int = 0, method: str = "raycast",
                   edge_tolerance: float = 0.02) -> np.ndarray:
    """Depth of sub-pixel image points of one view.

    Args:
        pair: the :class:`SyntheticPair`.
        points: ``(N, 2)`` pixel coordinates in image ``view``.
        view: 0 or 1.
        method: "raycast" casts the exact ray through each point (no interpolation error,
            one surface even at depth edges); "map" samples the rendered depth map
            (bilinear where the 4 neighbours agree within ``edge_tolerance`` relative,
            else the nearest pixel).
        edge_tolerance: relative tolerance of the "map" method's edge test.

    Returns:
        ``(N,)`` float64 depth; NaN outside the image ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``
        or where nothing is hit.
    """
    pair = check_pair(pair)
    pts = as_array("points", points, "(N, 2)", 2, 2)
    pair.camera(view)  # validates view
    check_choice("method", method, _DEPTH_LOOKUPS)
    edge_tolerance = check_real("edge_tolerance", edge_tolerance, 0.0, 10.0)
    return _keypoint_depth(pair, pts, view, method, edge_tolerance)


def _keypoint_depth(pair: SyntheticPair, pts: np.ndarray, view: int, method: str, tol: float) -> np.ndarray:
    w, h = pair.size
    if method == "map":
        return _sample_depth_map(pair.depth0 if view == 0 else pair.depth1, pts, tol)
    out = np.full(len(pts), np.nan)
    ok = _inside(pts, w, h)
    if ok.any():
        K, R, t = pair.camera(view)
        d = cast_rays(pair.scene, K, R, t, pts[ok, 0], pts[ok, 1], grid=False, w=w, h=h)["depth"]
        out[ok] = np.where(np.isfinite(d), d, np.nan)
    return out


def label_matches(pair: SyntheticPair, kpts0: Any, kpts1: Any, threshold: float = 3.0,
                  depth_tolerance: float = 0.02, *, depth_lookup: str = "raycast") -> np.ndarray:
    """Ground-truth labels of putative matches ``kpts0[i] <-> kpts1[i]``.

    A match is correct when the 3-D point seen at ``kpts0[i]`` (depth from
    ``depth_lookup``, see :func:`keypoint_depth`) projects into image 1 in front of the
    camera, inside the image, is visible there (image 1's depth at the projected point
    agrees with the projected depth within ``depth_tolerance`` relative, i.e. it is not
    occluded) and lands within ``threshold`` pixels of ``kpts1[i]``. Points without depth
    (sky, outside the image) are labelled False.

    Args:
        pair: the :class:`SyntheticPair`.
        kpts0, kpts1: ``(N, 2)`` pixel coordinates in image 0 and image 1.
        threshold: reprojection distance in pixels (> 0).
        depth_tolerance: relative depth agreement for visibility (> 0).
        depth_lookup: "raycast" (exact, default) or "map" (sample the depth maps; at depth
            edges the nearest pixel's depth is used).

    Returns:
        ``(N,)`` bool numpy array.
    """
    pair = check_pair(pair)
    p0 = as_array("kpts0", kpts0, "(N, 2)", 2, 2)
    p1 = as_array("kpts1", kpts1, "(N, 2)", 2, 2)
    if p0.shape != p1.shape:
        raise InvalidInputError(f"kpts1 must have the same shape as kpts0 {p0.shape}, got {describe(kpts1)}")
    threshold = float(check_positive("threshold", threshold))
    depth_tolerance = float(check_positive("depth_tolerance", depth_tolerance))
    check_choice("depth_lookup", depth_lookup, _DEPTH_LOOKUPS)
    w, h = pair.size
    z0 = _keypoint_depth(pair, p0, 0, depth_lookup, depth_tolerance)
    uv, z1 = _project(pair.K0, pair.R0, pair.t0, pair.K1, pair.R1, pair.t1, p0, z0)
    with np.errstate(invalid="ignore"):
        front = np.isfinite(z0) & (z1 > 0)
        cand = front & _inside(np.where(front[:, None], uv, -1e9), w, h)
    labels = np.zeros(len(p0), dtype=bool)
    if cand.any():
        idx = np.flatnonzero(cand)
        z1_seen = _keypoint_depth(pair, uv[idx], 1, depth_lookup, depth_tolerance)
        with np.errstate(invalid="ignore"):
            visible = np.abs(z1_seen - z1[idx]) <= depth_tolerance * z1[idx]
            close = np.linalg.norm(uv[idx] - p1[idx], axis=1) <= threshold
        labels[idx] = visible & close
    return labels


def simulate_monocular_depth(depth: Any, strength: float = 0.5, seed: int = 0, *,
                             output: str = "depth") -> np.ndarray:
    """Degrade exact depth the way monocular depth networks err.

    Works in inverse depth ``w = 1 / depth`` (what affine-invariant networks predict):

    1. blur across depth edges: NaN-aware Gaussian blur with sigma ``0.008 * strength *
       hypot(H, W)`` pixels (8 px at strength 1 for 800 x 600);
    2. low-frequency bias: ``w *= exp(0.3 * strength * F)``, F a smooth unit-std random field;
    3. noise: ``w *= exp(0.05 * strength * n)``, n lightly correlated unit-std noise;
    4. an unknown affine map ``w' = a * w / median(w) + b`` with ``a`` in [0.3, 3] and
       ``b`` in [0, 0.5 a] (so ``w' > 0``).

    The random draws depend on ``seed`` only, so strengths share the same affine map and
    fields. With ``strength = 0`` the result is exactly an increasing function of depth
    (an affine map of inverse depth), so depth ordering is preserved.

    Args:
        depth: ``(H, W)`` positive depth (numpy or torch), NaN where unknown.
        strength: >= 0; 0 = exact up to the affine map, 1 = strong degradation.
        seed: non-negative integer.
        output: "depth" returns ``1 / w'`` (positive, depth-like, arbitrary scale);
            "inverse_depth" returns ``w'`` (disparity-like, larger = closer).

    Returns:
        ``(H, W)`` float32, positive, NaN exactly where the input is NaN.
    """
    d = as_array("depth", depth, "(H, W)", 2, allow_nan=True)
    if (d[np.isfinite(d)] <= 0).any():
        raise InvalidInputError(f"depth must be positive or NaN, got {describe(depth)} with values <= 0")
    strength = float(check_positive("strength", strength, allow_zero=True))
    seed = check_seed("seed", seed)
    check_choice("output", output, _MONO_OUTPUTS)
    hh, ww = d.shape
    valid = np.isfinite(d)
    rng = np.random.default_rng(seed)
    a = math.exp(rng.uniform(math.log(0.3), math.log(3.0)))
    b = rng.uniform(0.0, 0.5) * a
    gh = 3 + int(rng.integers(0, 3))
    gw = max(3, int(round(gh * ww / max(hh, 1))))
    coarse = rng.standard_normal((gh, gw))
    white = rng.standard_normal((hh, ww))
    inv = np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0)
    if strength > 0 and valid.any():
        sigma = 0.008 * strength * math.hypot(hh, ww)
        num = gaussian_blur(inv, sigma).astype(np.float64)
        den = gaussian_blur(valid.astype(np.float64), sigma).astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(valid & (den > 1e-6), num / den, inv)
        field_t = torch.nn.functional.interpolate(torch.from_numpy(coarse)[None, None], size=(hh, ww),
                                                  mode="bicubic", align_corners=True)[0, 0].numpy()
        field_t = (field_t - field_t.mean()) / max(field_t.std(), 1e-9)
        noise = gaussian_blur(white, 0.7).astype(np.float64)
        noise = noise / max(noise.std(), 1e-9)
        inv = inv * np.exp(0.3 * strength * field_t + 0.05 * strength * noise)
    med = float(np.median(inv[valid])) if valid.any() else 1.0
    w_out = a * inv / med + b
    out = w_out if output == "inverse_depth" else 1.0 / w_out
    return np.where(valid, out, np.nan).astype(np.float32)
