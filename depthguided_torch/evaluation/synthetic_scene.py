"""The synthetic urban UAV scene and its cameras: :class:`UrbanScene` (a textured ground plane
with box buildings), :func:`make_urban_scene`, pinhole :func:`intrinsics` and UAV poses
(:func:`uav_pose`), :class:`SyntheticPair` (two rendered views with exact depth), and the input
checks the renderers share. Conventions: :mod:`~depthguided_torch.evaluation.synthetic`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from ..core.check import InvalidInputError, describe
from .synthetic_textures import resolve_texture_source

__all__ = [
    "FACE_MINUS_X",
    "FACE_PLUS_X",
    "FACE_MINUS_Y",
    "FACE_PLUS_Y",
    "FACE_BOTTOM",
    "FACE_ROOF",
    "UrbanScene",
    "SyntheticPair",
    "check_seed",
    "check_real",
    "check_size",
    "as_array",
    "check_camera",
    "check_scene",
    "check_pair",
    "check_camera_outside",
    "to_local",
    "make_urban_scene",
    "intrinsics",
    "uav_pose",
]


# face codes of a building hit (building-local axes)
FACE_MINUS_X, FACE_PLUS_X, FACE_MINUS_Y, FACE_PLUS_Y, FACE_BOTTOM, FACE_ROOF = range(6)


@dataclass(frozen=True, eq=False)
class UrbanScene:
    """A ground plane with box buildings and their surface materials.

    Shapes (``B`` buildings)::

        centers       (B, 2) float64  footprint centre (x, y) in metres
        half_sizes    (B, 2) float64  half extents along the building's local x and y axes
        heights       (B,)   float64  roof height above the ground (boxes stand on z = 0)
        yaws          (B,)   float64  rotation of the local x axis from world x, radians
        wall_colors   (B, 3) float32  facade RGB tint
        roof_colors   (B, 3) float32  roof RGB tint
        glass_colors  (B, 3) float32  window RGB tint
        window_grid   (B, 2) float64  window column spacing and floor height, metres
        detail_scale  (B, 2) float64  facade / roof texel size relative to ``texel_size``
        tex_offsets   (B, 2) float64  texture offsets (texels) making every surface unique
        ground_colors (2, 3) float32  vegetation and paved tint of the ground
        ground_layers (5, 3) float64  (angle, offset u, offset v) of the ground's layers
        sun           (3,)   float64  unit vector towards the sun

    ``texel_size`` is the size in metres of one texel of the detail textures,
    ``texture_source`` the resolved texture set ("skimage" or "procedural"),
    ``region`` the (xmin, ymin, xmax, ymax) rectangle the buildings were placed in.
    """

    centers: np.ndarray
    half_sizes: np.ndarray
    heights: np.ndarray
    yaws: np.ndarray
    wall_colors: np.ndarray
    roof_colors: np.ndarray
    glass_colors: np.ndarray
    window_grid: np.ndarray
    detail_scale: np.ndarray
    tex_offsets: np.ndarray
    ground_colors: np.ndarray
    ground_layers: np.ndarray
    sun: np.ndarray
    texel_size: float
    texture_source: str
    region: Tuple[float, float, float, float]
    seed: int

    @property
    def num_buildings(self) -> int:
        return int(self.heights.shape[0])

    def building_corners(self) -> np.ndarray:
        """World coordinates of the 8 corners of every building, shape ``(B, 8, 3)``."""
        sx = np.array([-1, 1, 1, -1, -1, 1, 1, -1], dtype=np.float64)
        sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1], dtype=np.float64)
        sz = np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=np.float64)
        lx = sx[None, :] * self.half_sizes[:, :1]
        ly = sy[None, :] * self.half_sizes[:, 1:]
        c, s = np.cos(self.yaws)[:, None], np.sin(self.yaws)[:, None]
        x = self.centers[:, :1] + c * lx - s * ly
        y = self.centers[:, 1:] + s * lx + c * ly
        z = sz[None, :] * self.heights[:, None]
        return np.stack([x, y, z], axis=-1)


@dataclass(frozen=True, eq=False)
class SyntheticPair:
    """Two rendered views of an :class:`UrbanScene` with exact depth and cameras.

    Shapes (image size ``W x H``)::

        image0, image1  (H, W, 3) float32 RGB in [0, 1]
        depth0, depth1  (H, W)    float32 metric depth along the optical axis, NaN = no hit
        K0, K1          (3, 3)    float64 intrinsics
        R0, R1          (3, 3)    float64 world-to-camera rotations
        t0, t1          (3,)      float64 world-to-camera translations (x_cam = R x + t)

    ``info`` holds the sampled survey parameters (altitude, oblique, hfov, heading,
    yaw_difference, overlap, baseline, baseline_direction, jitter angles, centres).
    """

    image0: np.ndarray
    image1: np.ndarray
    depth0: np.ndarray
    depth1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    R0: np.ndarray
    t0: np.ndarray
    R1: np.ndarray
    t1: np.ndarray
    seed: int
    scene: UrbanScene
    info: Dict[str, Any] = field(default_factory=dict)

    @property
    def size(self) -> Tuple[int, int]:
        """``(width, height)`` of both images."""
        return int(self.image0.shape[1]), int(self.image0.shape[0])

    def camera(self, view: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(K, R, t)`` of view 0 or 1."""
        if isinstance(view, bool) or view not in (0, 1):
            raise InvalidInputError(f"view must be 0 or 1, got {view!r}")
        if view == 0:
            return self.K0, self.R0, self.t0
        return self.K1, self.R1, self.t1

    def center(self, view: int) -> np.ndarray:
        """Camera centre of view 0 or 1 in world coordinates, shape ``(3,)``."""
        _, R, t = self.camera(view)
        return -R.T @ t


