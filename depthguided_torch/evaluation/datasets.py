"""Datasets of labelled image pairs for evaluation.

Every loader yields :class:`LabelledPair` objects: putative matches ``kpts0, kpts1 (N, 2)``
(pixel convention of :mod:`depthguided_torch.core.geometry`), their true/false labels, and where the
dataset has them the images and depth maps.

- ``middlebury``: scikit-image's Middlebury 2014 Motorcycle stereo pair (real, dense ground-truth
  disparity). The project computes SIFT matches and labels them by disparity: true iff
  ``|(xL - xR) - d(xL)| < 2`` px and ``|yL - yR| < 2`` px; matches with unknown disparity are left
  out. Depth up to scale is ``1 / (d + doffs)``.
  With ``depth_noise=S`` the ground-truth depth is degraded by
  :func:`~depthguided_torch.evaluation.synthetic.simulate_monocular_depth` at strength ``S``.
- ``synthetic[:N]``: ``N`` (default 20) rendered urban UAV pairs of :mod:`depthguided_torch.evaluation.synthetic`
  (seeds ``0 .. N-1``), kornia-SIFT matches, labels from
  :func:`~depthguided_torch.evaluation.synthetic.label_matches`, exact depth (or simulated monocular depth).
- ``synthetic-hard[:N[@SEED]]``: ``N`` (default 20) hard urban pairs of
  :mod:`depthguided_torch.evaluation.synthetic_hard` (repetitive facades and road markings, oblique
  and nadir views, wide baselines, occlusion; seeds ``SEED .. SEED + N - 1``, default SEED 0),
  matched and labelled as ``synthetic``.
- ``suird:DIR``: SUIRD v2.2 UAV pairs (``labels/<pair>.npz`` with ``pts1, pts2, label``).
- ``adelaide:DIR``: AdelaideRMF (``<pair>_pts.txt`` lines ``x1 y1 1 x2 y2 1 label``, label > 0 true).
  SUIRD and AdelaideRMF have no depth; ``depth_dir`` supplies maps ``<pair>_0.<ext>`` and
  ``<pair>_1.<ext>`` (see :func:`load_depth_dir`).
- ``oxford:DIR``: an Oxford affine-covariant sequence (a planar scene, ground-truth homographies
  from image 1; :mod:`depthguided_torch.evaluation.oxford`), kornia-SIFT matches labelled by
  their transfer error (3 px), no depth.
- ``pairs:FILE.json``: a generic MegaDepth-like list of pairs with images, depth maps, intrinsics and
  relative pose; labels from reprojection with depth, or the Sampson distance (see :func:`load_pairs`).

:func:`load_dataset` takes the CLI spec string of any of these. Each loader reads its pairs one by
one; with ``load_dataset(..., on_error=fn)`` a pair that cannot be read (corrupt label or matches
file, unreadable image or depth map, bad entry of a pairs file) is reported to ``fn`` and left out,
instead of stopping the whole dataset (the ``--keep-going`` of ``depthguided eval``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np

from ..core.check import InvalidInputError

__all__ = [
    "LabelledPair",
    "StereoPair",
    "MOTORCYCLE_DOFFS",
    "load_motorcycle",
    "warp_disparity_to_right",
    "disparity_labels",
    "disparity_to_depth",
    "motorcycle_pair",
    "load_suird",
    "load_adelaide",
    "SiftMatches",
    "sift_matches",
    "with_monocular_depth",
    "load_depth_dir",
    "load_synthetic",
    "load_synthetic_hard",
    "label_by_pose",
    "load_pairs",
    "parse_dataset_spec",
    "load_dataset",
]

#: one pair of a dataset before it is read: its name and a function that reads it.
PairItem = Tuple[str, Callable[[], "LabelledPair"]]

#: ``doffs`` of the down-sampled Motorcycle pair (principal point dx, from scikit-image's docstring).
MOTORCYCLE_DOFFS = 31.086


@dataclass
class LabelledPair:
    """One image pair with labelled putative matches.

    Attributes:
        name: pair name.
        kpts0, kpts1: ``(N, 2)`` float32 matched coordinates.
        truth: ``(N,)`` bool labels.
        image0, image1: ``(H, W, 3)`` uint8 images, or None.
        depth0, depth1: ``(H, W)`` float32 depth-like maps (NaN invalid), or None.
        meta: anything else (calibration, sizes, plane labels).
    """

    name: str
    kpts0: np.ndarray
    kpts1: np.ndarray
    truth: np.ndarray
    image0: Optional[np.ndarray] = None
    image1: Optional[np.ndarray] = None
    depth0: Optional[np.ndarray] = None
    depth1: Optional[np.ndarray] = None
    meta: Dict[str, object] = field(default_factory=dict)


@dataclass
class StereoPair:
    """A rectified stereo pair with left disparity and the right disparity warped from it."""

    image0: np.ndarray
    image1: np.ndarray
    disparity0: np.ndarray
    disparity1: np.ndarray
    doffs: float


def _need_skimage():
    try:
        import skimage.data  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("the Motorcycle pair needs scikit-image: pip install 'depthguided_torch[demo]'") from exc
    return skimage.data


def warp_disparity_to_right(disparity0: np.ndarray) -> np.ndarray:
    """Forward-warp a left disparity map to the right view (``x_R = x_L - d``), nearest pixel,
    keeping the largest disparity (the nearest surface) where several land; holes are NaN."""
    H, W = disparity0.shape
    ok = np.isfinite(disparity0) & (disparity0 > 0)
    ys, xs = np.nonzero(ok)
    d = disparity0[ys, xs].astype(np.float64)
    xr = np.round(xs - d).astype(np.int64)
    keep = (xr >= 0) & (xr < W)
    out = np.full(H * W, -np.inf)
    np.maximum.at(out, ys[keep] * W + xr[keep], d[keep])
    out = out.reshape(H, W)
    out[~np.isfinite(out)] = np.nan
    return out.astype(np.float32)


@lru_cache(maxsize=1)
def load_motorcycle() -> StereoPair:
    """The Middlebury Motorcycle pair shipped by scikit-image (no download)."""
    data = _need_skimage()
    left, right, disp = data.stereo_motorcycle()
    disp = np.asarray(disp, dtype=np.float32).copy()
    disp[~np.isfinite(disp) | (disp <= 0)] = np.nan
    return StereoPair(np.ascontiguousarray(left), np.ascontiguousarray(right), disp, warp_disparity_to_right(disp), MOTORCYCLE_DOFFS)


def disparity_to_depth(disparity: np.ndarray, doffs: float = MOTORCYCLE_DOFFS, kind: str = "inverse") -> np.ndarray:
    """Depth-like map from disparity: ``"inverse"`` gives depth up to scale ``1 / (d + doffs)``,
    ``"disparity"`` the disparity itself (the paper's recipe only needs an ordering)."""
    if kind == "inverse":
        return (1.0 / (disparity + doffs)).astype(np.float32)
    if kind == "disparity":
        return disparity.astype(np.float32)
    raise InvalidInputError(f"kind must be 'inverse' or 'disparity', got {kind!r}")


def disparity_labels(kpts0: np.ndarray, kpts1: np.ndarray, disparity0: np.ndarray, tol: float = 2.0):
    """Ground truth of rectified-stereo matches from the left disparity (nearest pixel).

    Returns:
        truth ``(N,)`` bool and known ``(N,)`` bool (disparity defined at the left keypoint).
    """
    H, W = disparity0.shape
    xi = np.clip(np.round(kpts0[:, 0]).astype(int), 0, W - 1)
    yi = np.clip(np.round(kpts0[:, 1]).astype(int), 0, H - 1)
    d = disparity0[yi, xi]
    known = np.isfinite(d)
    truth = known & (np.abs((kpts0[:, 0] - kpts1[:, 0]) - np.nan_to_num(d)) < tol) & (np.abs(kpts0[:, 1] - kpts1[:, 1]) < tol)
    return truth, known


@lru_cache(maxsize=4)
def _motorcycle_matches(num_features: int, ratio: float) -> "SiftMatches":
    pair = load_motorcycle()
    return sift_matches(pair.image0, pair.image1, num_features=num_features, ratio=ratio)


def motorcycle_pair(num_features: int = 4000, ratio: float = 0.8, depth: str = "inverse",
                    depth_noise: Optional[float] = None) -> LabelledPair:
    """The Motorcycle pair with kornia-SIFT putative matches labelled by disparity.

    Matches with unknown disparity are left out. ``depth``: ``"inverse"`` (``1 / (d + doffs)``)
    or ``"disparity"``; the right map is the left disparity warped to the right view.
    ``depth_noise``: None for the ground-truth depth, or a strength ``S >= 0`` of simulated
    monocular depth (:func:`with_monocular_depth`, seeds 0 and 1 for the two views); the labels
    always come from the ground-truth disparity. ``meta["sift"]`` holds the keypoint orientations,
    scales and ratios of the matches (for AdaLAM).
    """
    pair = load_motorcycle()
    sm = _motorcycle_matches(num_features, ratio)
    k0, k1 = sm.kpts0, sm.kpts1
    truth, known = disparity_labels(k0, k1, pair.disparity0)
    out = LabelledPair(
        name="motorcycle",
        kpts0=k0[known],
        kpts1=k1[known],
        truth=truth[known],
        image0=pair.image0,
        image1=pair.image1,
        depth0=disparity_to_depth(pair.disparity0, pair.doffs, depth),
        depth1=disparity_to_depth(pair.disparity1, pair.doffs, depth),
        meta={"doffs": pair.doffs, "depth": depth, "left_out_unknown": int((~known).sum()),
              "sift": sm.subset(known).meta()},
    )
    return out if depth_noise is None else with_monocular_depth(out, depth_noise, seed=0)


def _read_image(path: str) -> np.ndarray:
    try:
        from PIL import Image
    except ImportError as exc:  # pragma: no cover
        raise ImportError("reading images needs Pillow: pip install 'depthguided_torch[demo]'") from exc
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _resize(image: np.ndarray, wh) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize(tuple(int(v) for v in wh), Image.BILINEAR))


