"""SUIRD v2.2 UAV pairs: the supplied putative SIFT matches with their manual labels
(``labels/<pair>.npz`` with ``pts1, pts2, label``; 800x600 frame)."""

from __future__ import annotations

import json
import os
from typing import Iterator, List, Optional

import numpy as np

from ..core.check import InvalidInputError
from .labelled_pair import LabelledPair, PairItem
from .pair_files import (
    check_dataset_dir,
    check_depth_dir,
    load_depth_dir,
    read_pair_image,
    resize_image,
)

__all__ = [
    "load_suird",
    "suird_items",
]


def load_suird(root: str, with_images: bool = False, depth_dir: Optional[str] = None) -> Iterator[LabelledPair]:
    """SUIRD v2.2 pairs: supplied putative SIFT matches and manual labels (800x600 frame).

    With ``with_images``, the images are read and resized to the 800x600 frame of the points.
    With ``depth_dir``, each pair's depth maps are read from it (:func:`load_depth_dir`; stems
    ``<pair>_0`` / ``<pair>_1``, or the image stems ``<pair>_l`` / ``<pair>_r``) and resized
    (nearest) to the 800x600 frame.

    Raises:
        InvalidInputError: a missing folder, or (when its pair is read) an unreadable label file
            (the message names the file).
    """
    for _, read in suird_items(root, with_images, depth_dir):
        yield read()


def suird_items(root: str, with_images: bool = False, depth_dir: Optional[str] = None) -> List[PairItem]:
    """The SUIRD pairs of ``root`` as ``(name, read)`` items (:data:`PairItem`)."""
    check_dataset_dir(root, "labels")
    if depth_dir is not None:
        check_depth_dir(depth_dir)
    meta = {}
    if os.path.exists(os.path.join(root, "pairs.json")):
        with open(os.path.join(root, "pairs.json")) as f:
            meta = {p["pair"]: p for p in json.load(f).get("pairs", [])}
    names = [f[:-4] for f in sorted(os.listdir(os.path.join(root, "labels"))) if f.endswith(".npz")]
    return [(n, lambda n=n: _suird_pair(root, n, meta.get(n, {}), with_images, depth_dir)) for n in names]


def _read_suird_labels(path: str):
    try:
        with np.load(path) as z:
            k0, k1, lab = z["pts1"].astype(np.float32), z["pts2"].astype(np.float32), z["label"].astype(bool)
            wh = tuple(int(v) for v in z["frame_wh"]) if "frame_wh" in z else (800, 600)
    except Exception as exc:  # corrupt, truncated, not an npz, missing arrays
        raise InvalidInputError(f"cannot read SUIRD label file {path!r} (an .npz with pts1, pts2, label): {exc}") from exc
    if k0.ndim != 2 or k0.shape[1:] != (2,) or k0.shape != k1.shape or lab.shape != (len(k0),):
        raise InvalidInputError(f"SUIRD label file {path!r}: pts1, pts2 must be (N, 2) and label (N,), got "
                                f"{k0.shape}, {k1.shape} and {lab.shape}")
    return k0, k1, lab, wh


def _suird_pair(root: str, name: str, meta: dict, with_images: bool, depth_dir: Optional[str]) -> LabelledPair:
    k0, k1, lab, wh = _read_suird_labels(os.path.join(root, "labels", name + ".npz"))
    pair = LabelledPair(name, k0, k1, lab, meta={"frame_wh": wh, **meta})
    if with_images and meta:
        imgs, where = meta["images"], f"SUIRD pair {name!r}"
        pair.image0 = resize_image(read_pair_image(os.path.join(root, imgs["l"]["file"]), where), wh)
        pair.image1 = resize_image(read_pair_image(os.path.join(root, imgs["r"]["file"]), where), wh)
    if depth_dir is not None:
        pair.depth0, pair.depth1 = load_depth_dir(depth_dir, name, (wh, wh), extra_stems=(f"{name}_l", f"{name}_r"))
    return pair
