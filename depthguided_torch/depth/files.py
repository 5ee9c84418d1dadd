"""Reading and writing depth maps in the common file formats.

:func:`load_depth` always returns an ``(H, W)`` float32 CPU tensor with NaN at invalid pixels,
whatever the format; :func:`save_depth` writes the same formats (``load_depth(save_depth(...))``
round-trips, up to the 16-bit PNG quantisation).

Formats, chosen by the (case-insensitive) extension:

=============== ==============================================================================
``.npy``        one array (no pickles).
``.npz``        the array under ``key``, else the one named ``'depth'``, else ``'disparity'``,
                else the first array. :func:`save_depth` stores it under ``key='depth'``.
``.pfm``        Portable Float Map, grey (``Pf``); both byte orders (the sign of the scale
                line: negative = little-endian), rows stored bottom-to-top. The magnitude of
                the scale is ignored, as by the Middlebury and Scene Flow readers.
                :func:`save_depth` writes little-endian and stores invalid pixels as ``inf``
                (the Middlebury convention).
``.png``        16-bit single-channel PNG: ``depth = value * scale`` with ``scale = 1/256`` by
                default (the KITTI convention: at most 65535 / 256 = 255.996 units, resolution
                1/256), and ``value == 0`` marks an invalid pixel. 8-bit or colour PNGs are
                refused (they are visualisations, not depth).
``.tif/.tiff``  one float page, read as is; integer TIFFs are scaled like PNGs.
``.h5/.hdf5``   the dataset ``key``, else ``'depth'``, else the only dataset in the file.
=============== ==============================================================================

Invalid pixels: every non-finite value and every value ``<= 0`` becomes NaN on loading (a zero
or negative depth, or disparity, is never a measurement). Arrays of shape ``(1, H, W)`` or
``(H, W, 1)`` are squeezed; any other shape than ``(H, W)`` is an error naming the file.

PNG, TIFF and HDF5 need the ``io`` extra (``pip install depthguided_torch[io]``: pillow,
tifffile, h5py), imported only when such a file is read or written.
"""

from __future__ import annotations

import importlib
import os
import re
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch

from ..core.check import InvalidInputError, check_positive, describe

__all__ = [
    "DEPTH_FILE_FORMATS",
    "DepthFileError",
    "DepthFileNotFoundError",
    "load_depth",
    "save_depth",
]

DEPTH_FILE_FORMATS = (".npy", ".npz", ".pfm", ".png", ".tif", ".tiff", ".h5", ".hdf5")
_PNG_DEFAULT_SCALE = 1.0 / 256.0

PathArg = Union[str, "os.PathLike[str]"]


class DepthFileError(InvalidInputError):
    """A depth file is unreadable, corrupt, of an unsupported kind, or holds no (H, W) map."""


class DepthFileNotFoundError(DepthFileError, FileNotFoundError):
    """The depth file does not exist (also a ``FileNotFoundError``)."""


def _optional(module: str, package: str, ext: str):
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(
            f"{ext} depth files need the optional package {package!r}: "
            f"pip install depthguided_torch[io]  (or pip install {package})"
        ) from exc


def _path_and_ext(path: Any, name: str = "path") -> tuple:
    if isinstance(path, bytes) or not isinstance(path, (str, os.PathLike)):
        raise InvalidInputError(f"{name} must be a str or os.PathLike, got {describe(path)}")
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in DEPTH_FILE_FORMATS:
        raise InvalidInputError(
            f"{name} {str(p)!r} has an unsupported extension {p.suffix!r}; supported: "
            f"{', '.join(DEPTH_FILE_FORMATS)}"
        )
    return p, ext


def _check_scale(scale: Any) -> float:
    check_positive("scale", scale)
    return float(scale)


def _to_map(arr: Any, where: str) -> np.ndarray:
    """Squeeze to (H, W), check the dtype; returns a float array (float32 or wider)."""
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    elif arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise DepthFileError(
            f"{where} must hold one depth map of shape (H, W) (or (1, H, W) / (H, W, 1)), got "
            f"shape {tuple(arr.shape)}"
        )
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise DepthFileError(f"{where} must hold real numbers, got dtype {arr.dtype}")
    return arr


def _finish(arr: np.ndarray) -> torch.Tensor:
    out = np.array(arr, dtype=np.float32, copy=True)  # also float64 -> float32 (overflow -> inf)
    with np.errstate(invalid="ignore"):
        out[~np.isfinite(out) | (out <= 0)] = np.nan
    return torch.from_numpy(np.ascontiguousarray(out))


# -- readers ----------------------------------------------------------------------------------


def _read_npy(p: Path) -> np.ndarray:
    return np.load(p, allow_pickle=False)


def _read_npz(p: Path, key: Optional[str]) -> np.ndarray:
    with np.load(p, allow_pickle=False) as npz:
        names = list(npz.files)
        if not names:
            raise DepthFileError(f"depth file {str(p)!r} is an empty .npz (no arrays)")
        if key is not None:
            if key not in names:
                raise DepthFileError(f"depth file {str(p)!r} has no array {key!r}; it has {names}")
            chosen = key
        else:
            chosen = next((k for k in ("depth", "disparity") if k in names), names[0])
        return npz[chosen]


