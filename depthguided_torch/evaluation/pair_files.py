"""Reading a dataset pair's files: images, depth maps from a folder (:func:`load_depth_dir`), and
the checks and resizes the loaders share."""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from ..core.check import InvalidInputError

__all__ = [
    "check_dataset_dir",
    "check_depth_dir",
    "image_size_wh",
    "load_depth_dir",
    "read_image",
    "read_pair_depth",
    "read_pair_image",
    "resize_image",
    "resize_nearest",
    "to_uint8",
]


def read_image(path: str) -> np.ndarray:
    try:
        from PIL import Image
    except ImportError as exc:  # pragma: no cover
        raise ImportError("reading images needs Pillow: pip install 'depthguided_torch[demo]'") from exc
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def read_pair_image(path: str, where: str) -> np.ndarray:
    """The RGB image at ``path``; an unreadable one is an :class:`InvalidInputError` naming ``where``."""
    try:
        return read_image(path)
    except OSError as exc:  # unreadable or not an image
        raise InvalidInputError(f"{where}: cannot read image {path!r}: {exc}") from exc


def resize_image(image: np.ndarray, wh) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize(tuple(int(v) for v in wh), Image.BILINEAR))


def image_size_wh(path: str):
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def check_dataset_dir(root: str, probe: str) -> None:
    if not os.path.isdir(root):
        raise InvalidInputError(f"dataset folder {root!r} does not exist")
    if not os.path.exists(os.path.join(root, probe)):
        raise InvalidInputError(f"{root!r} does not look like the expected dataset (no {probe})")


def check_depth_dir(depth_dir: str) -> None:
    if not isinstance(depth_dir, str) or not os.path.isdir(depth_dir):
        raise InvalidInputError(f"depth_dir (--depth-dir) must be an existing folder, got {depth_dir!r}")


def resize_nearest(depth: np.ndarray, wh) -> np.ndarray:
    """Nearest-neighbour resize of an ``(H, W)`` map to ``wh = (width, height)``, pixel centres aligned."""
    w, h = int(wh[0]), int(wh[1])
    H, W = depth.shape
    if (W, H) == (w, h):
        return depth
    rows = np.minimum(((np.arange(h) + 0.5) * H / h).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * W / w).astype(np.int64), W - 1)
    return depth[rows[:, None], cols[None, :]]


def load_depth_dir(depth_dir: str, name: str, frame_whs=None, extra_stems=()) -> tuple:
    """The two depth maps of pair ``name`` from a folder.

    Files are looked up by stem, ``<name>_0`` then ``extra_stems[0]`` for image 0 and ``<name>_1``
    then ``extra_stems[1]`` for image 1, with any extension of
    :data:`depthguided_torch.depth.files.DEPTH_FILE_FORMATS` (``.npy .npz .pfm .png .tif .tiff .h5
    .hdf5``), and read with :func:`depthguided_torch.depth.files.load_depth` (depth, inverse depth or
    disparity: only the ordering matters to the filter; <= 0 and non-finite values are invalid).

    Args:
        depth_dir: the folder.
        name: the pair's name.
        frame_whs: ``((w0, h0), (w1, h1))`` frames the points live in; maps of another size are
            resized to them (nearest neighbour), or None to keep the stored size.
        extra_stems: alternative stems of the two images' files.

    Returns:
        ``(depth0, depth1)``, ``(H, W)`` float32 numpy arrays, NaN invalid.

    Raises:
        InvalidInputError: a file is missing (the message lists the names looked for).
    """
    from ..depth.files import DEPTH_FILE_FORMATS, load_depth

    out = []
    for view in (0, 1):
        stems = [f"{name}_{view}"] + ([extra_stems[view]] if len(extra_stems) > view else [])
        found = [os.path.join(depth_dir, st + ext) for st in stems for ext in DEPTH_FILE_FORMATS
                 if os.path.isfile(os.path.join(depth_dir, st + ext))]
        if not found:
            raise InvalidInputError(
                f"--depth-dir {depth_dir!r} has no depth map of image {view} of pair {name!r} "
                f"(looked for {' or '.join(s + '.<ext>' for s in stems)}, ext one of {', '.join(DEPTH_FILE_FORMATS)})"
            )
        d = load_depth(found[0]).numpy()
        if frame_whs is not None:
            d = resize_nearest(d, frame_whs[view])
        out.append(np.ascontiguousarray(d, dtype=np.float32))
    return out[0], out[1]


def read_pair_depth(path: Optional[str], image: Optional[np.ndarray]) -> Optional[np.ndarray]:
    if path is None:
        return None
    from ..depth.files import load_depth

    d = load_depth(path).numpy()
    return d if image is None else np.ascontiguousarray(resize_nearest(d, (image.shape[1], image.shape[0])))


def to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0.0, 1.0) * 255.0).round().astype(np.uint8)
