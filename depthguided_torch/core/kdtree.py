"""The CPU k-d tree behind the exact neighbour search (:mod:`.neighbours`).

Two backends answer the same questions: `pykdtree <https://github.com/storpipfugl/pykdtree>`_
(``pip install depthguided_torch[fast]``; LGPL-3.0, imported only here) when it is installed,
else ``scipy.spatial.cKDTree``. Both return the exact ``k`` nearest points with their float64
distances; the callers settle near ties with distances of their own (the rounding margins of
:func:`~.neighbours._settled_by_tree`, then an exact recomputation ordered by index), so the
neighbour lists, and every result of the filter, are the same with either backend
(``tests/test_kdtree.py``). What differs is the time: measured here (2 cores, one run), 1,000
2D points asking their 25 nearest took 1.2-1.5 ms with pykdtree and 3.1-4.4 ms with scipy; 20,000
took 32-38 and 36-42 ms; and the filter as a whole (MAGSAC++, per-point depth; paired against
scipy's tree) 0.78-0.80x the time at 1,000 matches, 0.87x at 5,000, 0.89x at 20,000, 0.79-0.81x
for 32 pairs filtered one call each (``docs/performance.md``).

Queries run fastest asked in an order that keeps neighbours together in memory
(:attr:`KDTree.order`): scipy's tree order, or a Morton (Z-order) curve for pykdtree.
"""

from __future__ import annotations

import numpy as np
import torch

from .check import check_choice

__all__ = ["BACKENDS", "KDTree", "backend"]

#: the backends, fastest first
BACKENDS = ("pykdtree", "scipy")

#: None: the first of BACKENDS that imports; tests set it to compare the two
FORCED_BACKEND = None


def backend() -> str:
    """The backend in use: :data:`FORCED_BACKEND`, else pykdtree where it is installed, else scipy."""
    if FORCED_BACKEND is not None:
        check_choice("FORCED_BACKEND", FORCED_BACKEND, BACKENDS)
        return FORCED_BACKEND
    try:
        import pykdtree.kdtree  # noqa: F401
    except ImportError:
        return "scipy"
    return "pykdtree"


class KDTree:
    """A k-d tree over the rows of ``points`` ``(n, D)`` (a float64 CPU tensor).

    Attributes:
        kind: the backend (:func:`backend`), fixed when the tree is built.
        order: ``(n,)`` long, the rows in an order that keeps neighbours together (a property).
    """

    def __init__(self, points: torch.Tensor, workers: int = 1):
        self._x = np.ascontiguousarray(points.numpy())
        self._workers = workers
        self.kind = backend()
        if self.kind == "pykdtree":
            from pykdtree.kdtree import KDTree as _Tree

            self._tree = _Tree(self._x, leafsize=16)
        else:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self._x, leafsize=16, balanced_tree=False, compact_nodes=False)
        self._order = None

    @property
    def order(self) -> torch.Tensor:
        """``(n,)`` long, the rows in an order that keeps neighbours together: computed when
        first asked (a Morton order costs about a tree's build; a search that asks for a few
        points only never needs it)."""
        if self._order is None:
            if self.kind == "pykdtree":
                self._order = torch.from_numpy(_morton_order(self._x))
            else:
                self._order = torch.from_numpy(self._tree.indices.astype(np.int64, copy=False))
        return self._order

    def query(self, queries: torch.Tensor, k: int):
        """The ``k`` (at most ``n``) nearest rows of every query ``(Q, D)`` (float64):
        ``(dist (Q, k) float64, idx (Q, k) long)``, nearest first."""
        q = np.ascontiguousarray(queries.numpy())
        if self.kind == "pykdtree":
            dist, idx = self._tree.query(q, k=k)
        else:
            dist, idx = self._tree.query(q, k=k, workers=self._workers)
        return (torch.from_numpy(np.asarray(dist, dtype=np.float64).reshape(-1, k)),
                torch.from_numpy(np.asarray(idx, dtype=np.int64).reshape(-1, k)))


def _morton_order(points: np.ndarray) -> np.ndarray:
    """The rows of ``points (n, D)`` sorted along a Morton (Z-order) curve: each coordinate
    quantised over the points' extent to 31 bits (2D) or 21 (3D), the bits interleaved (more
    dimensions: the first three; one: plain order). numpy on the host: a few microseconds."""
    x = points[:, :3]
    D = x.shape[1]
    bits = {1: 62, 2: 31, 3: 21}[D]
    lo, hi = x.min(0), x.max(0)
    q = ((x - lo) / np.maximum(hi - lo, 1e-300) * float(2**bits - 1)).astype(np.uint64)
    code = q[:, 0] if D == 1 else np.bitwise_or.reduce([_spread(q[:, j], D) << np.uint64(j) for j in range(D)])
    return np.argsort(code, kind="stable")


#: the magic numbers that spread 31 bits two apart / 21 bits three apart (shift, mask)
_SPREAD = {
    2: ((16, 0x0000FFFF0000FFFF), (8, 0x00FF00FF00FF00FF), (4, 0x0F0F0F0F0F0F0F0F), (2, 0x3333333333333333),
        (1, 0x5555555555555555)),
    3: ((32, 0x001F00000000FFFF), (16, 0x001F0000FF0000FF), (8, 0x100F00F00F00F00F), (4, 0x10C30C30C30C30C3),
        (2, 0x1249249249249249)),
}


def _spread(v: np.ndarray, D: int) -> np.ndarray:
    """Bit ``i`` of ``v`` (uint64) to bit ``D * i``."""
    for shift, mask in _SPREAD[D]:
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v