def check_seed(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise InvalidInputError(f"{name} must be a non-negative integer, got {describe(value)}")
    return int(value)


def check_real(name: str, value: Any, lo: float = -math.inf, hi: float = math.inf,
                lo_open: bool = False, hi_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidInputError(f"{name} must be a number, got {describe(value)}")
    v = float(value)
    bad = not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi)
    if bad:
        lb = "(" if lo_open else "["
        hb = ")" if hi_open else "]"
        raise InvalidInputError(f"{name} must be finite and in {lb}{lo}, {hi}{hb}, got {value!r}")
    return v


def check_size(value: Any) -> Tuple[int, int]:
    ok = isinstance(value, (tuple, list)) and len(value) == 2 and all(
        isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 8 for v in value)
    if not ok:
        raise InvalidInputError(f"size must be a (width, height) pair of integers >= 8, got {describe(value)}")
    return int(value[0]), int(value[1])


def _check_range(name: str, value: Any, lo: float, hi: float) -> Tuple[float, float]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise InvalidInputError(f"{name} must be a (min, max) pair, got {describe(value)}")
    a = check_real(f"{name}[0]", value[0], lo, hi)
    b = check_real(f"{name}[1]", value[1], lo, hi)
    if a > b:
        raise InvalidInputError(f"{name} must satisfy min <= max, got {tuple(value)!r}")
    return a, b


def as_array(name: str, value: Any, expected: str, ndim: int, last: Optional[int] = None,
              allow_nan: bool = False, allow_sequence: bool = False) -> np.ndarray:
    """numpy / torch input (or a list / tuple where ``allow_sequence``) -> float64 numpy,
    checking rank, last dimension and finiteness."""
    if isinstance(value, torch.Tensor):
        arr = value.detach().cpu().numpy()
    elif isinstance(value, np.ndarray):
        arr = value
    elif allow_sequence and isinstance(value, (list, tuple)):
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidInputError(f"{name} must be numeric of shape {expected}, got {describe(value)}") from None
    else:
        raise InvalidInputError(f"{name} must be a numpy array or torch tensor of shape {expected}, got {describe(value)}")
    if arr.dtype == np.bool_ or arr.dtype.kind not in "iuf":
        raise InvalidInputError(f"{name} must be a real-valued array of shape {expected}, got {describe(value)}")
    if arr.ndim != ndim or (last is not None and arr.shape[-1] != last):
        raise InvalidInputError(f"{name} must have shape {expected}, got {describe(value)}")
    arr = arr.astype(np.float64, copy=False)
    finite = np.isfinite(arr)
    if not finite.all():
        if not allow_nan or np.isinf(arr).any():
            what = "NaN or finite" if allow_nan else "finite"
            raise InvalidInputError(f"{name} must be {what}, got {describe(value)} with non-finite values")
    return arr


def check_camera(K: Any, R: Any, t: Any, suffix: str = "") -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    K = as_array(f"K{suffix}", K, "(3, 3)", 2, 3, allow_sequence=True)
    R = as_array(f"R{suffix}", R, "(3, 3)", 2, 3, allow_sequence=True)
    t = as_array(f"t{suffix}", t, "(3,)", 1, 3, allow_sequence=True)
    if K.shape != (3, 3) or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0:
        raise InvalidInputError(f"K{suffix} must be an upper-triangular (3, 3) intrinsic matrix with "
                                f"positive focal lengths and last row [0, 0, 1], got {K.tolist()!r}")
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise InvalidInputError(f"R{suffix} must be a (3, 3) rotation matrix, got {R.tolist()!r}")
    return K, R, t


def check_scene(scene: Any) -> UrbanScene:
    if not isinstance(scene, UrbanScene):
        raise InvalidInputError(f"scene must be an UrbanScene (see make_urban_scene), got {describe(scene)}")
    return scene


def check_pair(pair: Any) -> SyntheticPair:
    if not isinstance(pair, SyntheticPair):
        raise InvalidInputError(f"pair must be a SyntheticPair (see render_pair), got {describe(pair)}")
    return pair


def check_camera_outside(scene: UrbanScene, center: np.ndarray, name: str) -> None:
    if center[2] <= 0:
        raise InvalidInputError(f"{name} must be above the ground (z > 0), got camera centre {center.tolist()!r}")
    if scene.num_buildings:
        lx, ly = to_local(scene, center[0], center[1])
        inside = (np.abs(lx) <= scene.half_sizes[:, 0]) & (np.abs(ly) <= scene.half_sizes[:, 1]) & (center[2] <= scene.heights)
        if inside.any():
            raise InvalidInputError(f"{name} must lie outside every building, got camera centre {center.tolist()!r} "
                                    f"inside building {int(np.flatnonzero(inside)[0])}")


def to_local(scene: UrbanScene, x: Any, y: Any, b: Any = None) -> Tuple[np.ndarray, np.ndarray]:
    """World (x, y) -> building-local coordinates (for building indices ``b`` or all)."""
    if b is None:
        cx, cy, yaw = scene.centers[:, 0], scene.centers[:, 1], scene.yaws
    else:
        cx, cy, yaw = scene.centers[b, 0], scene.centers[b, 1], scene.yaws[b]
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = x - cx, y - cy
    return c * dx + s * dy, -s * dx + c * dy


def _rects_overlap(c: np.ndarray, half: np.ndarray, yaw: float, centers: np.ndarray,
                   halves: np.ndarray, yaws: np.ndarray) -> bool:
    """Separating-axis test of one rotated rectangle against several."""
    if centers.shape[0] == 0:
        return False
    e = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]])  # (2 axes, 2)
    ej1 = np.stack([np.cos(yaws), np.sin(yaws)], axis=1)
    ej2 = np.stack([-np.sin(yaws), np.cos(yaws)], axis=1)
    d = centers - c[None, :]
    separated = np.zeros(centers.shape[0], dtype=bool)
    axes = [np.broadcast_to(e[0], d.shape), np.broadcast_to(e[1], d.shape), ej1, ej2]
    for n in axes:
        pi = half[0] * np.abs(n @ e[0]) + half[1] * np.abs(n @ e[1])
        pj = halves[:, 0] * np.abs(np.sum(n * ej1, axis=1)) + halves[:, 1] * np.abs(np.sum(n * ej2, axis=1))
        separated |= np.abs(np.sum(d * n, axis=1)) > pi + pj
    return not bool(separated.all())


