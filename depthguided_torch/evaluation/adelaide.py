"""AdelaideRMF pairs: the supplied putative SIFT matches (``<pair>_pts.txt`` lines
``x1 y1 1 x2 y2 1 label``, label > 0 true, on plane ``label``)."""

from __future__ import annotations

import os
from typing import Iterator, List, Optional

import numpy as np

from ..core.check import InvalidInputError
from .labelled_pair import LabelledPair, PairItem
from .pair_files import (
    check_dataset_dir,
    check_depth_dir,
    image_size_wh,
    load_depth_dir,
    read_pair_image,
)

__all__ = [
    "adelaide_items",
    "load_adelaide",
]


def load_adelaide(root: str, with_images: bool = False, depth_dir: Optional[str] = None) -> Iterator[LabelledPair]:
    """AdelaideRMF pairs: supplied putative SIFT matches, label > 0 = true (on plane ``label``).

    With ``depth_dir``, each pair's depth maps are read from it (:func:`load_depth_dir`; stems
    ``<pair>_0`` / ``<pair>_1``, or the image stems ``<pair>A`` / ``<pair>B``) and resized
    (nearest) to the images' sizes.

    Raises:
        InvalidInputError: a missing folder, no ``<pair>_pts.txt`` file, or (when its pair is read)
            an unreadable or malformed points file (the message names it).
    """
    for _, read in adelaide_items(root, with_images, depth_dir):
        yield read()


def adelaide_items(root: str, with_images: bool = False, depth_dir: Optional[str] = None) -> List[PairItem]:
    """The AdelaideRMF pairs of ``root`` as ``(name, read)`` items (:data:`PairItem`)."""
    check_dataset_dir(root, ".")
    if depth_dir is not None:
        check_depth_dir(depth_dir)
    names = sorted(f[: -len("_pts.txt")] for f in os.listdir(root) if f.endswith("_pts.txt"))
    if not names:
        raise InvalidInputError(f"{root!r} holds no <pair>_pts.txt files")
    return [(n, lambda n=n: _adelaide_pair(root, n, with_images, depth_dir)) for n in names]


def _adelaide_pair(root: str, name: str, with_images: bool, depth_dir: Optional[str]) -> LabelledPair:
    path = os.path.join(root, f"{name}_pts.txt")
    try:
        rows = np.loadtxt(path, ndmin=2)
    except Exception as exc:  # unreadable, not numbers
        raise InvalidInputError(f"cannot read AdelaideRMF points file {path!r}: {exc}") from exc
    if rows.shape[1] != 7:
        raise InvalidInputError(f"{name}_pts.txt must have 7 columns (x1 y1 1 x2 y2 1 label), got {rows.shape[1]}")
    pair = LabelledPair(
        name,
        rows[:, 0:2].astype(np.float32),
        rows[:, 3:5].astype(np.float32),
        rows[:, 6] > 0,
        meta={"plane": rows[:, 6].astype(int)},
    )
    where = f"AdelaideRMF pair {name!r}"
    if with_images:
        pair.image0 = read_pair_image(os.path.join(root, f"{name}A.png"), where)
        pair.image1 = read_pair_image(os.path.join(root, f"{name}B.png"), where)
    if depth_dir is not None:
        whs = tuple(image_size_wh(os.path.join(root, f"{name}{v}.png")) for v in "AB")
        pair.depth0, pair.depth1 = load_depth_dir(depth_dir, name, whs, extra_stems=(f"{name}A", f"{name}B"))
    return pair
