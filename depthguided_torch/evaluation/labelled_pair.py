"""The evaluation's unit, one image pair with labelled putative matches (:class:`LabelledPair`),
and :data:`PairItem`, a pair before it is read (how every loader lists its pairs);
:func:`with_monocular_depth`, a pair's depth degraded like a monocular network's (``--depth-noise``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, Optional, Tuple

import numpy as np

from ..core.check import InvalidInputError

__all__ = [
    "LabelledPair",
    "PairItem",
    "with_monocular_depth",
]


#: one pair of a dataset before it is read: its name and a function that reads it.
PairItem = Tuple[str, Callable[[], "LabelledPair"]]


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
