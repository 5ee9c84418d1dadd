"""The Oxford affine-covariant sequences (Mikolajczyk et al., "A comparison of affine region
detectors", IJCV 2005): a planar scene from several viewpoints with ground-truth homographies,
matched with the project's SIFT and labelled by the homographies (``oxford:DIR`` of
:func:`~depthguided_torch.evaluation.datasets.load_dataset`).

Layout of ``DIR``, as the dataset is distributed and as ``shared/data/oxford_graf`` names it:
images ``<stem>1.<ext>`` ... ``<stem>6.<ext>`` (``img1.ppm`` in the original, ``graf1.png``
there; ``ext`` one of png, ppm, pgm, jpg, jpeg) and the homographies from image 1, ``H1to<k>p``
(the original's text: three rows of three numbers) or ``H1to<k>p.xml`` (OpenCV FileStorage with
one 3x3 matrix, as OpenCV's samples ship ``H1to3p.xml``). One pair ``(1, k)`` for every ``k``
with an image and a homography, named ``<stem>1-<k>``.

A match is true iff its transfer error ``|pi(H x0) - x1|`` is below ``tolerance`` px (3, as the
data's README and mismatch-removal papers; HPatches uses 1-10). The homographies take pixel
coordinates with the first pixel's centre at 0 (the project's convention): OpenCV's SIFT
keypoints of ``graf1-2`` lie a median 0.51 px from their transfer (the data's README).

No depth, intrinsics or poses: the project's methods run in their 2D mode, and a planar scene
makes every fundamental matrix degenerate (the homography decides).
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator

import numpy as np

from ..core.check import InvalidInputError, check_positive
from .labelled_pair import LabelledPair, PairItem
from .pair_files import read_pair_image
from .sift import sift_matches

__all__ = ["homography_labels", "load_oxford", "oxford_items", "read_homography"]

_IMAGE = re.compile(r"^(?P<stem>.*?)(?P<index>[1-9])\.(?P<ext>png|ppm|pgm|jpe?g)$", re.IGNORECASE)
_HOMOGRAPHY = re.compile(r"^H1to(?P<index>[2-9])p(?P<xml>\.xml)?$")


def read_homography(path: str) -> np.ndarray:
    """The ``(3, 3)`` float64 homography of an Oxford ``H1to<k>p`` text file or of an OpenCV
    FileStorage ``.xml`` file holding one 3x3 matrix.

    Raises:
        InvalidInputError: unreadable, not nine finite numbers, or singular (the message names the file).
    """
    try:
        if path.endswith(".xml"):
            data = [node.text for node in ET.parse(path).getroot().iter("data")]
            if len(data) != 1:
                raise ValueError(f"{len(data)} matrices in the file, expected one")
            values = np.array(data[0].split(), dtype=np.float64)
        else:
            with open(path) as f:
                values = np.array(f.read().split(), dtype=np.float64)
    except (OSError, ValueError, ET.ParseError) as exc:
        raise InvalidInputError(f"cannot read the homography {path!r}: {exc}") from exc
    if values.shape != (9,) or not np.isfinite(values).all():
        raise InvalidInputError(f"the homography {path!r} must hold 9 finite numbers (3 rows of 3), got {values.size}")
    H = values.reshape(3, 3)
    if abs(np.linalg.det(H)) < 1e-12 * max(np.abs(H).max(), 1e-300) ** 3:
        raise InvalidInputError(f"the homography {path!r} is singular")
    return H


def homography_labels(kpts0: np.ndarray, kpts1: np.ndarray, H: np.ndarray, tolerance: float = 3.0):
    """``(truth, err)``: matches whose transfer error ``|pi(H x0) - x1|`` (px, image 1) is below
    ``tolerance``, and that error (inf where ``H x0`` is at infinity)."""
    x = np.concatenate([np.asarray(kpts0, np.float64), np.ones((len(kpts0), 1))], 1) @ H.T
    w = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(x[:, :2] / w[:, None] - np.asarray(kpts1, np.float64), axis=1)
    err = np.where(np.abs(w) > 1e-12, err, np.inf)
    return err < tolerance, err


def oxford_items(root: str, *, num_features: int = 4000, ratio: float = 0.8, sift: str = "kornia",
                 tolerance: float = 3.0, with_images: bool = True) -> list[PairItem]:
    """The pairs of an Oxford sequence folder as ``(name, read)`` items (see the module doc).

    Raises:
        InvalidInputError: a missing folder, no reference image ``<stem>1.<ext>``, two reference
            images, or no pair (no ``H1to<k>p`` with its image).
    """
    check_positive("tolerance", tolerance)
    if not os.path.isdir(root):
        raise InvalidInputError(f"dataset folder {root!r} does not exist")
    images, homographies = {}, {}
    for name in sorted(os.listdir(root)):
        m = _IMAGE.match(name)
        if m:
            images.setdefault(int(m["index"]), []).append((m["stem"], name))
        h = _HOMOGRAPHY.match(name)
        if h:
            k = int(h["index"])
            if k not in homographies or h["xml"] is None:  # the original's text file first
                homographies[k] = name
    refs = images.get(1, [])
    if len(refs) != 1:
        found = ", ".join(n for _, n in refs) or "none"
        raise InvalidInputError(f"{root!r} must hold one reference image <stem>1.<png|ppm|pgm|jpg> "
                                f"(Oxford affine-covariant layout), found {found}")
    stem, ref = refs[0]
    items = []
    for k in sorted(homographies):
        match = [n for s, n in images.get(k, []) if s == stem]
        if match:
            items.append((f"{stem}1-{k}", lambda k=k, n=match[0]: _oxford_pair(
                root, stem, ref, n, homographies[k], k, num_features, ratio, sift, tolerance, with_images)))
    if not items:
        raise InvalidInputError(f"{root!r} holds no pair: no H1to<k>p file with its image {stem}<k>.<ext>")
    return items


def load_oxford(root: str, **kwargs) -> Iterator[LabelledPair]:
    """The labelled pairs of an Oxford sequence folder (:func:`oxford_items`' options)."""
    for _, read in oxford_items(root, **kwargs):
        yield read()


def _oxford_pair(root, stem, ref, other, h_file, k, num_features, ratio, sift, tolerance, with_images) -> LabelledPair:
    where = f"Oxford pair {stem}1-{k}"
    H = read_homography(os.path.join(root, h_file))
    image0 = read_pair_image(os.path.join(root, ref), where)
    image1 = read_pair_image(os.path.join(root, other), where)
    sm = sift_matches(image0, image1, num_features=num_features, ratio=ratio, backend=sift)
    truth, err = homography_labels(sm.kpts0, sm.kpts1, H, tolerance)
    meta = {"H": H, "label_tolerance": float(tolerance), "sift": sm.meta(),
            "median_true_error": float(np.median(err[truth])) if truth.any() else float("nan")}
    return LabelledPair(f"{stem}1-{k}", sm.kpts0, sm.kpts1, truth, image0 if with_images else None,
                        image1 if with_images else None, meta=meta)