def make_urban_scene(seed: int = 0, *, num_buildings: Optional[int] = None,
                     region: Sequence[float] = (-100.0, -100.0, 100.0, 100.0),
                     height_range: Sequence[float] = (5.0, 80.0),
                     size_range: Sequence[float] = (10.0, 40.0),
                     texel_size: float = 0.1, gap: float = 3.0,
                     texture_source: str = "auto") -> UrbanScene:
    """Random box buildings on a textured ground plane.

    Args:
        seed: non-negative integer; the scene is a deterministic function of all arguments.
        num_buildings: buildings to place (``None``: uniform in 5..40). They are placed at
            random, non-overlapping (``gap`` metres apart), fully inside ``region``; when the
            region is crowded the footprints shrink until all fit.
        region: ``(xmin, ymin, xmax, ymax)`` in metres.
        height_range: ``(min, max)`` roof height in metres (skewed towards low buildings).
        size_range: ``(min, max)`` footprint side length in metres.
        texel_size: metres per texel of the detail textures (ground, roofs, facades).
        gap: minimum distance between buildings, metres.
        texture_source: "auto" (scikit-image's brick/grass/gravel if importable, else
            procedural), "skimage" or "procedural".

    Returns:
        :class:`UrbanScene`.
    """
    seed = check_seed("seed", seed)
    if num_buildings is not None:
        if isinstance(num_buildings, bool) or not isinstance(num_buildings, (int, np.integer)) or not 0 <= num_buildings <= 500:
            raise InvalidInputError(f"num_buildings must be None or an integer in [0, 500], got {describe(num_buildings)}")
    if not isinstance(region, (tuple, list)) or len(region) != 4:
        raise InvalidInputError(f"region must be (xmin, ymin, xmax, ymax), got {describe(region)}")
    reg = tuple(check_real(f"region[{i}]", r) for i, r in enumerate(region))
    if not (reg[2] > reg[0] and reg[3] > reg[1]):
        raise InvalidInputError(f"region must have xmax > xmin and ymax > ymin, got {tuple(region)!r}")
    hmin, hmax = _check_range("height_range", height_range, 0.0, 1e4)
    if hmin <= 0:
        raise InvalidInputError(f"height_range must be positive, got {tuple(height_range)!r}")
    smin, smax = _check_range("size_range", size_range, 0.0, 1e4)
    if smin <= 0:
        raise InvalidInputError(f"size_range must be positive, got {tuple(size_range)!r}")
    texel_size = check_real("texel_size", texel_size, 0.0, 1e3, lo_open=True)
    gap = check_real("gap", gap, 0.0, 1e3)
    source = resolve_texture_source(texture_source)

    rng = np.random.default_rng(seed)
    n_target = int(rng.integers(5, 41)) if num_buildings is None else int(num_buildings)
    centers = np.zeros((0, 2))
    halves = np.zeros((0, 2))
    yaws = np.zeros(0)
    shrink = 1.0
    failures = 0
    base_yaw = rng.uniform(0.0, 0.5 * math.pi)  # street grid orientation
    while centers.shape[0] < n_target:
        half = 0.5 * shrink * rng.uniform(smin, smax, size=2)
        yaw = base_yaw + (rng.normal(0.0, 0.15) if rng.random() < 0.7 else rng.uniform(0, math.pi))
        rad = math.hypot(half[0], half[1])
        lo_x, hi_x = reg[0] + rad, reg[2] - rad
        lo_y, hi_y = reg[1] + rad, reg[3] - rad
        if lo_x > hi_x or lo_y > hi_y:
            shrink *= 0.9
            continue
        c = np.array([rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y)])
        if _rects_overlap(c, half + 0.5 * gap, yaw, centers, halves + 0.5 * gap, yaws):
            failures += 1
            if failures % 40 == 0:
                shrink *= 0.93
            if failures > 4000 + 200 * n_target:
                raise InvalidInputError(f"num_buildings={n_target} buildings {gap} m apart do not fit into "
                                        f"region {reg!r}; got gap={gap!r}, region={tuple(region)!r}")
            continue
        centers = np.vstack([centers, c])
        halves = np.vstack([halves, half])
        yaws = np.append(yaws, yaw)
    b = centers.shape[0]
    heights = hmin + (hmax - hmin) * rng.random(b) ** 1.6

    def tints(base: np.ndarray, spread: float, k: int) -> np.ndarray:
        return np.clip(base[rng.integers(0, len(base), k)] * rng.uniform(1 - spread, 1 + spread, (k, 1))
                       + rng.normal(0, 0.03, (k, 3)), 0.05, 0.95).astype(np.float32)

    walls = np.array([[0.78, 0.72, 0.62], [0.62, 0.36, 0.28], [0.70, 0.70, 0.70], [0.85, 0.82, 0.74],
                      [0.55, 0.50, 0.45]])
    roofs = np.array([[0.45, 0.45, 0.45], [0.60, 0.32, 0.25], [0.70, 0.68, 0.64], [0.35, 0.37, 0.40],
                      [0.55, 0.50, 0.40]])
    glass = np.array([[0.20, 0.28, 0.36], [0.30, 0.35, 0.40], [0.15, 0.20, 0.22]])
    sun_el = math.radians(rng.uniform(35.0, 65.0))
    sun_az = rng.uniform(0.0, 2.0 * math.pi)
    sun = np.array([math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)])
    return UrbanScene(
        centers=centers, half_sizes=halves, heights=heights, yaws=yaws,
        wall_colors=tints(walls, 0.15, b), roof_colors=tints(roofs, 0.2, b), glass_colors=tints(glass, 0.2, b),
        window_grid=np.stack([rng.uniform(2.5, 4.0, b), rng.uniform(3.0, 4.0, b)], axis=1),
        detail_scale=np.stack([rng.uniform(0.6, 1.2, b), rng.uniform(0.7, 1.4, b)], axis=1),
        tex_offsets=rng.uniform(0.0, 4096.0, (b, 2)),
        ground_colors=np.array([[0.30, 0.40, 0.20], [0.55, 0.53, 0.50]], dtype=np.float32)
        * rng.uniform(0.85, 1.15, (2, 1)).astype(np.float32),
        ground_layers=np.stack([rng.uniform(0, 2 * math.pi, 5), rng.uniform(0, 4096, 5), rng.uniform(0, 4096, 5)], axis=1),
        sun=sun, texel_size=texel_size, texture_source=source, region=reg, seed=seed,
    )