def _check_dir(root: str, probe: str) -> None:
    if not os.path.isdir(root):
        raise InvalidInputError(f"dataset folder {root!r} does not exist")
    if not os.path.exists(os.path.join(root, probe)):
        raise InvalidInputError(f"{root!r} does not look like the expected dataset (no {probe})")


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
    for _, read in _suird_items(root, with_images, depth_dir):
        yield read()


def _suird_items(root: str, with_images: bool = False, depth_dir: Optional[str] = None) -> List[PairItem]:
    """The SUIRD pairs of ``root`` as ``(name, read)`` items (:data:`PairItem`)."""
    _check_dir(root, "labels")
    if depth_dir is not None:
        _check_depth_dir(depth_dir)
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
        pair.image0 = _resize(read_pair_image(os.path.join(root, imgs["l"]["file"]), where), wh)
        pair.image1 = _resize(read_pair_image(os.path.join(root, imgs["r"]["file"]), where), wh)
    if depth_dir is not None:
        pair.depth0, pair.depth1 = load_depth_dir(depth_dir, name, (wh, wh), extra_stems=(f"{name}_l", f"{name}_r"))
    return pair


def _image_wh(path: str):
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def load_adelaide(root: str, with_images: bool = False, depth_dir: Optional[str] = None) -> Iterator[LabelledPair]:
    """AdelaideRMF pairs: supplied putative SIFT matches, label > 0 = true (on plane ``label``).

    With ``depth_dir``, each pair's depth maps are read from it (:func:`load_depth_dir`; stems
    ``<pair>_0`` / ``<pair>_1``, or the image stems ``<pair>A`` / ``<pair>B``) and resized
    (nearest) to the images' sizes.

    Raises:
        InvalidInputError: a missing folder, no ``<pair>_pts.txt`` file, or (when its pair is read)
            an unreadable or malformed points file (the message names it).
    """
    for _, read in _adelaide_items(root, with_images, depth_dir):
        yield read()


