"""Rendering a synthetic scene: analytic ray casting against the ground and the buildings' boxes
(:func:`cast_rays`, :func:`raycast_depth`: exact depth), Lambertian shading per face, the surface
colours, and :func:`render_view` (image and depth of one camera)."""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .synthetic_scene import (
    FACE_BOTTOM,
    FACE_MINUS_X,
    FACE_MINUS_Y,
    FACE_PLUS_X,
    FACE_PLUS_Y,
    FACE_ROOF,
    UrbanScene,
    as_array,
    check_camera,
    check_camera_outside,
    check_real,
    check_scene,
    check_seed,
    check_size,
    to_local,
)
from .synthetic_textures import (
    filtered_pulse,
    hash01,
    layer,
    sample_mip,
    smoothstep,
    texture_bank,
)

__all__ = [
    "SKY_COLOR",
    "cast_rays",
    "raycast_depth",
    "lambert_shade",
    "gaussian_blur",
    "render_view",
    "render_unchecked",
    "render_surfaces",
]


SKY_COLOR = np.array([0.72, 0.80, 0.92], dtype=np.float32)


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
    face = np.where(isx, np.where(dx > 0, FACE_MINUS_X, FACE_PLUS_X),
                    np.where(isy, np.where(dy > 0, FACE_MINUS_Y, FACE_PLUS_Y),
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
    scene = check_scene(scene)
    K, R, t = check_camera(K, R, t)
    pts = as_array("points", points, "(N, 2)", 2, 2)
    check_camera_outside(scene, -R.T @ t, "camera")
    out = cast_rays(scene, K, R, t, pts[:, 0], pts[:, 1], grid=False, w=0, h=0)["depth"]
    return np.where(np.isfinite(out), out, np.nan)


def lambert_shade(scene: UrbanScene, n: np.ndarray) -> np.ndarray:
    """Lambertian factor (ambient 0.55) for unit normals ``n`` (..., 3)."""
    return 0.55 + 0.45 * np.clip(n @ scene.sun, 0.0, None)


def _ground_color(scene: UrbanScene, bank: Dict[str, List[np.ndarray]], x: np.ndarray, y: np.ndarray,
                  fp: np.ndarray) -> np.ndarray:
    L = scene.ground_layers
    ts = scene.texel_size
    lf = (0.75 * layer(bank["noise"], x, y, fp, 0.9, *L[0])
          + 0.45 * layer(bank["noise"], x, y, fp, 0.37, *L[1]))
    mf = layer(bank["noise"], x, y, fp, 0.05, *L[2])
    grass = layer(bank["grass"], x, y, fp, ts * 1.3, *L[3])
    gravel = layer(bank["gravel"], x, y, fp, ts, *L[4])
    veg = smoothstep(-0.25, 0.25, lf)[:, None]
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
    band = 1.0 - smoothstep(0.6, 0.6 + np.maximum(fp, 0.05), edge)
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



def _facade_hits(scene: UrbanScene, C: np.ndarray, D: np.ndarray, depth: np.ndarray, bid: np.ndarray, face: np.ndarray):
    """The rays that hit a building's side face (of :func:`cast_rays`' ``depth``, building ids
    ``bid`` and face codes ``face`` for rays ``C + depth * D``): their indices ``s``, building ids
    ``b``, face codes, world points ``P (M, 3)``, the distance along the face from its corner (its
    texture coordinate) and the faces' outward normals ``(M, 3)``."""
    s = np.flatnonzero((bid >= 0) & (face < FACE_BOTTOM))
    b = bid[s].astype(np.int64)
    fc = face[s].astype(np.int64)
    P = C + depth[s, None] * D[s]
    lx, ly = to_local(scene, P[:, 0], P[:, 1], b)
    on_x = fc < FACE_MINUS_Y  # faces normal to local x run along local y
    along = np.where(on_x, ly + scene.half_sizes[b, 1], lx + scene.half_sizes[b, 0])
    cy, sy = np.cos(scene.yaws[b]), np.sin(scene.yaws[b])
    sign = np.where(fc % 2 == 0, -1.0, 1.0)
    normal = np.stack([np.where(on_x, cy, -sy) * sign, np.where(on_x, sy, cy) * sign, np.zeros(len(s))], axis=1)
    return s, b, fc, P, along, normal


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
    scene = check_scene(scene)
    K, R, t = check_camera(K, R, t)
    w, h = check_size(size)
    image_noise = check_real("image_noise", image_noise, 0.0, 1.0)
    seed = check_seed("seed", seed)
    check_camera_outside(scene, -R.T @ t, "camera")
    return render_unchecked(scene, K, R, t, w, h, image_noise, seed)


def render_unchecked(scene: UrbanScene, K: np.ndarray, R: np.ndarray, t: np.ndarray, w: int, h: int,
                     image_noise: float, seed: int) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`render_view` without its checks: image and exact depth of one view."""
    return render_surfaces(scene, K, R, t, w, h, image_noise, seed, _ground_color, _roof_color, _facade_color)


def render_surfaces(scene: UrbanScene, K: np.ndarray, R: np.ndarray, t: np.ndarray, w: int, h: int, image_noise: float, seed: int,
                    ground_color, roof_color, facade_color) -> Tuple[np.ndarray, np.ndarray]:
    """Image ``(h, w, 3)`` and exact depth ``(h, w)`` of one view, each ray's hit coloured by the
    surface's colour function at its pixel footprint (``ground_color(scene, bank, x, y, fp)``,
    ``roof_color(scene, bank, b, lx, ly, fp)``, ``facade_color(scene, bank, b, face, along, z,
    fp)``: the urban scenes' and the hard scenes' textures), Lambert-shaded, blurred by the
    optics (0.5 px) and given sensor noise ``image_noise`` (``seed``)."""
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

    up = np.array([0.0, 0.0, 1.0])
    g = np.flatnonzero(bid == -1)
    if g.size:
        P = C + depth[g, None] * D[g]
        color[g] = ground_color(scene, bank, P[:, 0], P[:, 1], footprint(g, D[g, 2])) * lambert_shade(scene, up)
    r = np.flatnonzero((bid >= 0) & (face == FACE_ROOF))
    if r.size:
        b = bid[r].astype(np.int64)
        P = C + depth[r, None] * D[r]
        lx, ly = to_local(scene, P[:, 0], P[:, 1], b)
        color[r] = roof_color(scene, bank, b, lx, ly, footprint(r, D[r, 2])) * lambert_shade(scene, up)
    s, b, fc, P, along, normal = _facade_hits(scene, C, D, depth, bid, face)
    if s.size:
        fp = footprint(s, np.sum(normal * D[s], axis=1))
        color[s] = facade_color(scene, bank, b, fc, along, P[:, 2], fp) * lambert_shade(scene, normal)[:, None]
    image = gaussian_blur(color.reshape(h, w, 3), 0.5)
    if image_noise > 0:
        rng = np.random.default_rng(seed)
        image = image + rng.normal(0.0, image_noise, image.shape).astype(np.float32)
    image = np.clip(image, 0.0, 1.0).astype(np.float32)
    depth_map = np.where(np.isfinite(depth), depth, np.nan).astype(np.float32).reshape(h, w)
    return image, depth_map
