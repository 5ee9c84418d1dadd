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

Main entry points: :func:`render_pair`, :func:`label_matches`, :func:`project_points`,
:func:`keypoint_depth` and :func:`simulate_monocular_depth` (a stand-in for a monocular
depth network). Arrays are numpy; functions that take points also accept torch tensors
and always return numpy arrays.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..core.check import InvalidInputError, check_choice, check_positive, describe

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

_TEXTURE_SOURCES = ("auto", "skimage", "procedural")
_DEPTH_LOOKUPS = ("raycast", "map")
_MONO_OUTPUTS = ("depth", "inverse_depth")

# face codes of a building hit (building-local axes)
_FACE_MINUS_X, _FACE_PLUS_X, FACE_MINUS_Y, _FACE_PLUS_Y, FACE_BOTTOM, FACE_ROOF = range(6)
SKY_COLOR = np.array([0.72, 0.80, 0.92], dtype=np.float32)


# --------------------------------------------------------------------------------------
# data containers
# --------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------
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


def _as_array(name: str, value: Any, expected: str, ndim: int, last: Optional[int] = None,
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


def _check_camera(K: Any, R: Any, t: Any, suffix: str = "") -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    K = _as_array(f"K{suffix}", K, "(3, 3)", 2, 3, allow_sequence=True)
    R = _as_array(f"R{suffix}", R, "(3, 3)", 2, 3, allow_sequence=True)
    t = _as_array(f"t{suffix}", t, "(3,)", 1, 3, allow_sequence=True)
    if K.shape != (3, 3) or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0:
        raise InvalidInputError(f"K{suffix} must be an upper-triangular (3, 3) intrinsic matrix with "
                                f"positive focal lengths and last row [0, 0, 1], got {K.tolist()!r}")
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise InvalidInputError(f"R{suffix} must be a (3, 3) rotation matrix, got {R.tolist()!r}")
    return K, R, t


def _check_scene(scene: Any) -> UrbanScene:
    if not isinstance(scene, UrbanScene):
        raise InvalidInputError(f"scene must be an UrbanScene (see make_urban_scene), got {describe(scene)}")
    return scene


def _check_pair(pair: Any) -> SyntheticPair:
    if not isinstance(pair, SyntheticPair):
        raise InvalidInputError(f"pair must be a SyntheticPair (see render_pair), got {describe(pair)}")
    return pair


def _check_camera_outside(scene: UrbanScene, center: np.ndarray, name: str) -> None:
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


# --------------------------------------------------------------------------------------
# textures
# --------------------------------------------------------------------------------------
def _fft_noise(n: int, beta: float, rng: np.random.Generator) -> np.ndarray:
    """Periodic 1/f^beta noise, zero mean, unit std, shape (n, n)."""
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n)
    fr = np.hypot(f[:, None], f[None, :])
    fr[0, 0] = 1.0
    amp = fr ** (-beta / 1.0)
    amp[0, 0] = 0.0
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * amp))
    return (out - out.mean()) / out.std()


def _normalise(tex: np.ndarray) -> np.ndarray:
    tex = tex.astype(np.float64)
    return ((tex - tex.mean()) / max(tex.std(), 1e-9)).astype(np.float32)


def _mirror_tile(tex: np.ndarray) -> np.ndarray:
    """Seamlessly periodic (2N, 2N) texture from an (N, N) one by mirroring."""
    top = np.concatenate([tex, tex[:, ::-1]], axis=1)
    return np.concatenate([top, top[::-1]], axis=0)


