"""The synthetic scenes' textures: a bank of photographic (scikit-image) or procedural tiles,
mip-mapped sampling by pixel footprint (:func:`sample_mip`), band-limited pulses for windows and
markings (:func:`filtered_pulse`) and a counter hash (:func:`hash01`). Textures are functions of the
surface point, so both views see the same pattern."""

from __future__ import annotations

import functools
from typing import Any, Dict, List

import numpy as np

from ..core.check import InvalidInputError, check_choice

__all__ = [
    "texture_bank",
    "resolve_texture_source",
    "sample_mip",
    "layer",
    "filtered_pulse",
    "smoothstep",
    "hash01",
]


_TEXTURE_SOURCES = ("auto", "skimage", "procedural")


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


def layer(pyr: List[np.ndarray], x: np.ndarray, y: np.ndarray, fp_m: np.ndarray, texel: Any,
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


def smoothstep(e0: Any, e1: Any, x: np.ndarray) -> np.ndarray:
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