def _adelaide_items(root: str, with_images: bool = False, depth_dir: Optional[str] = None) -> List[PairItem]:
    """The AdelaideRMF pairs of ``root`` as ``(name, read)`` items (:data:`PairItem`)."""
    _check_dir(root, ".")
    if depth_dir is not None:
        _check_depth_dir(depth_dir)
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
        whs = tuple(_image_wh(os.path.join(root, f"{name}{v}.png")) for v in "AB")
        pair.depth0, pair.depth1 = load_depth_dir(depth_dir, name, whs, extra_stems=(f"{name}A", f"{name}B"))
    return pair


# ----------------------------------------------------------------------------- depth maps
def _check_depth_dir(depth_dir: str) -> None:
    if not isinstance(depth_dir, str) or not os.path.isdir(depth_dir):
        raise InvalidInputError(f"depth_dir (--depth-dir) must be an existing folder, got {depth_dir!r}")


def _resize_nearest(depth: np.ndarray, wh) -> np.ndarray:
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
            d = _resize_nearest(d, frame_whs[view])
        out.append(np.ascontiguousarray(d, dtype=np.float32))
    return out[0], out[1]


def with_monocular_depth(pair: LabelledPair, strength: float, seed: int = 0) -> LabelledPair:
    """A copy of ``pair`` whose depth maps are degraded like monocular depth predictions.

    Each map goes through :func:`depthguided_torch.evaluation.synthetic.simulate_monocular_depth` at
    ``strength`` (seeds ``2 * seed`` and ``2 * seed + 1`` for the two views, so the two images get
    independent errors, as a network run on each image would). Labels and matches are unchanged.

    Raises:
        InvalidInputError: the pair has no depth maps, or a bad strength.
    """
    from dataclasses import replace

    from .synthetic import simulate_monocular_depth

    if pair.depth0 is None or pair.depth1 is None:
        raise InvalidInputError(f"depth noise needs depth maps, but pair {pair.name!r} has none (give --depth-dir)")
    d0 = simulate_monocular_depth(pair.depth0, strength, seed=2 * seed)
    d1 = simulate_monocular_depth(pair.depth1, strength, seed=2 * seed + 1)
    return replace(pair, depth0=d0, depth1=d1, meta={**pair.meta, "depth_noise": float(strength)})


# ----------------------------------------------------------------------------- SIFT matches
@dataclass
class SiftMatches:
    """Putative SIFT matches with what AdaLAM needs about their keypoints.

    Shapes (``N`` matches): ``kpts0, kpts1 (N, 2)`` float32; ``orientation0, orientation1 (N,)``
    degrees; ``scale0, scale1 (N,)`` keypoint scales in pixels; ``ratio (N,)`` the ratio-test value
    (first / second nearest descriptor distance; the larger of both directions for mutual matches);
    ``hw0, hw1`` the image sizes ``(H, W)``; ``backend`` ``"kornia"`` or ``"opencv"``.
    """

    kpts0: np.ndarray
    kpts1: np.ndarray
    orientation0: np.ndarray
    orientation1: np.ndarray
    scale0: np.ndarray
    scale1: np.ndarray
    ratio: np.ndarray
    hw0: tuple
    hw1: tuple
    backend: str

    def subset(self, keep: np.ndarray) -> "SiftMatches":
        """The matches where ``keep`` (``(N,)`` bool) is True."""
        f = lambda a: a[keep]
        return SiftMatches(f(self.kpts0), f(self.kpts1), f(self.orientation0), f(self.orientation1), f(self.scale0),
                           f(self.scale1), f(self.ratio), self.hw0, self.hw1, self.backend)

    def meta(self) -> dict:
        """The keypoint attributes as the ``meta["sift"]`` dict of a :class:`LabelledPair`."""
        return {"orientation0": self.orientation0, "orientation1": self.orientation1, "scale0": self.scale0,
                "scale1": self.scale1, "ratio": self.ratio, "hw0": self.hw0, "hw1": self.hw1, "backend": self.backend}


def _as_float_image(image: np.ndarray, name: str) -> np.ndarray:
    """``(H, W, 3)`` or ``(H, W)`` uint8 / float image -> ``(H, W, 3)`` float32 in [0, 1]."""
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise InvalidInputError(f"{name} must be an (H, W, 3) or (H, W) image, got array of shape {a.shape}")
    a = a[..., :3] if a.shape[2] != 1 else np.repeat(a, 3, axis=2)
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    return np.clip(a, 0.0, 1.0)


def _kornia_sift(image0, image1, num_features: int, ratio: float) -> SiftMatches:
    """kornia SIFT with the settings of :func:`depthguided_torch.matching.features.extract_features`
    (``SIFTFeatureScaleSpace``, pyramid descriptors, RootSIFT, oriented) and the project's mutual
    ratio-test matching: the same matches as :func:`~depthguided_torch.matching.features.extract_and_match`,
    plus the LAF orientations and scales."""
    import kornia
    import torch

    from ..matching.features import match_descriptors

    def detect(img):
        t = torch.from_numpy(img).permute(2, 0, 1)[None].contiguous()
        gray = kornia.color.rgb_to_grayscale(t).contiguous()
        module = kornia.feature.SIFTFeatureScaleSpace(num_features, upright=False, rootsift=True,
                                                      descriptor_backend="pyramid").eval()
        with torch.no_grad():
            lafs, _, desc = module(gray)
            centre = kornia.feature.get_laf_center(lafs).float()
            ok = kornia.feature.laf_is_filled(lafs) & torch.isfinite(centre).all(-1)
            ori = kornia.feature.get_laf_orientation(lafs)[..., 0].float()
            scale = kornia.feature.get_laf_scale(lafs)[..., 0, 0].float()
        order = torch.argsort((~ok[0]).to(torch.int8), stable=True)[: int(ok[0].sum())]
        return centre[0, order], desc[0, order].float(), ori[0, order], scale[0, order]

    k0, d0, o0, s0 = detect(image0)
    k1, d1, o1, s1 = detect(image1)
    m = match_descriptors(d0[None], d1[None], ratio=ratio, mutual=True)
    i0 = torch.nonzero(m.matches0[0] >= 0)[:, 0]
    i1 = m.matches0[0, i0]
    r = (1.0 - m.scores[0, i0]).numpy()
    return SiftMatches(k0[i0].numpy(), k1[i1].numpy(), o0[i0].numpy(), o1[i1].numpy(), s0[i0].numpy(), s1[i1].numpy(),
                       r.astype(np.float32), tuple(image0.shape[:2]), tuple(image1.shape[:2]), "kornia")