def _procedural_bricks(n: int, rng: np.random.Generator) -> np.ndarray:
    row_h, brick_w, mortar = 16, 48, 3
    yy, xx = np.mgrid[0:n, 0:n]
    row = yy // row_h
    shifted = xx + (row % 2) * (brick_w // 2)
    col = shifted // brick_w
    in_mortar = ((yy % row_h) < mortar) | ((shifted % brick_w) < mortar)
    shade = rng.uniform(-1.0, 1.0, size=(n // row_h + 1, n // brick_w + 2))[row, col]
    out = np.where(in_mortar, 2.0, shade) + 0.35 * _fft_noise(n, 1.0, rng)
    return out


@functools.lru_cache(maxsize=2)
def texture_bank(source: str) -> Dict[str, List[np.ndarray]]:
    """Mip pyramids (level 0 first) of the detail textures and the smooth noise texture.

    All textures are zero-mean, unit-std float32, square and periodic with a power-of-two
    size. ``source`` is "skimage" (brick, grass, gravel photographs that ship with
    scikit-image, mirrored to tile seamlessly) or "procedural" (synthetic equivalents).
    """
    rng = np.random.default_rng(1234)
    bank: Dict[str, np.ndarray] = {}
    if source == "skimage":
        import skimage.data as skd  # lazy: optional dependency

        bank["brick"] = _mirror_tile(_normalise(np.rot90(skd.brick())))  # horizontal courses
        bank["grass"] = _mirror_tile(_normalise(skd.grass()))
        bank["gravel"] = _mirror_tile(_normalise(skd.gravel()))
    else:
        bank["brick"] = _normalise(_procedural_bricks(512, rng))
        bank["grass"] = _normalise(_fft_noise(512, 0.6, rng))
        bank["gravel"] = _normalise(np.abs(_fft_noise(512, 1.1, rng)) ** 0.7)
    bank["noise"] = _normalise(_fft_noise(256, 1.6, np.random.default_rng(99)))
    pyramids: Dict[str, List[np.ndarray]] = {}
    for name, tex in bank.items():
        levels = [np.ascontiguousarray(tex, dtype=np.float32)]
        while levels[-1].shape[0] > 1:
            a = levels[-1]
            levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
        pyramids[name] = levels
    return pyramids


def resolve_texture_source(source: str) -> str:
    check_choice("texture_source", source, _TEXTURE_SOURCES)
    if source == "procedural":
        return source
    try:
        texture_bank("skimage")
        return "skimage"
    except (ImportError, OSError):
        if source == "skimage":
            raise InvalidInputError("texture_source 'skimage' needs scikit-image, which is not installed; "
                                    "got texture_source='skimage'") from None
        return "procedural"


def _bilinear_wrap(level: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup with periodic wrap; ``x, y`` float32 texel coordinates (centres at integers)."""
    n = level.shape[0]
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    mask = n - 1
    ix0 = x0.astype(np.int32) & mask
    iy0 = y0.astype(np.int32) & mask
    ix1 = (ix0 + 1) & mask
    r0 = iy0 * n
    r1 = ((iy0 + 1) & mask) * n
    flat = level.reshape(-1)
    a = flat[r0 + ix0]
    b = flat[r0 + ix1]
    c = flat[r1 + ix0]
    d = flat[r1 + ix1]
    top = a + fx * (b - a)
    bot = c + fx * (d - c)
    return top + fy * (bot - top)


def sample_mip(pyr: List[np.ndarray], u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Trilinear mip-mapped lookup of a periodic texture.

    ``u, v`` (M,) texel coordinates of level 0 (texel centres at integers), ``footprint``
    (M,) the pixel's footprint in level-0 texels. Returns (M,) float32. Magnified pixels
    (footprint <= 1 texel) use level 0 only.
    """
    num = len(pyr)
    u = u.astype(np.float32, copy=False)
    v = v.astype(np.float32, copy=False)
    lod = np.clip(np.log2(np.maximum(footprint.astype(np.float32, copy=False), 1e-6)), 0.0, num - 1.0)
    l0 = np.minimum(np.floor(lod).astype(np.int32), num - 2)
    frac = lod - l0
    group = np.where(lod <= 0.0, -1, l0) + 1  # 0: magnified, k + 1: levels k and k + 1
    counts = np.bincount(group, minlength=num)
    out = np.empty(u.shape, dtype=np.float32)
    for g in np.flatnonzero(counts):
        sel = slice(None) if counts[g] == u.shape[0] else np.flatnonzero(group == g)
        uu, vv = u[sel], v[sel]
        if g == 0:
            out[sel] = _bilinear_wrap(pyr[0], uu, vv)
            continue
        lvl = int(g) - 1
        vals = []
        for k in (lvl, lvl + 1):
            s = np.float32(2 ** k)
            shift = np.float32(0.5 * (2 ** k - 1.0))
            vals.append(_bilinear_wrap(pyr[k], (uu - shift) / s, (vv - shift) / s))
        out[sel] = vals[0] + frac[sel] * (vals[1] - vals[0])
    return out


def _layer(pyr: List[np.ndarray], x: np.ndarray, y: np.ndarray, fp_m: np.ndarray, texel: Any,
           angle: Any = 0.0, off_u: Any = 0.0, off_v: Any = 0.0) -> np.ndarray:
    """Sample ``pyr`` at surface coordinates (metres) rotated by ``angle`` with ``texel`` metres/texel."""
    c, s = np.cos(angle), np.sin(angle)
    u = (c * x - s * y) / texel + off_u
    v = (s * x + c * y) / texel + off_v
    return sample_mip(pyr, u, v, fp_m / texel)


def filtered_pulse(x: np.ndarray, a: float, b: float, w: np.ndarray) -> np.ndarray:
    """Box-filtered periodic pulse (period 1, value 1 on [a, b) of each period) of width ``w``."""
    w = np.maximum(w, 1e-4)

    def integral(s: np.ndarray) -> np.ndarray:
        fl = np.floor(s)
        return fl * (b - a) + np.clip(s - fl, a, b) - a

    return (integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w


def _smoothstep(e0: Any, e1: Any, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def hash01(*ints: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer tuple."""
    h = np.zeros(np.broadcast(*ints).shape, dtype=np.uint64)
    primes = (np.uint64(73856093), np.uint64(19349663), np.uint64(83492791), np.uint64(2654435761))
    with np.errstate(over="ignore"):
        for k, arr in enumerate(ints):
            h ^= np.asarray(arr).astype(np.int64).astype(np.uint64) * primes[k % 4]
            h = (h ^ (h >> np.uint64(13))) * np.uint64(0x5BD1E995)
        h ^= h >> np.uint64(15)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(0x1000000)


# --------------------------------------------------------------------------------------
# scene generation
# --------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------
# cameras
# --------------------------------------------------------------------------------------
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
    pos = _as_array("position", position, "(3,)", 1, 3, allow_sequence=True)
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


# --------------------------------------------------------------------------------------
# ray casting
# --------------------------------------------------------------------------------------
def _box_intersect(scene: UrbanScene, b: int, C: np.ndarray, D: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Entry distance (inf = miss) and entry face of rays ``C + t D`` (D: (..., 3)) with box ``b``."""
    cx, cy = scene.centers[b]
    hx, hy = scene.half_sizes[b]
    h = scene.heights[b]
    c, s = math.cos(scene.yaws[b]), math.sin(scene.yaws[b])
    ox = c * (C[0] - cx) + s * (C[1] - cy)
    oy = -s * (C[0] - cx) + c * (C[1] - cy)
    oz = C[2]
    dx = c * D[..., 0] + s * D[..., 1]
    dy = -s * D[..., 0] + c * D[..., 1]
    dz = D[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iy, iz = 1.0 / dx, 1.0 / dy, 1.0 / dz
        ax, bx = (-hx - ox) * ix, (hx - ox) * ix
        ay, by = (-hy - oy) * iy, (hy - oy) * iy
        az, bz = (0.0 - oz) * iz, (h - oz) * iz
    tminx, tmaxx = np.minimum(ax, bx), np.maximum(ax, bx)
    tminy, tmaxy = np.minimum(ay, by), np.maximum(ay, by)
    tminz, tmaxz = np.minimum(az, bz), np.maximum(az, bz)
    tnear = np.maximum(np.maximum(tminx, tminy), tminz)
    tfar = np.minimum(np.minimum(tmaxx, tmaxy), tmaxz)
    hit = (tnear <= tfar) & (tnear > 0)
    isx = (tminx >= tminy) & (tminx >= tminz)
    isy = ~isx & (tminy >= tminz)
    face = np.where(isx, np.where(dx > 0, _FACE_MINUS_X, _FACE_PLUS_X),
                    np.where(isy, np.where(dy > 0, FACE_MINUS_Y, _FACE_PLUS_Y),
                             np.where(dz < 0, FACE_ROOF, FACE_BOTTOM))).astype(np.int8)
    return np.where(hit, tnear, np.inf), face


def _screen_bbox(corners: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                 w: int, h: int) -> Optional[Tuple[float, float, float, float]]:
    """Pixel bbox (x0, x1, y0, y1) containing the projection of a box; None if behind;
    the whole plane when the box straddles the camera plane."""
    cam = corners @ R.T + t
    z = cam[:, 2]
    if (z <= 1e-9).all():
        return None
    if (z <= 1e-6).any():
        return (-math.inf, math.inf, -math.inf, math.inf)
    p = cam @ K.T
    u = p[:, 0] / z
    v = p[:, 1] / z
    return (u.min() - 1.0, u.max() + 1.0, v.min() - 1.0, v.max() + 1.0)


def cast_rays(scene: UrbanScene, K: np.ndarray, R: np.ndarray, t: np.ndarray, u: np.ndarray, v: np.ndarray,
          grid: bool, w: int, h: int) -> Dict[str, np.ndarray]:
    """Cast rays through pixel coordinates.

    ``grid``: ``u`` (W,), ``v`` (H,) and outputs are (H, W); else ``u, v`` (N,) and outputs (N,).
    Returns dict with ``depth`` (z in camera frame, inf = miss), ``bid`` (-2 miss, -1 ground,
    >= 0 building), ``face``, ``D`` (world ray directions with camera-z component 1) and ``C``.
    """
    M = R.T @ np.linalg.inv(K)  # world direction = M @ [u, v, 1]
    if grid:
        D = u[None, :, None] * M[:, 0] + v[:, None, None] * M[:, 1] + M[:, 2]
    else:
        D = u[:, None] * M[:, 0] + v[:, None] * M[:, 1] + M[:, 2]
    C = -R.T @ t
    shape = D.shape[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -C[2] / D[..., 2]
    ground = (D[..., 2] < 0) & (tg > 0)
    depth = np.where(ground, tg, np.inf)
    bid = np.where(ground, -1, -2).astype(np.int16)
    face = np.full(shape, -1, dtype=np.int8)
    corners = scene.building_corners()
    for b in range(scene.num_buildings):
        bb = _screen_bbox(corners[b], K, R, t, w, h)
        if bb is None:
            continue
        if grid:
            c0 = max(int(math.floor(bb[0])), 0) if math.isfinite(bb[0]) else 0
            c1 = min(int(math.ceil(bb[1])) + 1, w) if math.isfinite(bb[1]) else w
            r0 = max(int(math.floor(bb[2])), 0) if math.isfinite(bb[2]) else 0
            r1 = min(int(math.ceil(bb[3])) + 1, h) if math.isfinite(bb[3]) else h
            if c0 >= c1 or r0 >= r1:
                continue
            sl = (slice(r0, r1), slice(c0, c1))
            tn, fc = _box_intersect(scene, b, C, D[sl])
            better = tn < depth[sl]
            if better.any():
                depth[sl][better] = tn[better]
                bid[sl][better] = b
                face[sl][better] = fc[better]
        else:
            sel = np.flatnonzero((u >= bb[0]) & (u <= bb[1]) & (v >= bb[2]) & (v <= bb[3]))
            if sel.size == 0:
                continue
            tn, fc = _box_intersect(scene, b, C, D[sel])
            better = tn < depth[sel]
            idx = sel[better]
            depth[idx] = tn[better]
            bid[idx] = b
            face[idx] = fc[better]
    return {"depth": depth, "bid": bid, "face": face, "D": D, "C": C}


def raycast_depth(scene: UrbanScene, K: Any, R: Any, t: Any, points: Any) -> np.ndarray:
    """Exact depth of the scene along rays through arbitrary (sub-pixel) image points.

    Args:
        scene: the :class:`UrbanScene`.
        K, R, t: camera ``(3, 3)``, ``(3, 3)``, ``(3,)`` (world-to-camera).
        points: ``(N, 2)`` pixel coordinates ``(x, y)`` (numpy or torch), any values
            (points outside the image are cast too).

    Returns:
        ``(N,)`` float64 depth along the optical axis, NaN where the ray hits nothing.
    """
    scene = _check_scene(scene)
    K, R, t = _check_camera(K, R, t)
    pts = _as_array("points", points, "(N, 2)", 2, 2)
    _check_camera_outside(scene, -R.T @ t, "camera")
    out = cast_rays(scene, K, R, t, pts[:, 0], pts[:, 1], grid=False, w=0, h=0)["depth"]
    return np.where(np.isfinite(out), out, np.nan)


# --------------------------------------------------------------------------------------
# shading
# --------------------------------------------------------------------------------------
def lambert_shade(scene: UrbanScene, n: np.ndarray) -> np.ndarray:
    """Lambertian factor (ambient 0.55) for unit normals ``n`` (..., 3)."""
    return 0.55 + 0.45 * np.clip(n @ scene.sun, 0.0, None)


def _ground_color(scene: UrbanScene, bank: Dict[str, List[np.ndarray]], x: np.ndarray, y: np.ndarray,
                  fp: np.ndarray) -> np.ndarray:
    L = scene.ground_layers
    ts = scene.texel_size
    lf = (0.75 * _layer(bank["noise"], x, y, fp, 0.9, *L[0])
          + 0.45 * _layer(bank["noise"], x, y, fp, 0.37, *L[1]))
    mf = _layer(bank["noise"], x, y, fp, 0.05, *L[2])
    grass = _layer(bank["grass"], x, y, fp, ts * 1.3, *L[3])
    gravel = _layer(bank["gravel"], x, y, fp, ts, *L[4])
    veg = _smoothstep(-0.25, 0.25, lf)[:, None]
    col = (veg * scene.ground_colors[0] * (1.0 + 0.35 * grass)[:, None]
           + (1.0 - veg) * scene.ground_colors[1] * (1.0 + 0.30 * gravel)[:, None])
    return col * (1.0 + 0.22 * np.clip(mf, -2.5, 2.5))[:, None]


def _roof_color(scene: UrbanScene, bank: Dict[str, List[np.ndarray]], b: np.ndarray, lx: np.ndarray,
                ly: np.ndarray, fp: np.ndarray) -> np.ndarray:
    texel = scene.texel_size * scene.detail_scale[b, 1]
    off = scene.tex_offsets[b]
    u = lx / texel + off[:, 0]
    v = ly / texel + off[:, 1]
    detail = sample_mip(bank["gravel"], u, v, fp / texel)
    blot = sample_mip(bank["noise"], lx / 0.08 + off[:, 1], ly / 0.08 + off[:, 0], fp / 0.08)
    edge = np.minimum(scene.half_sizes[b, 0] - np.abs(lx), scene.half_sizes[b, 1] - np.abs(ly))
    band = 1.0 - _smoothstep(0.6, 0.6 + np.maximum(fp, 0.05), edge)
    val = (1.0 + 0.3 * detail) * (1.0 + 0.18 * np.clip(blot, -2.5, 2.5)) * (1.0 + 0.35 * band)
    return scene.roof_colors[b] * val[:, None]


def _facade_color(scene: UrbanScene, bank: Dict[str, List[np.ndarray]], b: np.ndarray, face: np.ndarray,
                  along: np.ndarray, z: np.ndarray, fp: np.ndarray) -> np.ndarray:
    texel = scene.texel_size * scene.detail_scale[b, 0]
    off = scene.tex_offsets[b] + 911.0 * face[:, None]
    detail = sample_mip(bank["brick"], along / texel + off[:, 0], z / texel + off[:, 1], fp / texel)
    sx, sz = scene.window_grid[b, 0], scene.window_grid[b, 1]
    wmask = filtered_pulse(along / sx, 0.22, 0.78, fp / sx) * filtered_pulse(z / sz, 0.30, 0.78, fp / sz)
    wmask = wmask * (z < scene.heights[b] - 1.0) * (z > 1.0)
    cell = hash01(np.floor(along / sx), np.floor(z / sz), b, face)
    keep = np.clip(1.0 - fp / np.minimum(sx, sz), 0.0, 1.0)
    bright = 0.62 + (0.25 + 0.75 * cell - 0.62) * keep
    wall = scene.wall_colors[b] * (1.0 + 0.28 * detail)[:, None]
    glass = scene.glass_colors[b] * (2.0 * bright)[:, None]
    return wall * (1.0 - wmask)[:, None] + glass * wmask[:, None]


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur (edge-replicating) of (H, W) or (H, W, C) arrays, float32 out."""
    img = np.asarray(img, dtype=np.float32)
    if sigma <= 0:
        return img
    radius = max(int(math.ceil(3.0 * sigma)), 1)
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k = (k / k.sum()).astype(np.float32)
    out = img
    for axis in (0, 1):
        pad = [(0, 0)] * img.ndim
        pad[axis] = (radius, radius)
        padded = np.pad(out, pad, mode="edge")
        n = out.shape[axis]
        acc = np.zeros_like(out)
        for i, wgt in enumerate(k):
            index = [slice(None)] * img.ndim
            index[axis] = slice(i, i + n)
            acc += wgt * padded[tuple(index)]
        out = acc
    return out


def render_view(scene: UrbanScene, K: Any, R: Any, t: Any, size: Sequence[int] = (800, 600), *,
                image_noise: float = 0.01, seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Ray-cast one view (one ray through every pixel centre).

    Args:
        scene: the :class:`UrbanScene`.
        K, R, t: camera ``(3, 3)``, ``(3, 3)``, ``(3,)`` (``x_cam = R x_world + t``); the
            camera centre must be above the ground and outside every building.
        size: ``(width, height)``, each >= 8.
        image_noise: std of the additive Gaussian sensor noise (>= 0).
        seed: seed of that noise.

    Returns:
        ``image (H, W, 3)`` float32 in [0, 1] and ``depth (H, W)`` float32 (camera z,
        NaN where the ray hits nothing). A 0.5 px Gaussian lens blur is applied to the
        image (not to the depth).
    """
    scene = _check_scene(scene)
    K, R, t = _check_camera(K, R, t)
    w, h = check_size(size)
    image_noise = check_real("image_noise", image_noise, 0.0, 1.0)
    seed = check_seed("seed", seed)
    _check_camera_outside(scene, -R.T @ t, "camera")
    return _render(scene, K, R, t, w, h, image_noise, seed)


def _render(scene: UrbanScene, K: np.ndarray, R: np.ndarray, t: np.ndarray, w: int, h: int,
            image_noise: float, seed: int) -> Tuple[np.ndarray, np.ndarray]:
    bank = texture_bank(scene.texture_source)
    hit = cast_rays(scene, K, R, t, np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64), True, w, h)
    depth = hit["depth"].reshape(-1)
    bid = hit["bid"].reshape(-1)
    face = hit["face"].reshape(-1)
    D = hit["D"].reshape(-1, 3)
    C = hit["C"]
    f = float(K[0, 0])
    color = np.empty((h * w, 3), dtype=np.float32)
    color[:] = SKY_COLOR
    dnorm = np.linalg.norm(D, axis=1)

    def footprint(idx: np.ndarray, normal_dot: np.ndarray) -> np.ndarray:
        cos_inc = np.abs(normal_dot) / dnorm[idx]
        return depth[idx] / f / np.sqrt(np.maximum(cos_inc, 0.05))

    g = np.flatnonzero(bid == -1)
    if g.size:
        P = C + depth[g, None] * D[g]
        fp = footprint(g, D[g, 2])
        shade = lambert_shade(scene, np.array([0.0, 0.0, 1.0]))
        color[g] = _ground_color(scene, bank, P[:, 0], P[:, 1], fp) * shade
    r = np.flatnonzero((bid >= 0) & (face == FACE_ROOF))
    if r.size:
        b = bid[r].astype(np.int64)
        P = C + depth[r, None] * D[r]
        lx, ly = to_local(scene, P[:, 0], P[:, 1], b)
        fp = footprint(r, D[r, 2])
        color[r] = _roof_color(scene, bank, b, lx, ly, fp) * lambert_shade(scene, np.array([0.0, 0.0, 1.0]))
    s = np.flatnonzero((bid >= 0) & (face < FACE_BOTTOM))
    if s.size:
        b = bid[s].astype(np.int64)
        fc = face[s].astype(np.int64)
        P = C + depth[s, None] * D[s]
        lx, ly = to_local(scene, P[:, 0], P[:, 1], b)
        on_x = fc < FACE_MINUS_Y  # faces normal to local x run along local y
        along = np.where(on_x, ly + scene.half_sizes[b, 1], lx + scene.half_sizes[b, 0])
        yaw = scene.yaws[b]
        cy, sy = np.cos(yaw), np.sin(yaw)
        sign = np.where(fc % 2 == 0, -1.0, 1.0)
        nx = np.where(on_x, cy, -sy) * sign
        ny = np.where(on_x, sy, cy) * sign
        normal = np.stack([nx, ny, np.zeros_like(nx)], axis=1)
        fp = footprint(s, np.sum(normal * D[s], axis=1))
        color[s] = _facade_color(scene, bank, b, fc, along, P[:, 2], fp) * lambert_shade(scene, normal)[:, None]
    image = gaussian_blur(color.reshape(h, w, 3), 0.5)
    if image_noise > 0:
        rng = np.random.default_rng(seed)
        image = image + rng.normal(0.0, image_noise, image.shape).astype(np.float32)
    image = np.clip(image, 0.0, 1.0).astype(np.float32)
    depth_map = np.where(np.isfinite(depth), depth, np.nan).astype(np.float32).reshape(h, w)
    return image, depth_map


# --------------------------------------------------------------------------------------
# pairs
# --------------------------------------------------------------------------------------
def make_pair(scene: UrbanScene, K0: Any, R0: Any, t0: Any, K1: Any, R1: Any, t1: Any,
              size: Sequence[int] = (800, 600), *, seed: int = 0, image_noise: float = 0.01,
              info: Optional[Dict[str, Any]] = None) -> SyntheticPair:
    """Render a :class:`SyntheticPair` of ``scene`` from two given cameras (see :func:`render_view`)."""
    scene = _check_scene(scene)
    K0, R0, t0 = _check_camera(K0, R0, t0, "0")
    K1, R1, t1 = _check_camera(K1, R1, t1, "1")
    w, h = check_size(size)
    seed = check_seed("seed", seed)
    image_noise = check_real("image_noise", image_noise, 0.0, 1.0)
    _check_camera_outside(scene, -R0.T @ t0, "camera 0")
    _check_camera_outside(scene, -R1.T @ t1, "camera 1")
    ss = np.random.SeedSequence(seed).spawn(2)
    im0, d0 = _render(scene, K0, R0, t0, w, h, image_noise, int(ss[0].generate_state(1)[0]))
    im1, d1 = _render(scene, K1, R1, t1, w, h, image_noise, int(ss[1].generate_state(1)[0]))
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
        _check_scene(scene)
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


# --------------------------------------------------------------------------------------
# ground truth
# --------------------------------------------------------------------------------------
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
    pair = _check_pair(pair)
    pts = _as_array("kpts0", kpts0, "(N, 2)", 2, 2)
    z = _as_array("depth0_values", depth0_values, "(N,)", 1, allow_nan=True)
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
    pair = _check_pair(pair)
    pts = _as_array("points", points, "(N, 2)", 2, 2)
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
    pair = _check_pair(pair)
    p0 = _as_array("kpts0", kpts0, "(N, 2)", 2, 2)
    p1 = _as_array("kpts1", kpts1, "(N, 2)", 2, 2)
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


# --------------------------------------------------------------------------------------
# monocular depth simulator
# --------------------------------------------------------------------------------------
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
    d = _as_array("depth", depth, "(H, W)", 2, allow_nan=True)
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
