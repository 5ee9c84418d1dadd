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

:func:`load_dataset` takes the CLI spec string of any of these. Each kind's loader is a module of
its own (:mod:`.middlebury`, :mod:`.suird`, :mod:`.adelaide`, :mod:`.oxford`, :mod:`.posed_pairs`;
the synthetic kinds here), on :class:`~.labelled_pair.LabelledPair`, :mod:`.pair_files` and :mod:`.sift`;
this module re-exports their public names. Each loader reads its pairs one by
one; with ``load_dataset(..., on_error=fn)`` a pair that cannot be read (corrupt label or matches
file, unreadable image or depth map, bad entry of a pairs file) is reported to ``fn`` and left out,
instead of stopping the whole dataset (the ``--keep-going`` of ``depthguided eval``).
"""

from __future__ import annotations

from typing import Callable, Iterator, List, Optional

import numpy as np

from ..core.check import InvalidInputError
from .adelaide import adelaide_items, load_adelaide
from .labelled_pair import LabelledPair, PairItem, with_monocular_depth
from .middlebury import (
    MOTORCYCLE_DOFFS,
    StereoPair,
    disparity_labels,
    disparity_to_depth,
    load_motorcycle,
    motorcycle_pair,
    warp_disparity_to_right,
)
from .pair_files import load_depth_dir, read_pair_image, to_uint8
from .posed_pairs import label_by_pose, load_pairs, pairs_items, sampson_distance
from .sift import SiftMatches, sift_matches
from .suird import load_suird, suird_items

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
    "PairItem",
    "read_pair_image",
    "sampson_distance",
    "parse_dataset_spec",
    "load_dataset",
]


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
        image0=to_uint8(sp.image0),
        image1=to_uint8(sp.image1),
        depth0=sp.depth0,
        depth1=sp.depth1,
        meta={"seed": seed, "K0": sp.K0, "R0": sp.R0, "t0": sp.t0, "K1": sp.K1, "R1": sp.R1, "t1": sp.t1,
              "info": dict(sp.info), "sift": sm.meta()},
    )
    return pair if depth_noise is None else with_monocular_depth(pair, depth_noise, seed=seed)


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
        return suird_items(arg, depth_dir=depth_dir, **kwargs)
    if kind == "adelaide":
        return adelaide_items(arg, depth_dir=depth_dir, **kwargs)
    if kind == "oxford":
        from .oxford import oxford_items

        return oxford_items(arg, **kwargs)
    return pairs_items(arg, **kwargs)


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