def intrinsics(size: Sequence[int] = (800, 600), hfov: float = 65.0) -> np.ndarray:
    """Pinhole intrinsics with square pixels, principal point at the image centre.

    Args:
        size: ``(width, height)``.
        hfov: horizontal field of view in degrees, in (1, 170).

    Returns:
        ``(3, 3)`` float64 ``K`` with ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2`` (integer
        coordinates are pixel centres) and ``f = (W / 2) / tan(hfov / 2)``.
    """
    w, h = check_size(size)
    hfov = check_real("hfov", hfov, 1.0, 170.0)
    f = 0.5 * w / math.tan(math.radians(hfov) / 2.0)
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def _rot_axis(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == 0:
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == 1:
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def uav_pose(position: Any, *, heading: float = 0.0, oblique: float = 0.0, roll: float = 0.0,
             pitch: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """World-to-camera pose of a UAV camera.

    Args:
        position: ``(3,)`` camera centre in world coordinates (metres; array or sequence).
        heading: direction, in degrees counter-clockwise from world +x, that the top of a
            nadir image points to and that an oblique camera tilts towards.
        oblique: tilt of the optical axis away from nadir, degrees in [0, 89].
        roll: rotation about the optical axis, degrees (jitter).
        pitch: rotation about the camera x axis, degrees (jitter).

    Returns:
        ``(R (3, 3), t (3,))`` with ``x_cam = R @ x_world + t``.
    """
    pos = as_array("position", position, "(3,)", 1, 3, allow_sequence=True)
    heading = check_real("heading", heading)
    oblique = check_real("oblique", oblique, 0.0, 89.0)
    roll = check_real("roll", roll, -90.0, 90.0)
    pitch = check_real("pitch", pitch, -90.0, 90.0)
    psi, th = math.radians(heading), math.radians(oblique)
    h = np.array([math.cos(psi), math.sin(psi), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    z = -math.cos(th) * up + math.sin(th) * h
    y = -math.cos(th) * h - math.sin(th) * up
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=0)  # rows: camera axes in world coordinates
    R = _rot_axis(2, math.radians(roll)) @ _rot_axis(0, math.radians(pitch)) @ R
    return R, -R @ pos