def _opencv_sift(image0, image1, num_features: int, ratio: float) -> SiftMatches:
    """OpenCV SIFT (``cv2.SIFT_create(num_features)``) with a mutual ratio test (both directions)."""
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover
        raise ImportError("OpenCV SIFT needs opencv: pip install 'depthguided_torch[eval]'") from exc

    def detect(img):
        gray = cv2.cvtColor((img * 255).round().astype(np.uint8), cv2.COLOR_RGB2GRAY)
        kp, desc = cv2.SIFT_create(num_features).detectAndCompute(gray, None)
        pts = np.array([k.pt for k in kp], np.float32).reshape(-1, 2)
        return pts, desc, np.array([k.angle for k in kp], np.float32), np.array([k.size / 2 for k in kp], np.float32)

    k0, d0, o0, s0 = detect(image0)
    k1, d1, o1, s1 = detect(image1)
    empty = np.zeros(0, np.float32)
    if len(k0) < 2 or len(k1) < 2:
        return SiftMatches(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), empty, empty, empty, empty, empty,
                           tuple(image0.shape[:2]), tuple(image1.shape[:2]), "opencv")
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(d0, d1, k=2)
    bwd = bf.knnMatch(d1, d0, k=2)
    r01 = np.array([a.distance / max(b.distance, 1e-12) for a, b in fwd])
    n01 = np.array([a.trainIdx for a, _ in fwd])
    r10 = np.array([a.distance / max(b.distance, 1e-12) for a, b in bwd])
    n10 = np.array([a.trainIdx for a, _ in bwd])
    i0 = np.arange(len(k0))
    keep = (n10[n01] == i0) & (r01 <= ratio) & (r10[n01] <= ratio)
    i0, i1 = i0[keep], n01[keep]
    r = np.maximum(r01[i0], r10[i1]).astype(np.float32)
    return SiftMatches(k0[i0], k1[i1], o0[i0], o1[i1], s0[i0], s1[i1], r, tuple(image0.shape[:2]),
                       tuple(image1.shape[:2]), "opencv")


def sift_matches(image0: np.ndarray, image1: np.ndarray, num_features: int = 4000, ratio: float = 0.8,
                 backend: str = "kornia") -> SiftMatches:
    """Putative SIFT matches of two images (mutual nearest neighbours passing the ratio test).

    Args:
        image0, image1: ``(H, W, 3)`` uint8 or float in [0, 1] (or ``(H, W)`` grey).
        num_features: keypoints per image at most.
        ratio: ratio-test threshold.
        backend: ``"kornia"`` (the project's SIFT; the same matches as
            :func:`depthguided_torch.matching.features.extract_and_match`) or ``"opencv"`` (``cv2.SIFT``,
            about 10x faster on CPU).

    Returns:
        :class:`SiftMatches`.
    """
    from ..core.check import check_choice, check_positive

    check_choice("sift backend", backend, ("kornia", "opencv"))
    check_positive("num_features", num_features, integer=True)
    im0, im1 = _as_float_image(image0, "image0"), _as_float_image(image1, "image1")
    fn = _kornia_sift if backend == "kornia" else _opencv_sift
    return fn(im0, im1, num_features, float(ratio))


# ----------------------------------------------------------------------------- synthetic
def _to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0.0, 1.0) * 255.0).round().astype(np.uint8)


def load_synthetic(num_pairs: int = 20, *, first_seed: int = 0, size=(800, 600), num_features: int = 4000,
                   ratio: float = 0.8, sift: str = "kornia", depth_noise: Optional[float] = None,
                   label_threshold: float = 3.0) -> Iterator[LabelledPair]:
    """Synthetic urban UAV pairs (:func:`depthguided_torch.evaluation.synthetic.render_pair`, seeds
    ``first_seed .. first_seed + num_pairs - 1``) with SIFT matches and exact labels.

    Matches: :func:`sift_matches` (kornia SIFT by default) on the rendered images. Labels:
    :func:`depthguided_torch.evaluation.synthetic.label_matches` (exact ray-cast depth, visibility check,
    reprojection within ``label_threshold`` px). Depth: the exact maps, or with ``depth_noise=S``
    simulated monocular depth (:func:`with_monocular_depth`, seeds from the pair's seed).

    Yields:
        :class:`LabelledPair` with ``(H, W, 3)`` uint8 images, ``(H, W)`` float32 depth (NaN = sky),
        ``meta`` with the seed, the cameras ``K0 R0 t0 K1 R1 t1``, the survey ``info`` and ``sift``.
    """
    for _, read in _synthetic_items(num_pairs, first_seed=first_seed, size=size, num_features=num_features, ratio=ratio,
                                    sift=sift, depth_noise=depth_noise, label_threshold=label_threshold):
        yield read()


def _synthetic_name(seed: int, hard: bool) -> str:
    return f"hard_{seed:04d}" if hard else f"urban_{seed:03d}"


