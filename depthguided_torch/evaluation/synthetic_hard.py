"""Hard synthetic urban UAV pairs: repetitive texture, oblique and nadir views, wide baselines, occlusion.

The scenes of :mod:`depthguided_torch.evaluation.synthetic` give about 99 % correct SIFT matches:
every facade, roof and patch of ground carries its own texture, so a descriptor's nearest
neighbour is almost always its true correspondent. The paper's hard case, urban blocks whose
windows, facade tiles and road markings repeat, is what this module renders:

* **a street grid of city blocks** (block pitch 45-80 m, streets 10-18 m): asphalt with dashed
  centre lines, lane edge lines and zebra crossings at every intersection; paved sidewalks with
  a slab grid; block courtyards that are paved plazas (tile grid), car parks (stall lines) or
  grass;
* **box buildings of a few designs** (2-4 per scene): every building of a design is a copy of it,
  same footprint, height, framed windows with a mullion cross on the same grid, floor bands,
  facade tiles, brick texture periodic with the window cell, roof (gravel periodic with its
  pattern, a grid of roof-top units or rows of solar panels) and the same weathering texture; only
  a share of the buildings (per mode, see below) carries a texture of its own. So a point on a
  building outside the other view, or hidden there, often finds its twin on a clone, and clones
  move together (their false matches are locally consistent, as repeated structures are);
* **UAV views**: a survey mode per pair, nadir (both views 0-8 degrees from nadir, heading
  difference 20-90 degrees), oblique (20-42 degrees, heading difference 5-30 degrees) or mixed
  (one nadir, one oblique); altitude 80-180 m with a scale change of up to 25 % between the
  views; wide baselines (ground overlap 0.3-0.5 for nadir and mixed pairs, 0.35-0.6 for oblique
  ones, whose true matches are rarer; unique buildings 0-25 %, 0-20 % and 10-35 %); occasional
  towers (up to 60 % of the altitude) hide what stands behind them in oblique views.

Geometry is the same as the base renderer's (boxes on the ground plane ``z = 0``, ray-cast
analytically through every pixel centre, exact depth along the optical axis, world-to-camera
``x_cam = R x + t``), so the pairs are :class:`~depthguided_torch.evaluation.synthetic.SyntheticPair`
objects and :func:`~depthguided_torch.evaluation.synthetic.label_matches` labels their matches
(exact ray-cast depth at ``kpts0``, reprojection with the exact relative pose within the
threshold, and a visibility test against the second view's ray-cast depth, so occluded points
are false). Textures are box-filtered analytic patterns and mip-mapped texture lookups (no
aliasing at any distance).

Main entry point: :func:`render_hard_pair` (seeded, deterministic). Dataset spec of the harness:
``synthetic-hard:N[@SEED]`` (:func:`depthguided_torch.evaluation.datasets.load_synthetic_hard`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..core.check import InvalidInputError, describe
from .synthetic import ground_points, in_image
from .synthetic_render import (
    cast_rays,
    render_surfaces,
)
from .synthetic_scene import (
    SyntheticPair,
    UrbanScene,
    check_real,
    check_seed,
    check_size,
    intrinsics,
    uav_pose,
)
from .synthetic_textures import (
    filtered_pulse,
    hash01,
    resolve_texture_source,
    sample_mip,
)

__all__ = ["MAX_ATTEMPTS", "SURVEY_MODES", "HardUrbanScene", "make_hard_scene", "render_hard_pair"]

#: the survey modes of :func:`render_hard_pair`.
SURVEY_MODES = ("nadir", "oblique", "mixed")
_MODE_PROBS = (0.3, 0.45, 0.25)
#: per survey mode: (overlap range, range of the fraction of buildings with their own texture)
_MODE_RANGES = {"nadir": ((0.3, 0.5), (0.0, 0.25)), "mixed": ((0.3, 0.5), (0.0, 0.2)),
                "oblique": ((0.35, 0.6), (0.1, 0.35))}
_SIDEWALK = 3.0  # metres


@dataclass(frozen=True, eq=False)
class HardUrbanScene(UrbanScene):
    """An :class:`~depthguided_torch.evaluation.synthetic.UrbanScene` of city blocks with shared styles.

    Extra fields (``B`` buildings, ``S`` styles, all the base fields as there)::

        style          (B,)   int64    the style of each building
        style_params   (S, 8) float64  window column spacing, floor height, window width and
                                        height fractions, frame width (m), roof kind (0 gravel,
                                        1 roof-top units, 2 solar rows), roof pattern pitch (m),
                                        facade tile pitch (m)
        style_offsets  (S, 2) float64  texture offsets shared by the buildings of a style
        grid_yaw       float           street grid orientation (radians from world x)
        grid_origin    (2,)   float64  world (x, y) of a block corner (street edge)
        block_pitch    float           block plus street, metres
        street_width   float           metres
        uniqueness     float           amplitude of the buildings' weathering texture
        window_variation float         fraction of windows with their own blind state
        ground_uniqueness float        amplitude of the ground's non-repeating texture
        texture_id     (B,)   int64    the texture of each building: its style for a copy,
                                        ``S + b`` for a building with a texture of its own
    """

    style: np.ndarray = None
    style_params: np.ndarray = None
    style_offsets: np.ndarray = None
    grid_yaw: float = 0.0
    grid_origin: np.ndarray = None
    block_pitch: float = 60.0
    street_width: float = 14.0
    uniqueness: float = 0.3
    window_variation: float = 0.1
    ground_uniqueness: float = 0.1
    texture_id: np.ndarray = None


# --------------------------------------------------------------------------------------
# scene
# --------------------------------------------------------------------------------------
def make_hard_scene(seed: int = 0, *, region: Sequence[float] = (-150.0, -150.0, 150.0, 150.0),
                    max_height: float = 60.0, texel_size: float = 0.1, uniqueness: float | None = None,
                    own_fraction: float | None = None, texture_source: str = "auto") -> HardUrbanScene:
    """City blocks of repetitive buildings covering ``region``.

    Args:
        seed: non-negative integer; the scene is a deterministic function of all arguments.
        region: ``(xmin, ymin, xmax, ymax)`` metres; blocks whose centre lies inside get buildings.
        max_height: tallest tower, metres (ordinary buildings stay below half of it).
        texel_size: metres per texel of the detail textures.
        uniqueness: amplitude of the building texture (None: drawn, 0.1-0.35).
        own_fraction: fraction of the buildings with a texture of their own (None: drawn, 0.1-0.4);
            the others are exact copies of their style's design (0 makes every building of a
            style identical).
        texture_source: as :func:`~depthguided_torch.evaluation.synthetic.make_urban_scene`.

    Returns:
        :class:`HardUrbanScene`.
    """
    seed = check_seed("seed", seed)
    if not isinstance(region, (tuple, list)) or len(region) != 4:
        raise InvalidInputError(f"region must be (xmin, ymin, xmax, ymax), got {describe(region)}")
    reg = tuple(check_real(f"region[{i}]", r) for i, r in enumerate(region))
    if not (reg[2] > reg[0] and reg[3] > reg[1]):
        raise InvalidInputError(f"region must have xmax > xmin and ymax > ymin, got {tuple(region)!r}")
    max_height = check_real("max_height", max_height, 5.0, 1e4)
    texel_size = check_real("texel_size", texel_size, 0.0, 1e3, lo_open=True)
    source = resolve_texture_source(texture_source)
    rng = np.random.default_rng(seed)
    draws = {"uniqueness": rng.uniform(0.1, 0.35), "ground_uniqueness": rng.uniform(0.0, 0.05),
             "variation": rng.uniform(0.0, 0.25), "own": rng.uniform(0.1, 0.4),
             "pitch": rng.uniform(45.0, 80.0), "street": rng.uniform(10.0, 18.0), "yaw": rng.uniform(0.0, 0.5 * math.pi),
             "origin": rng.uniform(0.0, 1.0, 2), "n_styles": int(rng.integers(2, 5)), "lots": rng.integers(1, 4, 2)}
    uniq = draws["uniqueness"] if uniqueness is None else check_real("uniqueness", uniqueness, 0.0, 2.0)
    if own_fraction is not None:
        draws["own"] = check_real("own_fraction", own_fraction, 0.0, 1.0)
    pitch, street, gyaw = draws["pitch"], draws["street"], draws["yaw"]
    origin = draws["origin"] * pitch
    S = draws["n_styles"]
    style_params = np.stack([
        rng.uniform(2.6, 4.2, S),  # window column spacing
        rng.uniform(3.0, 3.8, S),  # floor height
        rng.uniform(0.45, 0.7, S),  # window width fraction
        rng.uniform(0.45, 0.65, S),  # window height fraction
        rng.uniform(0.10, 0.18, S),  # frame width, m
        rng.integers(0, 3, S).astype(np.float64),  # roof kind
        rng.uniform(3.0, 6.0, S),  # roof pattern pitch
        rng.uniform(0.8, 1.6, S),  # facade tile pitch
    ], axis=1)
    walls = np.array([[0.80, 0.74, 0.64], [0.62, 0.38, 0.30], [0.72, 0.72, 0.72], [0.86, 0.83, 0.76], [0.56, 0.52, 0.47]])
    roofs = np.array([[0.46, 0.46, 0.46], [0.62, 0.34, 0.27], [0.70, 0.68, 0.64], [0.36, 0.38, 0.41]])
    glass = np.array([[0.18, 0.26, 0.34], [0.28, 0.33, 0.38], [0.14, 0.19, 0.21]])
    s_wall = walls[rng.integers(0, len(walls), S)] * rng.uniform(0.9, 1.1, (S, 1))
    s_roof = roofs[rng.integers(0, len(roofs), S)] * rng.uniform(0.9, 1.1, (S, 1))
    s_glass = glass[rng.integers(0, len(glass), S)] * rng.uniform(0.9, 1.1, (S, 1))
    style_offsets = rng.uniform(0.0, 4096.0, (S, 2))
    # every style is one building design: lot layout, setbacks and height shared by its clones
    nx, ny = int(draws["lots"][0]), int(draws["lots"][1])
    inner = pitch - street - 2 * _SIDEWALK
    lw, lh = inner / nx, inner / ny
    setbacks = rng.uniform(0.5, 2.5, (S, 2))
    s_half = np.maximum(np.stack([0.5 * lw - setbacks[:, 0], 0.5 * lh - setbacks[:, 1]], axis=1), 3.0)
    towers = rng.random(S) < 0.15
    floors = rng.integers(2, 9, S)
    s_height = np.where(towers, rng.uniform(0.6, 1.0, S) * max_height,
                        np.minimum(floors * style_params[:, 1] + 0.8, 0.5 * max_height))
    s_height = np.maximum(s_height, 2 * style_params[:, 1] + 0.8)

    # blocks whose centre is inside the region (grid coordinates: along / across the grid axes)
    c, s = math.cos(gyaw), math.sin(gyaw)
    o_w = _origin_world(origin, gyaw)
    corners = np.array([[reg[0], reg[1]], [reg[2], reg[1]], [reg[2], reg[3]], [reg[0], reg[3]]])
    g = (corners - o_w) @ np.array([[c, -s], [s, c]])
    lo, hi = np.floor(g.min(0) / pitch).astype(int), np.ceil(g.max(0) / pitch).astype(int)
    centers, styles, own = [], [], []
    for i in range(lo[0], hi[0] + 1):
        for j in range(lo[1], hi[1] + 1):
            bx0, by0 = i * pitch + street + _SIDEWALK, j * pitch + street + _SIDEWALK
            cw = o_w + np.array([c * (bx0 + inner / 2) - s * (by0 + inner / 2), s * (bx0 + inner / 2) + c * (by0 + inner / 2)])
            if not (reg[0] <= cw[0] <= reg[2] and reg[1] <= cw[1] <= reg[3]):
                continue
            if hash01(np.array(i), np.array(j), np.array(seed), np.array(7)) < 0.06:
                continue  # an open block: courtyard only
            for a in range(nx):
                for b in range(ny):
                    pick, empty, mine = int(rng.integers(0, S)), rng.random() < 0.05, rng.random() < draws["own"]
                    if empty:
                        continue
                    gx, gy = bx0 + (a + 0.5) * lw, by0 + (b + 0.5) * lh
                    centers.append(o_w + np.array([c * gx - s * gy, s * gx + c * gy]))
                    styles.append(pick)
                    own.append(mine)
    B = len(centers)
    style = np.array(styles, dtype=np.int64)
    own_a = np.array(own, dtype=bool)
    # clones share their style's texture offsets (identical buildings); "own" buildings get theirs
    offsets = np.where(own_a[:, None], rng.uniform(0.0, 4096.0, (B, 2)), style_offsets[style] + 1234.5)
    sun_el, sun_az = math.radians(rng.uniform(35.0, 65.0)), rng.uniform(0.0, 2.0 * math.pi)
    sun = np.array([math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)])
    return HardUrbanScene(
        centers=np.array(centers, dtype=np.float64).reshape(B, 2), half_sizes=s_half[style].reshape(B, 2),
        heights=s_height[style].astype(np.float64), yaws=np.full(B, gyaw),
        wall_colors=s_wall[style].astype(np.float32), roof_colors=s_roof[style].astype(np.float32),
        glass_colors=s_glass[style].astype(np.float32), window_grid=style_params[style, :2],
        detail_scale=np.ones((B, 2)), tex_offsets=offsets,
        ground_colors=np.array([[0.30, 0.40, 0.20], [0.34, 0.34, 0.35]], dtype=np.float32),
        ground_layers=np.stack([rng.uniform(0, 2 * math.pi, 5), rng.uniform(0, 4096, 5), rng.uniform(0, 4096, 5)], axis=1),
        sun=sun, texel_size=texel_size, texture_source=source, region=reg, seed=seed,
        style=style, style_params=style_params, style_offsets=style_offsets, grid_yaw=gyaw,
        grid_origin=o_w, block_pitch=pitch, street_width=street,
        uniqueness=uniq, window_variation=draws["variation"], ground_uniqueness=draws["ground_uniqueness"],
        texture_id=np.where(own_a, S + np.arange(B), style),
    )


def _origin_world(origin: np.ndarray, yaw: float) -> np.ndarray:
    """World (x, y) of the grid point with grid coordinates ``-origin`` (a block corner near 0)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return -np.array([c * origin[0] - s * origin[1], s * origin[0] + c * origin[1]])