_PFM_HEADER = re.compile(rb"\A(P[Ff])\s+(\d+)\s+(\d+)\s+([-+]?[0-9.]+(?:[eE][-+]?\d+)?)\s")


def _read_pfm(p: Path) -> np.ndarray:
    data = p.read_bytes()
    m = _PFM_HEADER.match(data[:256])
    if m is None:
        raise DepthFileError(
            f"depth file {str(p)!r} is not a PFM file (expected a 'Pf'/'PF' header, width, height "
            f"and scale; got {data[:16]!r})"
        )
    kind, width, height, scale = m.group(1), int(m.group(2)), int(m.group(3)), float(m.group(4))
    if width == 0 or height == 0:
        raise DepthFileError(f"depth file {str(p)!r} has an empty PFM size {width}x{height}")
    if scale == 0:
        raise DepthFileError(f"depth file {str(p)!r} has a PFM scale of 0 (its sign gives the byte order)")
    channels = 3 if kind == b"PF" else 1
    count = width * height * channels
    body = data[m.end():]
    if len(body) < 4 * count:
        raise DepthFileError(
            f"depth file {str(p)!r} is truncated: a {width}x{height}x{channels} PFM needs {4 * count} "
            f"bytes of data, the file has {len(body)}"
        )
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    arr = np.frombuffer(body, dtype=dtype, count=count).reshape(height, width, channels)
    arr = arr[::-1]  # PFM rows run bottom to top
    return arr[:, :, 0] if channels == 1 else arr


def _read_png(p: Path, scale: float) -> np.ndarray:
    image_mod = _optional("PIL.Image", "pillow", ".png")
    try:
        with image_mod.open(p) as im:
            im.load()
            mode = im.mode
            if mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise DepthFileError(
                    f"depth file {str(p)!r} is a PNG of mode {mode!r} (size {im.size[0]}x{im.size[1]}); "
                    f"depth PNGs must be 16-bit single-channel"
                    + (" (8-bit images are visualisations, not depth)" if mode in ("L", "P", "RGB", "RGBA", "LA") else "")
                )
            arr = np.array(im)
    except DepthFileError:
        raise
    except Exception as exc:
        raise DepthFileError(f"could not read depth file {str(p)!r} as PNG: {exc}") from exc
    return arr.astype(np.float64) * scale


def _read_tiff(p: Path, scale: float) -> np.ndarray:
    tifffile = _optional("tifffile", "tifffile", ".tif")
    arr = tifffile.imread(str(p))
    arr = np.asarray(arr)
    if np.issubdtype(arr.dtype, np.integer) and arr.dtype != bool:
        arr = arr.astype(np.float64) * scale
    return arr


def _read_h5(p: Path, key: Optional[str]) -> np.ndarray:
    h5py = _optional("h5py", "h5py", ".h5")
    with h5py.File(p, "r") as f:
        if key is not None:
            obj = f.get(key)
            if not isinstance(obj, h5py.Dataset):
                raise DepthFileError(f"depth file {str(p)!r} has no dataset {key!r}")
            return obj[()]
        obj = f.get("depth")
        if isinstance(obj, h5py.Dataset):
            return obj[()]
        names = []
        f.visititems(lambda name, o: names.append(name) if isinstance(o, h5py.Dataset) else None)
        if len(names) != 1:
            raise DepthFileError(
                f"depth file {str(p)!r} has {len(names)} datasets {names[:10]} and none named 'depth'; "
                f"pass key= to choose one"
            )
        return f[names[0]][()]