def _synthetic_items(num_pairs: int = 20, *, first_seed: int = 0, hard: bool = False, **kwargs) -> List[PairItem]:
    """The synthetic pairs as ``(name, read)`` items (:data:`PairItem`); ``kwargs`` as :func:`load_synthetic`;
    ``hard``: the scenes of :mod:`~depthguided_torch.evaluation.synthetic_hard`."""
    from ..core.check import check_positive

    check_positive("num_pairs", num_pairs, integer=True)
    check_positive("first_seed", first_seed, integer=True, allow_zero=True)
    seeds = range(first_seed, first_seed + num_pairs)
    return [(_synthetic_name(seed, hard), lambda seed=seed: _synthetic_pair(seed, hard=hard, **kwargs)) for seed in seeds]


def load_synthetic_hard(num_pairs: int = 20, *, first_seed: int = 0, size=(800, 600), num_features: int = 4000,
                        ratio: float = 0.8, sift: str = "kornia", depth_noise: float | None = None,
                        label_threshold: float = 3.0) -> Iterator[LabelledPair]:
    """Hard synthetic urban UAV pairs (:func:`depthguided_torch.evaluation.synthetic_hard.render_hard_pair`,
    seeds ``first_seed .. first_seed + num_pairs - 1``), matched and labelled as :func:`load_synthetic`.

    Pair names are ``hard_<seed>``; ``meta`` as :func:`load_synthetic` (``info`` holds the survey
    mode, altitudes, obliques, overlap, uniqueness).
    """
    for _, read in _synthetic_items(num_pairs, first_seed=first_seed, hard=True, size=size, num_features=num_features,
                                    ratio=ratio, sift=sift, depth_noise=depth_noise, label_threshold=label_threshold):
        yield read()


def _synthetic_pair(seed: int, *, hard: bool = False, size=(800, 600), num_features: int = 4000, ratio: float = 0.8,
                    sift: str = "kornia", depth_noise: Optional[float] = None, label_threshold: float = 3.0) -> LabelledPair:
    from .synthetic import label_matches, render_pair

    if hard:
        from .synthetic_hard import render_hard_pair

        sp = render_hard_pair(seed, size=size)
    else:
        sp = render_pair(seed, size=size)
    sm = sift_matches(sp.image0, sp.image1, num_features=num_features, ratio=ratio, backend=sift)
    truth = label_matches(sp, sm.kpts0, sm.kpts1, threshold=label_threshold) if len(sm.kpts0) else np.zeros(0, bool)
    pair = LabelledPair(
        name=_synthetic_name(seed, hard),
        kpts0=sm.kpts0,
        kpts1=sm.kpts1,
        truth=truth,
        image0=_to_uint8(sp.image0),
        image1=_to_uint8(sp.image1),
        depth0=sp.depth0,
        depth1=sp.depth1,
        meta={"seed": seed, "K0": sp.K0, "R0": sp.R0, "t0": sp.t0, "K1": sp.K1, "R1": sp.R1, "t1": sp.t1,
              "info": dict(sp.info), "sift": sm.meta()},
    )
    return pair if depth_noise is None else with_monocular_depth(pair, depth_noise, seed=seed)


# ----------------------------------------------------------------------------- posed pairs
def _matrix(entry: dict, key: str, shapes, where: str) -> np.ndarray:
    a = np.asarray(entry[key], dtype=np.float64)
    if a.shape not in shapes or not np.isfinite(a).all():
        raise InvalidInputError(f"{where}: {key!r} must be a finite matrix of shape {' or '.join(map(str, shapes))}, got {a.shape}")
    return a