# --------------------------------------------------------------------------------------
# textures (surface coordinates in metres, fp = pixel footprint in metres)
# --------------------------------------------------------------------------------------
def _pulse(x: np.ndarray, a: float, b: float, period, fp: np.ndarray) -> np.ndarray:
    return filtered_pulse(x / period, a, b, fp / period)


def _unique(scene: HardUrbanScene, bank, u: np.ndarray, v: np.ndarray, fp: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Per-surface weathering texture (zero mean): fine gravel plus stains; off (M, 2) texel offsets."""
    ts = scene.texel_size
    fine = sample_mip(bank["gravel"], u / ts + off[:, 0], v / ts + off[:, 1], fp / ts)
    stain = sample_mip(bank["noise"], u / 0.15 + off[:, 1], v / 0.15 + off[:, 0], fp / 0.15)
    return 0.6 * fine + 0.5 * np.clip(stain, -2.5, 2.5)


def _hard_facade(scene: HardUrbanScene, bank, b: np.ndarray, face: np.ndarray, along: np.ndarray, z: np.ndarray,
                 fp: np.ndarray) -> np.ndarray:
    st = scene.style[b]
    P = scene.style_params[st]
    sx, sz, wx, wz, fw, tile = P[:, 0], P[:, 1], P[:, 2], P[:, 3], P[:, 4], P[:, 7]
    off = scene.style_offsets[st]
    ts = scene.texel_size
    # shared facade: brick detail and a tile grid (same on every building of the style)
    brick = sample_mip(bank["brick"], np.mod(along, sx) / ts + off[:, 0], np.mod(z, sz) / ts + off[:, 1], fp / ts)
    joints = 1.0 - 0.5 * (1.0 - _pulse(along, 0.06, 1.0, tile, fp) * _pulse(z, 0.06, 1.0, tile, fp))
    band = _pulse(z, 0.0, 0.3 / sz, sz, fp)  # floor slab band
    wall = scene.wall_colors[b] * ((1.0 + 0.18 * brick) * joints * (1.0 + 0.25 * band))[:, None]
    # windows: opening, glass panes (a mullion cross), frame = opening - glass
    a0, a1 = 0.5 - 0.5 * wx, 0.5 + 0.5 * wx
    c0, c1 = 0.5 - 0.5 * wz, 0.5 + 0.5 * wz
    uu, vv = along / sx, z / sz
    wu, wv = np.maximum(fp / sx, 1e-4), np.maximum(fp / sz, 1e-4)
    fu, fv = fw / sx, fw / sz
    opening = _pulse_v(uu, a0, a1, wu) * _pulse_v(vv, c0, c1, wv)
    glass_u = _pulse_v(uu, a0 + fu, 0.5 - 0.5 * fu, wu) + _pulse_v(uu, 0.5 + 0.5 * fu, a1 - fu, wu)
    glass_v = _pulse_v(vv, c0 + fv, c0 + 0.62 * wz - 0.5 * fv, wv) + _pulse_v(vv, c0 + 0.62 * wz + 0.5 * fv, c1 - fv, wv)
    glass_m = glass_u * glass_v
    inside = ((z < scene.heights[b] - 1.0) & (z > 1.0)).astype(np.float64)
    opening, glass_m = opening * inside, glass_m * inside
    frame = np.clip(opening - glass_m, 0.0, 1.0)
    tid = scene.texture_id[b]
    cell = hash01(np.floor(uu), np.floor(vv), tid, face)
    own = cell < scene.window_variation
    blind = np.where(own, 0.6 + 0.9 * hash01(np.floor(uu), np.floor(vv), tid, face + 17), 1.0)
    keep = np.clip(1.0 - fp / np.minimum(sx, sz), 0.0, 1.0)
    bright = 1.0 + (blind - 1.0) * keep
    gl = scene.glass_colors[b] * (bright * (1.0 + 0.35 * (vv % 1.0 - 0.5)))[:, None]
    fr = np.full_like(gl, 0.85)
    col = wall * (1.0 - opening)[:, None] + gl * glass_m[:, None] + fr * frame[:, None]
    u_off = scene.tex_offsets[b] + 911.0 * face[:, None]
    return col * (1.0 + scene.uniqueness * _unique(scene, bank, along, z, fp, u_off))[:, None]


def _pulse_v(x: np.ndarray, a, b, w) -> np.ndarray:
    """``filtered_pulse`` with per-element bounds ``a, b`` (period 1)."""
    w = np.maximum(w, 1e-4)
    a, b = np.broadcast_to(a, x.shape), np.broadcast_to(b, x.shape)

    def integral(s):
        fl = np.floor(s)
        return fl * (b - a) + np.clip(s - fl, a, b) - a

    return (integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w


def _hard_roof(scene: HardUrbanScene, bank, b: np.ndarray, lx: np.ndarray, ly: np.ndarray, fp: np.ndarray) -> np.ndarray:
    st = scene.style[b]
    P = scene.style_params[st]
    kind, rp = P[:, 5], P[:, 6]
    off = scene.style_offsets[st]
    ts = scene.texel_size
    ex, ey = lx + scene.half_sizes[b, 0], ly + scene.half_sizes[b, 1]  # from the roof corner
    gravel = sample_mip(bank["gravel"], np.mod(ex, rp) / ts + off[:, 1], np.mod(ey, rp) / ts + off[:, 0], fp / ts)
    val = 1.0 + 0.2 * gravel
    units = _pulse_v(ex / rp, 0.3, 0.7, fp / rp) * _pulse_v(ey / rp, 0.3, 0.7, fp / rp)
    unit_edge = _pulse_v(ex / rp, 0.3, 0.36, fp / rp) * _pulse_v(ey / rp, 0.3, 0.7, fp / rp)
    solar = _pulse_v(ey / (0.5 * rp), 0.1, 0.7, fp / (0.5 * rp)) * _pulse_v(ex / 1.0, 0.05, 1.0, fp)
    val = np.where(kind == 1, val * (1.0 + 0.6 * units - 0.5 * unit_edge), val)
    val = np.where(kind == 2, val * (1.0 - 0.65 * solar), val)
    edge = np.minimum(scene.half_sizes[b, 0] - np.abs(lx), scene.half_sizes[b, 1] - np.abs(ly))
    parapet = 1.0 - np.clip((edge - 0.5) / np.maximum(fp, 0.05), 0.0, 1.0)
    val = val * (1.0 + 0.4 * parapet)
    return scene.roof_colors[b] * (val * (1.0 + scene.uniqueness * _unique(scene, bank, ex, ey, fp, scene.tex_offsets[b])))[:, None]


def _hard_ground(scene: HardUrbanScene, bank, x: np.ndarray, y: np.ndarray, fp: np.ndarray) -> np.ndarray:
    c, s = math.cos(scene.grid_yaw), math.sin(scene.grid_yaw)
    dx, dy = x - scene.grid_origin[0], y - scene.grid_origin[1]
    gx, gy = c * dx + s * dy, -s * dx + c * dy  # grid coordinates, blocks at [k P + street + walk, ...)
    P, Wst = scene.block_pitch, scene.street_width
    road_x = _pulse(gx, 0.0, Wst / P, P, fp)  # a street running along grid y (across x)
    road_y = _pulse(gy, 0.0, Wst / P, P, fp)
    road = road_x + road_y - road_x * road_y
    walk_x = _pulse(gx, Wst / P, (Wst + _SIDEWALK) / P, P, fp) + _pulse(gx, 1.0 - _SIDEWALK / P, 1.0, P, fp)
    walk_y = _pulse(gy, Wst / P, (Wst + _SIDEWALK) / P, P, fp) + _pulse(gy, 1.0 - _SIDEWALK / P, 1.0, P, fp)
    walk = np.clip(walk_x + walk_y - walk_x * walk_y, 0.0, 1.0) * (1.0 - road)
    block = np.clip(1.0 - road - walk, 0.0, 1.0)
    mx, my = np.mod(gx, P), np.mod(gy, P)
    # markings on the street along y (gx in [0, Wst)), away from intersections (my in [Wst, P))
    off_int_y = _pulse(gy, (Wst + 0.5) / P, 1.0 - 0.5 / P, P, fp)
    off_int_x = _pulse(gx, (Wst + 0.5) / P, 1.0 - 0.5 / P, P, fp)
    centre_x = _pulse(gx, (0.5 * Wst - 0.15) / P, (0.5 * Wst + 0.15) / P, P, fp) * _pulse(gy, 0.0, 0.5, 6.0, fp)
    centre_y = _pulse(gy, (0.5 * Wst - 0.15) / P, (0.5 * Wst + 0.15) / P, P, fp) * _pulse(gx, 0.0, 0.5, 6.0, fp)
    edge_x = _pulse(gx, 0.8 / P, 1.05 / P, P, fp) + _pulse(gx, (Wst - 1.05) / P, (Wst - 0.8) / P, P, fp)
    edge_y = _pulse(gy, 0.8 / P, 1.05 / P, P, fp) + _pulse(gy, (Wst - 1.05) / P, (Wst - 0.8) / P, P, fp)
    zebra_band_x = _pulse(gy, (Wst + 0.8) / P, (Wst + 4.0) / P, P, fp) + _pulse(gy, 1.0 - 4.0 / P, 1.0 - 0.8 / P, P, fp)
    zebra_band_y = _pulse(gx, (Wst + 0.8) / P, (Wst + 4.0) / P, P, fp) + _pulse(gx, 1.0 - 4.0 / P, 1.0 - 0.8 / P, P, fp)
    zebra_x = zebra_band_x * _pulse(mx, 0.1, 0.55, 1.2, fp) * _pulse(gx, 1.2 / P, (Wst - 1.2) / P, P, fp)
    zebra_y = zebra_band_y * _pulse(my, 0.1, 0.55, 1.2, fp) * _pulse(gy, 1.2 / P, (Wst - 1.2) / P, P, fp)
    marks = np.clip(road_x * off_int_y * (centre_x + edge_x) + road_y * off_int_x * (centre_y + edge_y)
                    + zebra_x + zebra_y, 0.0, 1.0)
    ts = scene.texel_size
    L = scene.ground_layers
    asphalt_tex = sample_mip(bank["gravel"], np.mod(gx, 6.0) / ts + L[0, 1], np.mod(gy, 6.0) / ts + L[0, 2], fp / ts)
    asphalt = 0.30 * (1.0 + 0.08 * asphalt_tex)
    slab_tex = sample_mip(bank["gravel"], np.mod(gx, 1.5) / ts + L[2, 1], np.mod(gy, 1.5) / ts + L[2, 2], fp / ts)
    slab = (1.0 - 0.35 * (1.0 - _pulse(gx, 0.05, 1.0, 1.5, fp) * _pulse(gy, 0.05, 1.0, 1.5, fp))) * (1.0 + 0.1 * slab_tex)
    pave = 0.62 * slab
    # block interiors: kind per block from a hash (0 plaza tiles, 1 car park, 2 grass)
    bi, bj = np.floor(gx / P), np.floor(gy / P)
    hb = hash01(bi, bj, scene.seed, 3)
    kind = np.where(hb < 0.47, 0, np.where(hb < 0.94, 1, 2))
    plaza = 0.66 * (1.0 - 0.4 * (1.0 - _pulse(gx, 0.04, 1.0, 2.0, fp) * _pulse(gy, 0.04, 1.0, 2.0, fp)))
    stalls = _pulse(mx, 0.0, 0.2 / 2.5, 2.5, fp) * (1.0 - _pulse(my, 0.45, 0.55, 11.0, fp))
    park = 0.32 + 0.5 * stalls
    grass_tex = sample_mip(bank["grass"], gx / (1.3 * ts) + L[3, 1], gy / (1.3 * ts) + L[3, 2], fp / (1.3 * ts))
    lum = np.where(kind == 0, plaza, np.where(kind == 1, park, 0.0))
    grey = asphalt * road * (1.0 - marks) + 0.9 * marks * road + pave * walk + lum * block
    col = np.repeat(grey[:, None], 3, axis=1)
    col = col + (kind == 2)[:, None] * block[:, None] * (scene.ground_colors[0] * (1.0 + 0.2 * grass_tex)[:, None])
    uniq = _unique(scene, bank, gx, gy, fp, np.broadcast_to(L[1, 1:], (len(gx), 2)))
    return col * (1.0 + scene.ground_uniqueness * uniq)[:, None]


# --------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------
def _render_hard(scene: HardUrbanScene, K: np.ndarray, R: np.ndarray, t: np.ndarray, w: int, h: int,
                 image_noise: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Image and exact depth of one view (as the base renderer, with the hard textures)."""
    return render_surfaces(scene, K, R, t, w, h, image_noise, seed, _hard_ground, _hard_roof, _hard_facade)


def _draw_survey(rng: np.random.Generator, mode: str | None = None) -> dict[str, float]:
    """The random survey parameters of one pair (always all drawn, in one order; ``mode`` fixes the mode)."""
    drawn = SURVEY_MODES[int(rng.choice(3, p=_MODE_PROBS))]
    d = {"mode": drawn if mode is None else mode, "altitude0": rng.uniform(80.0, 180.0),
         "scale": math.exp(rng.uniform(math.log(0.8), math.log(1.25))),
         "hfov": rng.uniform(55.0, 75.0), "u_overlap": rng.random(), "heading": rng.uniform(0.0, 360.0),
         "baseline_direction": rng.uniform(0.0, 360.0), "nadir_tilt": rng.uniform(0.0, 8.0, 2),
         "oblique_tilt": rng.uniform(20.0, 42.0, 2), "swap": rng.random() < 0.5,
         "yaw_nadir": rng.choice([-1.0, 1.0]) * rng.uniform(20.0, 90.0),
         "yaw_oblique": rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 30.0), "jit": rng.uniform(-1.0, 1.0, 4),
         "scene_seed": int(rng.integers(0, 2 ** 31 - 1)), "u_own": rng.random()}
    # per mode, the overlap and the share of unique buildings that keep inlier ratios in ~10-60 %
    # (nadir and mixed views match clones more easily than oblique pairs)
    (o_lo, o_hi), (w_lo, w_hi) = _MODE_RANGES[d["mode"]]
    d["overlap"] = o_lo + (o_hi - o_lo) * d["u_overlap"]
    d["own"] = w_lo + (w_hi - w_lo) * d["u_own"]
    if d["mode"] == "nadir":
        d["oblique0"], d["oblique1"], d["yaw_difference"] = d["nadir_tilt"][0], d["nadir_tilt"][1], d["yaw_nadir"]
    elif d["mode"] == "oblique":
        d["oblique0"], d["oblique1"], d["yaw_difference"] = d["oblique_tilt"][0], d["oblique_tilt"][1], d["yaw_oblique"]
    else:
        a, b = d["nadir_tilt"][0], d["oblique_tilt"][1]
        d["oblique0"], d["oblique1"] = (b, a) if d["swap"] else (a, b)
        d["yaw_difference"] = d["yaw_oblique"]
    return d