def load_depth(
    path: PathArg,
    *,
    key: Optional[str] = None,
    scale: float = _PNG_DEFAULT_SCALE,
) -> torch.Tensor:
    """Read a depth (or disparity) map.

    Args:
        path: ``.npy``, ``.npz``, ``.pfm``, ``.png`` (16-bit), ``.tif``/``.tiff`` or ``.h5``/``.hdf5``.
        key: array name in an ``.npz`` / dataset path in an ``.h5`` (default: ``'depth'``, then
            ``'disparity'`` (npz), then the first (npz) or only (h5) one).
        scale: multiplier of integer pixel values in ``.png`` and integer ``.tif`` files
            (default ``1/256``, KITTI's convention; pass ``1/1000`` for millimetre PNGs, etc.).
            Float formats are read as stored.

    Returns:
        ``(H, W)`` float32 CPU tensor, NaN where the file holds a non-finite value, zero or a
        negative value.

    Raises:
        DepthFileNotFoundError: the file does not exist (a ``FileNotFoundError``).
        DepthFileError: unreadable/corrupt file, wrong content or shape (names the file).
        InvalidInputError: bad arguments (unsupported extension, non-positive scale).
        ImportError: pillow / tifffile / h5py missing for that format.
    """
    p, ext = _path_and_ext(path)
    scale = _check_scale(scale)
    if key is not None and not isinstance(key, str):
        raise InvalidInputError(f"key must be a str or None, got {describe(key)}")
    if not p.exists():
        raise DepthFileNotFoundError(f"depth file not found: {str(p)!r}")
    if p.is_dir():
        raise DepthFileError(f"depth file {str(p)!r} is a directory")
    if p.stat().st_size == 0:
        raise DepthFileError(f"depth file {str(p)!r} is empty (0 bytes)")
    if key is not None and ext not in (".npz", ".h5", ".hdf5"):
        raise InvalidInputError(f"key is only used for .npz and .h5 files, got key={key!r} for {str(p)!r}")
    try:
        if ext == ".npy":
            arr = _read_npy(p)
        elif ext == ".npz":
            arr = _read_npz(p, key)
        elif ext == ".pfm":
            arr = _read_pfm(p)
        elif ext == ".png":
            arr = _read_png(p, scale)
        elif ext in (".tif", ".tiff"):
            arr = _read_tiff(p, scale)
        else:
            arr = _read_h5(p, key)
    except (DepthFileError, InvalidInputError, ImportError):
        raise
    except Exception as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DepthFileError(
            f"could not read depth file {str(p)!r} ({ext}, {p.stat().st_size} bytes; corrupt, "
            f"truncated or not a {ext} file): {type(exc).__name__}: {reason}"
        ) from exc
    return _finish(_to_map(arr, f"depth file {str(p)!r}"))


# -- writers ----------------------------------------------------------------------------------


def _write_png(p: Path, depth: np.ndarray, scale: float) -> None:
    image_mod = _optional("PIL.Image", "pillow", ".png")
    valid = np.isfinite(depth) & (depth > 0)
    top = float(np.max(depth[valid])) if valid.any() else 0.0
    if top / scale > 65535.5:
        raise InvalidInputError(
            f"depth up to {top:g} does not fit a 16-bit PNG with scale={scale:g} (max "
            f"{65535 * scale:g}); pass a larger scale or save as .npy/.tif/.pfm"
        )
    values = np.zeros(depth.shape, dtype=np.uint16)
    # positive depths below scale/2 are stored as 1 so they stay valid
    values[valid] = np.clip(np.rint(depth[valid] / scale), 1, 65535).astype(np.uint16)
    image_mod.fromarray(values).save(p, format="PNG")


def _write_pfm(p: Path, depth: np.ndarray) -> None:
    out = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf).astype("<f4")
    h, w = out.shape
    with open(p, "wb") as fh:
        fh.write(f"Pf\n{w} {h}\n-1.0\n".encode("ascii"))
        fh.write(np.ascontiguousarray(out[::-1]).tobytes())


def save_depth(
    path: PathArg,
    depth: Any,
    *,
    key: str = "depth",
    scale: float = _PNG_DEFAULT_SCALE,
) -> Path:
    """Write a depth map in the format given by ``path``'s extension (see the module docstring).

    Args:
        path: destination; its parent folder must exist.
        depth: ``(H, W)`` (or ``(1, H, W)`` / ``(H, W, 1)``) tensor or array, real-valued; NaN (and
            ``<= 0``) marks invalid pixels.
        key: array / dataset name for ``.npz`` and ``.h5``.
        scale: 16-bit PNG (and nothing else): stored value = ``round(depth / scale)``, 0 for
            invalid pixels, so the default ``1/256`` holds depths up to 255.996. Depths that do
            not fit are an error.

    Returns:
        ``Path(path)``.
    """
    p, ext = _path_and_ext(path)
    scale = _check_scale(scale)
    if not isinstance(key, str) or not key:
        raise InvalidInputError(f"key must be a non-empty str, got {describe(key)}")
    if isinstance(depth, torch.Tensor):
        arr = depth.detach().cpu().numpy()
    elif isinstance(depth, np.ndarray):
        arr = depth
    else:
        raise InvalidInputError(f"depth must be a torch.Tensor or numpy array of shape (H, W), got {describe(depth)}")
    try:
        arr = _to_map(arr, "depth")
    except DepthFileError as exc:
        raise InvalidInputError(str(exc)) from None
    arr = arr.astype(np.float32)
    if ext == ".npy":
        with open(p, "wb") as fh:  # a file object, so numpy does not append its own suffix
            np.save(fh, arr)
    elif ext == ".npz":
        with open(p, "wb") as fh:
            np.savez_compressed(fh, **{key: arr})
    elif ext == ".pfm":
        _write_pfm(p, arr)
    elif ext == ".png":
        _write_png(p, arr, scale)
    elif ext in (".tif", ".tiff"):
        tifffile = _optional("tifffile", "tifffile", ".tif")
        tifffile.imwrite(str(p), arr)
    else:
        h5py = _optional("h5py", "h5py", ".h5")
        with h5py.File(p, "w") as f:
            f.create_dataset(key, data=arr, compression="gzip")
    return p