def _relative_pose(entry: dict, where: str):
    """``(R, t)`` with ``x_cam1 = R @ x_cam0 + t`` from ``T_0to1`` or ``pose0`` / ``pose1``."""
    if "T_0to1" in entry:
        T = _matrix(entry, "T_0to1", [(4, 4), (3, 4)], where)
    elif "pose0" in entry and "pose1" in entry:
        P0 = _matrix(entry, "pose0", [(4, 4)], where)
        P1 = _matrix(entry, "pose1", [(4, 4)], where)
        T = P1 @ np.linalg.inv(P0)
    else:
        raise InvalidInputError(f"{where}: give the relative pose as 'T_0to1' (4x4 or 3x4) or as 'pose0' and 'pose1' (4x4 world-to-camera)")
    return T[:3, :3], T[:3, 3]


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def sampson_distance(kpts0: np.ndarray, kpts1: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Sampson distance in pixels, ``sqrt((x1' F x0)^2 / (|F x0|_12^2 + |F' x1|_12^2))``, ``(N,)``."""
    x0 = np.c_[kpts0, np.ones(len(kpts0))]
    x1 = np.c_[kpts1, np.ones(len(kpts1))]
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.sum(x1 * Fx0, axis=1) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def _depth_at(depth: Optional[np.ndarray], pts: np.ndarray, edge_tolerance: float = 0.02) -> np.ndarray:
    """Depth at sub-pixel points ``(N, 2)``: bilinear where the 4 neighbouring pixels are valid and
    agree within ``edge_tolerance`` (relative), else the nearest pixel (so a point at a depth edge
    takes one surface's depth, never a blend); NaN off the map or on an invalid pixel."""
    out = np.full(len(pts), np.nan)
    if depth is None or not len(pts):
        return out
    d = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float64)
    H, W = d.shape
    x, y = pts[:, 0], pts[:, 1]
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(x) & np.isfinite(y) & (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5)
    x, y = np.clip(x[inside], 0, W - 1), np.clip(y[inside], 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(W - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(H - 2, 0))
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = x - x0, y - y0
    q = np.stack([d[y0, x0], d[y0, x1], d[y1, x0], d[y1, x1]], axis=1)
    with np.errstate(invalid="ignore"):
        agree = np.isfinite(q).all(1) & (q.max(1) <= q.min(1) * (1.0 + edge_tolerance))
    bil = q[:, 0] * (1 - fx) * (1 - fy) + q[:, 1] * fx * (1 - fy) + q[:, 2] * (1 - fx) * fy + q[:, 3] * fx * fy
    near = d[np.clip(np.floor(y + 0.5).astype(np.int64), 0, H - 1), np.clip(np.floor(x + 0.5).astype(np.int64), 0, W - 1)]
    out[inside] = np.where(agree, bil, near)
    return out


def _reproject(pts, z, Ka, Kb, R, t):
    """Points of image a with depth ``z`` into image b (``x_b = R x_a + t``): uv ``(N, 2)`` and depth in b."""
    rays = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(Ka).T
    X = (rays * z[:, None]) @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        p = X @ Kb.T
        return p[:, :2] / p[:, 2:3], X[:, 2]


def _depth_check(src, dst, d_src, d_dst, Ka, Kb, R, t, threshold, tol):
    """True matches among those with valid depth at ``src``: in front, within ``threshold`` px, and
    consistent with ``d_dst`` at the projection where that map is valid."""
    z = _depth_at(d_src, src)
    has = np.isfinite(z)
    uv, zb = _reproject(src, np.where(has, z, 1.0), Ka, Kb, R, t)
    seen = _depth_at(d_dst, np.where(np.isfinite(uv), uv, -1e6))
    with np.errstate(invalid="ignore"):
        close = np.linalg.norm(uv - dst, axis=1) < threshold
        consistent = ~np.isfinite(seen) | (np.abs(seen - zb) <= tol * zb)
        return has, has & (zb > 0) & close & consistent


def label_by_pose(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray,
                  depth0: Optional[np.ndarray] = None, depth1: Optional[np.ndarray] = None, threshold: float = 3.0,
                  depth_tolerance: float = 0.1):
    """Ground truth of matches from depth, intrinsics and relative pose (``x_cam1 = R x_cam0 + t``).

    Per match, the first rule that applies:

    1. depth0 is valid at ``kpts0`` (bilinear, or the nearest pixel at depth edges where the 4
       neighbours disagree by more than 2 %): true iff the back-projected
       point lies in front of camera 1, projects within ``threshold`` px of ``kpts1``, and, where
       depth1 is valid at the projection, agrees with it within ``depth_tolerance`` (relative; an
       occluded point fails);
    2. else depth1 is valid at ``kpts1``: the same test from image 1 to image 0;
    3. else (no depth at either end): true iff the Sampson distance to the epipolar geometry
       ``F = K1^-T [t]x R K0^-1`` is below ``threshold`` px.

    Depth must be metric in the units of ``t`` (as MegaDepth's), along each optical axis.

    Returns:
        truth ``(N,)`` bool and source ``(N,)`` int8: 0 = depth0, 1 = depth1, 2 = Sampson.
    """
    k0, k1 = np.asarray(kpts0, np.float64), np.asarray(kpts1, np.float64)
    Rinv, tinv = R.T, -R.T @ t
    has0, ok0 = _depth_check(k0, k1, depth0, depth1, K0, K1, R, t, threshold, depth_tolerance)
    has1, ok1 = _depth_check(k1, k0, depth1, depth0, K1, K0, Rinv, tinv, threshold, depth_tolerance)
    F = np.linalg.inv(K1).T @ _skew(t) @ R @ np.linalg.inv(K0)
    ok2 = sampson_distance(k0, k1, F) < threshold if len(k0) else np.zeros(0, bool)
    source = np.where(has0, 0, np.where(has1, 1, 2)).astype(np.int8)
    truth = np.where(has0, ok0, np.where(has1, ok1, ok2))
    return truth.astype(bool), source


def _pair_path(base: str, entry: dict, key: str, where: str) -> Optional[str]:
    if entry.get(key) is None:
        return None
    path = os.path.join(base, str(entry[key]))
    if not os.path.isfile(path):
        raise InvalidInputError(f"{where}: {key} file {path!r} does not exist")
    return path


def _read_matches_npz(path: str, where: str):
    try:
        z = np.load(path)
    except Exception as exc:  # corrupt, truncated or not an npz
        raise InvalidInputError(f"{where}: cannot read matches file {path!r}: {exc}") from exc
    if not hasattr(z, "files"):
        raise InvalidInputError(f"{where}: matches file {path!r} must be an .npz with arrays 'kpts0' and 'kpts1'")
    with z:
        if "kpts0" not in z or "kpts1" not in z:
            raise InvalidInputError(f"{where}: matches file {path!r} must hold arrays 'kpts0' and 'kpts1', found {sorted(z.files)}")
        k0, k1 = np.asarray(z["kpts0"], np.float32), np.asarray(z["kpts1"], np.float32)
    if k0.ndim != 2 or k0.shape[1:] != (2,) or k0.shape != k1.shape or not (np.isfinite(k0).all() and np.isfinite(k1).all()):
        raise InvalidInputError(f"{where}: matches file {path!r}: kpts0 and kpts1 must be finite (N, 2) arrays, got {k0.shape} and {k1.shape}")
    return k0, k1


def read_pair_image(path: str, where: str) -> np.ndarray:
    """The RGB image at ``path``; an unreadable one is an :class:`InvalidInputError` naming ``where``."""
    try:
        return _read_image(path)
    except OSError as exc:  # unreadable or not an image
        raise InvalidInputError(f"{where}: cannot read image {path!r}: {exc}") from exc


def _read_pair_depth(path: Optional[str], image: Optional[np.ndarray]) -> Optional[np.ndarray]:
    if path is None:
        return None
    from ..depth.files import load_depth

    d = load_depth(path).numpy()
    return d if image is None else np.ascontiguousarray(_resize_nearest(d, (image.shape[1], image.shape[0])))


def load_pairs(path: str, *, num_features: int = 4000, ratio: float = 0.8, sift: str = "kornia",
               label_threshold: float = 3.0, depth_tolerance: float = 0.1) -> Iterator[LabelledPair]:
    """Posed image pairs from a JSON file (MegaDepth-like), labelled by reprojection.

    Format (paths relative to the JSON file's folder; optional keys in brackets)::

        {"pairs": [
          {"name": "0015_a_b",                         # [default "pair_<index>"]
           "image0": "images/a.jpg", "image1": "images/b.jpg",   # [needed without "matches"]
           "depth0": "depth/a.h5",   "depth1": "depth/b.h5",     # [any load_depth format]
           "K0": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "K1": [[...]],
           "T_0to1": [[r, r, r, tx], [r, r, r, ty], [r, r, r, tz], [0, 0, 0, 1]],
                   # or "pose0", "pose1": 4x4 world-to-camera (T_0to1 = pose1 @ inv(pose0))
           "matches": "matches/0015_a_b.npz"}           # [npz with kpts0, kpts1 (N, 2)]
        ]}

    A bare list of pair objects is accepted too. Conventions: pixel centres at integer
    coordinates; ``x_cam1 = R x_cam0 + t``; depth along the optical axis in the units of ``t``
    (NaN, 0 or negative = unknown); depth maps of another size than their image are resized
    (nearest) to it. Matches: the ``matches`` file when given, else :func:`sift_matches` on the
    images. Labels: :func:`label_by_pose` (reprojection error < ``label_threshold`` with a
    relative depth-consistency check of ``depth_tolerance``, Sampson distance where depth is
    missing); ``meta["label_source"]`` says which rule labelled each match.

    Raises:
        InvalidInputError: unreadable JSON, a missing key or file, a malformed matrix.
    """
    for _, read in _pairs_items(path, num_features=num_features, ratio=ratio, sift=sift,
                                label_threshold=label_threshold, depth_tolerance=depth_tolerance):
        yield read()


def _pairs_items(path: str, **kwargs) -> List[PairItem]:
    """The entries of a pairs file as ``(name, read)`` items (:data:`PairItem`); ``kwargs`` as :func:`load_pairs`."""
    if not isinstance(path, str) or not os.path.isfile(path):
        raise InvalidInputError(f"pairs file (pairs:FILE) {path!r} does not exist")
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"pairs file {path!r} is not readable JSON: {exc}") from exc
    entries = doc.get("pairs") if isinstance(doc, dict) else doc
    if not isinstance(entries, list) or not entries:
        raise InvalidInputError(f"pairs file {path!r} must hold a non-empty list 'pairs' of pair objects")
    name = lambda i, e: str(e.get("name", f"pair_{i}")) if isinstance(e, dict) else f"pair_{i}"
    return [(name(i, e), lambda i=i, e=e: _posed_pair(path, i, e, **kwargs)) for i, e in enumerate(entries)]


def _posed_pair(path: str, i: int, entry, *, num_features: int = 4000, ratio: float = 0.8, sift: str = "kornia",
                label_threshold: float = 3.0, depth_tolerance: float = 0.1) -> LabelledPair:
    """Entry ``i`` of the pairs file ``path`` (see :func:`load_pairs`)."""
    base = os.path.dirname(os.path.abspath(path))
    where = f"{path} pair {i}"
    if not isinstance(entry, dict):
        raise InvalidInputError(f"{where} must be an object, got {type(entry).__name__}")
    for key in ("K0", "K1"):
        if key not in entry:
            raise InvalidInputError(f"{where}: missing {key!r} (3x3 intrinsics)")
    K0, K1 = _matrix(entry, "K0", [(3, 3)], where), _matrix(entry, "K1", [(3, 3)], where)
    R, t = _relative_pose(entry, where)
    p_im0, p_im1 = _pair_path(base, entry, "image0", where), _pair_path(base, entry, "image1", where)
    im0 = read_pair_image(p_im0, where) if p_im0 else None
    im1 = read_pair_image(p_im1, where) if p_im1 else None
    d0 = _read_pair_depth(_pair_path(base, entry, "depth0", where), im0)
    d1 = _read_pair_depth(_pair_path(base, entry, "depth1", where), im1)
    if (d0 is None) != (d1 is None):
        raise InvalidInputError(f"{where}: give both depth0 and depth1 or neither")
    meta = {"K0": K0, "K1": K1, "R": R, "t": t}
    p_m = _pair_path(base, entry, "matches", where)
    if p_m is not None:
        k0, k1 = _read_matches_npz(p_m, where)
    elif im0 is not None and im1 is not None:
        sm = sift_matches(im0, im1, num_features=num_features, ratio=ratio, backend=sift)
        k0, k1 = sm.kpts0, sm.kpts1
        meta["sift"] = sm.meta()
    else:
        raise InvalidInputError(f"{where}: give a 'matches' file or both images ('image0', 'image1') to match")
    truth, source = label_by_pose(k0, k1, K0, K1, R, t, d0, d1, label_threshold, depth_tolerance)
    meta["label_source"] = source
    return LabelledPair(str(entry.get("name", f"pair_{i}")), k0, k1, truth, im0, im1, d0, d1, meta)


# ----------------------------------------------------------------------------- by name
DATASET_KINDS = ("middlebury", "synthetic", "synthetic-hard", "suird", "adelaide", "oxford", "pairs")


def parse_dataset_spec(spec: str):
    """Split a CLI dataset spec into ``(kind, argument)``.

    ``middlebury`` -> ``("middlebury", None)``; ``synthetic[:N]`` -> ``("synthetic", N)`` (default
    20); ``synthetic-hard[:N[@SEED]]`` -> ``("synthetic-hard", (N, SEED))`` (defaults 20 and 0);
    ``suird:DIR``, ``adelaide:DIR``, ``oxford:DIR`` and ``pairs:FILE`` -> ``(kind, path)``.

    Raises:
        InvalidInputError: an unknown kind or a missing / malformed argument.
    """
    usage = "use middlebury, synthetic[:N], synthetic-hard[:N[@SEED]], suird:DIR, adelaide:DIR, oxford:DIR or pairs:FILE.json"
    if not isinstance(spec, str) or not spec:
        raise InvalidInputError(f"--dataset must be a non-empty string; {usage}; got {spec!r}")
    kind, sep, arg = spec.partition(":")
    if kind not in DATASET_KINDS:
        raise InvalidInputError(f"--dataset: unknown dataset {spec!r}; {usage}")
    if kind == "middlebury":
        if sep:
            raise InvalidInputError(f"--dataset: middlebury takes no argument, got {spec!r}")
        return kind, None
    if kind == "synthetic":
        if not sep:
            return kind, 20
        if not arg.isdigit() or int(arg) < 1:
            raise InvalidInputError(f"--dataset: synthetic:N needs a positive integer N, got {spec!r}")
        return kind, int(arg)
    if kind == "synthetic-hard":
        if not sep:
            return kind, (20, 0)
        n, at, first = arg.partition("@")
        if not n.isdigit() or int(n) < 1 or (at and not first.isdigit()):
            raise InvalidInputError(f"--dataset: synthetic-hard:N[@SEED] needs a positive integer N and a non-negative "
                                    f"integer SEED (e.g. synthetic-hard:20@1000), got {spec!r}")
        return kind, (int(n), int(first) if at else 0)
    if not arg:
        raise InvalidInputError(f"--dataset: {kind} needs a path ({kind}:{'FILE.json' if kind == 'pairs' else 'DIR'}), got {spec!r}")
    return kind, arg


def _dataset_items(kind: str, arg, depth_dir: Optional[str], kwargs: dict) -> List[PairItem]:
    """The pairs of a parsed dataset spec as ``(name, read)`` items (:data:`PairItem`)."""
    if kind in ("middlebury", "synthetic", "synthetic-hard", "pairs"):
        kwargs = {k: v for k, v in kwargs.items() if k != "with_images"}
    if kind == "middlebury":
        return [("motorcycle", lambda: motorcycle_pair(**kwargs))]
    if kind == "synthetic":
        return _synthetic_items(arg, **kwargs)
    if kind == "synthetic-hard":
        return _synthetic_items(arg[0], first_seed=arg[1], hard=True, **kwargs)
    if kind == "suird":
        return _suird_items(arg, depth_dir=depth_dir, **kwargs)
    if kind == "adelaide":
        return _adelaide_items(arg, depth_dir=depth_dir, **kwargs)
    if kind == "oxford":
        from .oxford import oxford_items

        return oxford_items(arg, **kwargs)
    return _pairs_items(arg, **kwargs)


def load_dataset(spec: str, *, depth_noise: Optional[float] = None, depth_dir: Optional[str] = None,
                 on_error: Optional[Callable[[str, Exception], None]] = None, depth_error: str | None = None,
                 **kwargs) -> List[LabelledPair]:
    """Load a dataset by its CLI spec (see :func:`parse_dataset_spec`).

    Args:
        spec: ``middlebury``, ``synthetic[:N]``, ``synthetic-hard[:N[@SEED]]``, ``suird:DIR``, ``adelaide:DIR``,
            ``oxford:DIR`` or ``pairs:FILE``.
        depth_noise: strength of simulated monocular depth applied to the depth maps
            (:func:`with_monocular_depth`; seeds from the pair's ``meta["seed"]``, else its position
            in the dataset); None keeps the dataset's depth.
        depth_error: ``"monocular"``: the depth maps go through the monocular depth error model
            (:func:`depthguided_torch.evaluation.depth_errors.with_depth_error`, seeded as
            ``depth_noise``); None keeps the dataset's depth. Not together with ``depth_noise``.
        depth_dir: depth maps for ``suird`` / ``adelaide`` (:func:`load_depth_dir`).
        on_error: None (default): the first pair that cannot be read raises. Otherwise called as
            ``on_error(pair_name, exception)`` for each such pair (any ``Exception`` but an
            ``ImportError``), which is left out; it may raise to stop. Errors of the dataset as a
            whole (a missing folder, an unreadable pairs file) always raise.
        **kwargs: passed to the loader (``with_images`` for suird/adelaide, ``num_features``,
            ``ratio``, ``sift`` for the datasets the project matches itself, ...).

    Raises:
        InvalidInputError: bad spec, missing folder or file, depth noise without depth, an
            unreadable pair (without ``on_error``).
    """
    kind, arg = parse_dataset_spec(spec)
    if depth_dir is not None and kind not in ("suird", "adelaide"):
        raise InvalidInputError(f"--depth-dir is for suird:DIR and adelaide:DIR (they ship no depth), got --dataset {spec!r}")
    if depth_noise is not None:
        from ..core.check import check_positive

        check_positive("--depth-noise", depth_noise, allow_zero=True)
    if depth_error is not None:
        from .depth_errors import DEPTH_ERROR_MODELS

        if depth_noise is not None:
            raise InvalidInputError("--depth-error and --depth-noise are two depth degradations; give one of them, "
                                    f"got --depth-error {depth_error} and --depth-noise {depth_noise:g}")
        if depth_error not in DEPTH_ERROR_MODELS:
            raise InvalidInputError(f"--depth-error must be one of {', '.join(DEPTH_ERROR_MODELS)}, got {depth_error!r}")
    pairs, positions = [], []
    for position, (name, read) in enumerate(_dataset_items(kind, arg, depth_dir, kwargs)):
        try:
            pair = read()
        except ImportError:
            raise
        except Exception as exc:
            if on_error is None:
                raise
            on_error(name, exc)
            continue
        pairs.append(pair)
        positions.append(position)
    if depth_noise is not None:
        missing = [p.name for p in pairs if p.depth0 is None]
        if missing:
            raise InvalidInputError(f"--depth-noise needs depth maps, but {len(missing)} pair(s) of {spec!r} have none "
                                    f"(e.g. {missing[0]!r}); give --depth-dir for suird/adelaide")
        pairs = [with_monocular_depth(p, depth_noise, seed=int(p.meta.get("seed", i))) for i, p in zip(positions, pairs)]
    if depth_error is not None:
        from .depth_errors import with_depth_error

        missing = [p.name for p in pairs if p.depth0 is None]
        if missing:
            raise InvalidInputError(f"--depth-error needs depth maps, but {len(missing)} pair(s) of {spec!r} have none "
                                    f"(e.g. {missing[0]!r}); give --depth-dir for suird/adelaide")
        pairs = [with_depth_error(p, depth_error, seed=int(p.meta.get("seed", i))) for i, p in zip(positions, pairs)]
    return pairs