def _covisibility(scene: HardUrbanScene, K: np.ndarray, R0: np.ndarray, t0: np.ndarray, R1: np.ndarray,
                  t1: np.ndarray, w: int, h: int) -> float:
    """Fraction of a grid of image-0 pixels (80 columns for any image size) whose surface point is
    visible in image 1 (exact ray casts: in front of camera 1, inside its image, not occluded;
    depth agreement within 2 %)."""
    step = max(w, h) / 80.0
    xs, ys = np.meshgrid(np.arange(0.5 * step, w, step), np.arange(0.5 * step, h, step))
    u, v = xs.ravel(), ys.ravel()
    z0 = cast_rays(scene, K, R0, t0, u, v, False, w, h)["depth"]
    ok = np.isfinite(z0)
    rays = np.c_[u[ok], v[ok], np.ones(int(ok.sum()))] @ np.linalg.inv(K).T
    X = (rays * z0[ok, None] - t0) @ R0
    cam1 = X @ R1.T + t1
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam1 @ K.T)[:, :2] / cam1[:, 2:3]
        sel = (cam1[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    if not sel.any():
        return 0.0
    z1 = cast_rays(scene, K, R1, t1, uv[sel, 0], uv[sel, 1], False, w, h)["depth"]
    visible = np.abs(z1 - cam1[sel, 2]) <= 0.02 * cam1[sel, 2]
    return float(visible.sum()) / float(len(u))


def _survey(seed: int, attempt: int, w: int, h: int, mode, overlap, uniqueness, jitter: float, texture_source: str):
    """The survey draws, cameras and scene of one attempt at a pair."""
    parts = [seed, 17] if attempt == 0 else [seed, 17, attempt]
    d = _draw_survey(np.random.default_rng(np.random.SeedSequence(parts)), mode)
    if overlap is not None:
        d["overlap"] = overlap
    K = intrinsics((w, h), d["hfov"])
    alts = (d["altitude0"], d["altitude0"] * d["scale"])
    obl = (d["oblique0"], d["oblique1"])
    headings = (d["heading"], d["heading"] + d["yaw_difference"])
    jit = d["jit"] * jitter

    def pose(i: int, look_at: np.ndarray):
        psi = math.radians(headings[i])
        tilt = alts[i] * math.tan(math.radians(obl[i]))
        pos = np.array([look_at[0] - tilt * math.cos(psi), look_at[1] - tilt * math.sin(psi), alts[i]])
        return uav_pose(pos, heading=headings[i], oblique=obl[i], roll=jit[2 * i], pitch=jit[2 * i + 1])

    R0, t0 = pose(0, np.zeros(2))
    phi = math.radians(d["heading"] + d["baseline_direction"])
    direction = np.array([math.cos(phi), math.sin(phi)])
    grid0 = ground_points(K, R0, t0, w, h)

    def image_overlap(b: float) -> float:
        R1_, t1_ = pose(1, b * direction)
        grid1 = ground_points(K, R1_, t1_, w, h)
        if not len(grid0) or not len(grid1):
            return 0.0
        return min(float(in_image(K, R1_, t1_, grid0, w, h).mean()), float(in_image(K, R0, t0, grid1, w, h).mean()))

    lo_b, hi_b = 0.0, 4.0 * max(alts)
    if image_overlap(lo_b) <= d["overlap"]:
        hi_b = 0.0
    for _ in range(30):
        mid = 0.5 * (lo_b + hi_b)
        lo_b, hi_b = (mid, hi_b) if image_overlap(mid) > d["overlap"] else (lo_b, mid)
    baseline = 0.5 * (lo_b + hi_b)
    R1, t1 = pose(1, baseline * direction)
    # the scene covers what both cameras see (within 1.8 altitudes of the baseline's middle)
    pts = np.vstack([ground_points(K, R0, t0, w, h), ground_points(K, R1, t1, w, h)])[:, :2]
    mid_pt = 0.5 * baseline * direction
    reach = 1.8 * max(alts)
    pts = np.clip(pts, mid_pt - reach, mid_pt + reach)
    lo, hi = pts.min(axis=0) - 20.0, pts.max(axis=0) + 20.0
    gsd = min(alts) / K[0, 0]
    scene = make_hard_scene(d["scene_seed"], region=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                            max_height=0.6 * min(alts), texel_size=0.5 * gsd, uniqueness=uniqueness, own_fraction=d["own"],
                            texture_source=texture_source)
    info = {"mode": d["mode"], "altitude0": alts[0], "altitude1": alts[1], "oblique0": obl[0], "oblique1": obl[1],
            "yaw_difference": d["yaw_difference"], "overlap": d["overlap"], "hfov": d["hfov"], "baseline": baseline,
            "uniqueness": scene.uniqueness, "window_variation": scene.window_variation, "own_fraction": d["own"],
            "num_buildings": scene.num_buildings, "center0": -R0.T @ t0, "center1": -R1.T @ t1, "attempt": attempt}
    return K, R0, t0, R1, t1, scene, info


#: attempts at a pair before the one with the largest co-visibility is taken.
MAX_ATTEMPTS = 8


def render_hard_pair(seed: int = 0, *, size: Sequence[int] = (800, 600), mode: str | None = None,
                     overlap: float | None = None, uniqueness: float | None = None, jitter: float = 2.0,
                     image_noise: float = 0.01, min_covisibility: float = 0.2,
                     texture_source: str = "auto") -> SyntheticPair:
    """Render a hard urban UAV pair (see the module docstring) with exact depth and cameras.

    Args:
        seed: non-negative integer; the pair is a deterministic function of all arguments.
        size: ``(width, height)``.
        mode: ``"nadir"``, ``"oblique"`` or ``"mixed"`` (None: drawn, 30 / 45 / 25 %).
        overlap: ground overlap (0, 1) the baseline is solved for (None: drawn per mode, nadir and
            mixed 0.3-0.5, oblique 0.35-0.6).
        uniqueness: the building texture amplitude (None: drawn, 0.1-0.35); the share of
            buildings with a texture of their own is drawn per mode (nadir 0-0.25, mixed 0-0.2,
            oblique 0.1-0.35), the rest are copies of their style's design.
        jitter: maximum roll and pitch jitter per camera, degrees.
        image_noise: std of each image's sensor noise.
        min_covisibility: a drawn survey whose co-visibility (the fraction of image-0 pixels whose
            surface point is visible in image 1, buildings and occlusion included; exact ray casts on
            a grid of 80 columns) is below this is drawn again (up to :data:`MAX_ATTEMPTS` times, then the
            most co-visible one is kept), as posed-pair benchmarks select pairs by overlap; 0 keeps
            the first draw.
        texture_source: as :func:`~depthguided_torch.evaluation.synthetic.make_urban_scene`.

    Returns:
        :class:`~depthguided_torch.evaluation.synthetic.SyntheticPair` whose ``scene`` is a
        :class:`HardUrbanScene`; ``info`` holds the survey draws (mode, altitudes, obliques, yaw
        difference, overlap, baseline, uniqueness, own_fraction, window variation, number of
        buildings, ``covisibility`` and the ``attempt`` it took).
    """
    seed = check_seed("seed", seed)
    w, h = check_size(size)
    if mode is not None and mode not in SURVEY_MODES:
        raise InvalidInputError(f"mode must be None or one of {', '.join(SURVEY_MODES)}, got {mode!r}")
    if overlap is not None:
        overlap = check_real("overlap", overlap, 0.0, 1.0, lo_open=True, hi_open=True)
    jitter = check_real("jitter", jitter, 0.0, 10.0)
    image_noise = check_real("image_noise", image_noise, 0.0, 1.0)
    min_covisibility = check_real("min_covisibility", min_covisibility, 0.0, 1.0)
    resolve_texture_source(texture_source)
    best = None
    for attempt in range(MAX_ATTEMPTS):
        drawn = _survey(seed, attempt, w, h, mode, overlap, uniqueness, jitter, texture_source)
        cov = _covisibility(drawn[5], drawn[0], *drawn[1:5], w, h) if min_covisibility > 0 else 1.0
        if best is None or cov > best[0]:
            best = (cov, drawn)
        if cov >= min_covisibility:
            break
    cov, (K, R0, t0, R1, t1, scene, info) = best
    info["covisibility"] = cov
    ss = np.random.SeedSequence(seed).spawn(2)
    im0, d0 = _render_hard(scene, K, R0, t0, w, h, image_noise, int(ss[0].generate_state(1)[0]))
    im1, d1 = _render_hard(scene, K, R1, t1, w, h, image_noise, int(ss[1].generate_state(1)[0]))
    return SyntheticPair(image0=im0, image1=im1, depth0=d0, depth1=d1, K0=K, K1=K.copy(), R0=R0, t0=t0, R1=R1, t1=t1,
                         seed=seed, scene=scene, info=info)
