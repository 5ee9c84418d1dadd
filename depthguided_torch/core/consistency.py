"""Local motion consistency of matches with their neighbours in pseudo-3D.

For every candidate match, its ``k`` nearest candidate neighbours in ``(x, y, d)`` of image 0
(``d`` the normalised depth; ``(x, y)`` alone without depth) predict where it should land in
image 1 through a local affine map fitted to them (least squares, then refitted on the better
half of the neighbours). The match is consistent when its transfer error to that prediction is
below ``max(tau, c * median neighbour residual)``. Because neighbours are found in pseudo-3D, a
foreground match is judged by foreground neighbours only: depth keeps the local models from
mixing surfaces. A false match that happens to lie near its epipolar line is not consistent with
the motion of its neighbours.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Union

import torch

from .neighbours import gather_rows, knn_indices

__all__ = ["neighbour_consensus", "LocalResiduals", "local_affine_residuals", "local_affine_consistency"]


class LocalResiduals(NamedTuple):
    """Output of :func:`local_affine_residuals`, every field ``(B, N)``.

    Attributes:
        err: distance in px from the match's ``kpts1`` to its neighbours' prediction.
        spread: the neighbours' median residual (px) under their own fit.
        enough: bool, at least 4 neighbours kept by the refit.
        radius: median distance from the match to its ``k`` neighbours in ``features``
            (how far the local model extrapolates).
        neighbours: ``(B, N, k)`` long, the neighbours' indices (pass them back as
            ``neighbours=`` to fit another local model on the same neighbourhoods).
        err_sq: ``err`` squared, summed axis by axis (smooth at 0, for gradients).
        plain_err: with ``compare_plain``, ``err`` of a plain affine map in ``kpts0`` fitted
            on the same neighbours the same way (what the ``regress_on`` terms gain; ``inf``
            outside the queries compared); else None.
    """

    err: torch.Tensor
    spread: torch.Tensor
    enough: torch.Tensor
    radius: torch.Tensor
    neighbours: torch.Tensor
    err_sq: Optional[torch.Tensor] = None
    plain_err: Optional[torch.Tensor] = None


def neighbour_consensus(kpts0: torch.Tensor, kpts1: torch.Tensor, mask: torch.Tensor, k: int = 20, *,
                        return_neighbours: bool = False, queries: Optional[torch.Tensor] = None):
    """Shared neighbours of every match: ``|kNN_0(i) & kNN_1(i)|``.

    ``kNN_0(i)`` are the ``k`` matches nearest to match ``i`` in image 0, ``kNN_1(i)`` those
    nearest in image 1. A true match keeps its true neighbours close in both images; a false
    match's two neighbourhoods share about ``k^2 / N`` matches by chance. Matches with a few
    shared neighbours are good seeds for a robust fit when the inlier ratio is low. Only the
    real rows are computed (padding costs nothing).

    ``queries`` ``(B, N)`` bool: the matches whose count is computed (default every real
    one; their neighbours are still searched among all real matches); the others get 0.

    Returns:
        ``(B, N)`` long (0 on padding); with ``return_neighbours``, also the neighbour lists
        ``(2B, N, k')``: ``knn_indices(cat([kpts0, kpts1]).double(), mask.repeat(2, 1), k,
        queries=queries.repeat(2, 1))`` (``None`` for ``N < 2``), for :func:`knn_within`.
    """
    B, N, _ = kpts0.shape
    shared = torch.zeros(B, N, dtype=torch.long, device=kpts0.device)
    if N < 2:
        return (shared, None) if return_neighbours else shared
    queries = mask if queries is None else queries & mask
    both = knn_indices(torch.cat([kpts0, kpts1], 0).double(), mask.repeat(2, 1), k, queries=queries.repeat(2, 1))  # one call
    n0, n1 = both[:B], both[B:]
    qb, qi = torch.nonzero(queries, as_tuple=True)
    a, b = gather_rows(n0, qb, qi), gather_rows(n1, qb, qi)  # (Q, k)
    valid0 = gather_rows(mask, qb, a)
    # a row's neighbours are distinct, so membership of a's valid entries in b counts the shared
    # ones: one comparison per column of b (int32: half the traffic; indices are below N), no
    # (Q, k, k) temporary (about 0.6x the time of a broadcast comparison on the CPU)
    a, b = a.to(torch.int32), b.to(torch.int32)
    member = a == b[:, :1]
    for j in range(1, b.shape[1]):
        member |= a == b[:, j : j + 1]
    shared[qb, qi] = (member & valid0).sum(-1)
    return (shared, both) if return_neighbours else shared


def _affine_fit(A: torch.Tensor, AY: torch.Tensor, w: torch.Tensor, ridge: float = 1.0) -> torch.Tensor:
    """Weighted least-squares affine maps ``(..., n, 2)`` (slopes, then intercept) from the
    design ``A = [x, 1]`` ``(..., k, n)`` and ``AY = [A, y]`` ``(..., k, n + 2)``, with a ridge
    penalty on the slopes only: a direction the neighbours do not span (all at one depth, all on
    a line) gets a slope near 0 instead of an arbitrary one, so predictions near the regressors'
    origin stay well determined. One batched product gives the normal matrix and the right-hand
    side together (the same numbers as two products)."""
    n = A.shape[-1]
    normal = (A * w[..., None]).transpose(-1, -2) @ AY  # [A^T W A | A^T W y]
    penalty = torch.full((n,), float(ridge), dtype=A.dtype, device=A.device)
    penalty[-1] = 1e-9
    return torch.linalg.solve(normal[..., :n] + torch.diag(penalty), normal[..., n:])


def _lower_median(v: torch.Tensor) -> torch.Tensor:
    """``v.median(-1).values`` for ``k >= 1`` values a row: the lower median (NaN where the row
    has one), the same value read from one sort (faster on the CPU than ``median`` for short
    rows)."""
    srt = v.sort(-1).values  # NaN sorts last
    return torch.where(torch.isnan(srt[..., -1]), srt[..., -1], srt[..., (v.shape[-1] - 1) // 2])


def kept_median(res: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``nan_to_num(where(w > 0, res, nan).nanmedian(-1).values, 0)`` of ``(Q, k)`` residuals:
    the lower median of the kept ones (0 where none is kept), the same value read from one sort
    (``nanmedian`` is slow on the CPU for short rows)."""
    kept = w > 0
    cnt = kept.sum(-1, keepdim=True)
    srt = torch.where(kept, res, torch.full_like(res, float("inf"))).sort(-1).values
    med = srt.gather(1, ((cnt - 1) // 2).clamp_min(0))[:, 0]
    return torch.nan_to_num(torch.where(cnt[:, 0] > 0, med, torch.full_like(med, float("nan"))), 0.0)


#: (query, neighbour) rows per slice of the local fits at most on the CPU (cache-sized
#: temporaries; other devices fit all queries at once). Measured on the ragged batch of 32
#: pairs (2 threads, then 1): the local fits took 506 / 670 ms in slices of 2^15, 427 / 556 in
#: slices of 2^16, 414 / 579 in 2^17, 445 / 722 in 2^18; single pairs of 5k and 20k matches
#: alike within noise
_LOCAL_ELEMENTS = 2**16


def _local_fit(n0: torch.Tensor, n1: torch.Tensor, nvalid: torch.Tensor, x1_q: torch.Tensor):
    """The local model of queries with regressors ``n0 (Q, k, D)`` (relative to the query) and
    targets ``n1 (Q, k, 2)`` of their neighbours (``nvalid`` the real ones): least squares, then
    refitted on the better half of the neighbours. Returns ``(diff, res, w)``: the prediction
    minus ``x1_q``, the neighbours' residuals and weights of the refit."""
    kk = n0.shape[1]
    A = torch.cat([n0, torch.ones_like(n0[..., :1])], -1)
    AY = torch.cat([A, n1], -1)
    w = nvalid
    for _ in range(2):  # fit, then refit on the better half of the neighbours
        T = _affine_fit(A, AY, w)
        res = (A @ T - n1).norm(dim=-1)
        res_valid = torch.where(w > 0, res, torch.full_like(res, float("inf")))
        med = _lower_median(res_valid)[..., None] if kk else res_valid[..., :1]
        w = nvalid * (res <= 2.0 * med + 1e-9).double()
    return T[..., -1, :] - x1_q, res, w


def local_affine_residuals(
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    candidates: torch.Tensor,
    features: torch.Tensor,
    *,
    k: int = 16,
    regress_on: Optional[torch.Tensor] = None,
    neighbours: Optional[torch.Tensor] = None,
    queries: Optional[torch.Tensor] = None,
    compare_plain: Union[bool, torch.Tensor] = False,
) -> LocalResiduals:
    """Transfer error of every match to the local motion of its neighbours.

    The ``k`` nearest candidates of match ``i`` in ``features`` (e.g. ``(x, y, w d)``) fit an
    affine map from ``regress_on`` (default ``kpts0``; pass ``(x, y, d)`` for the plane plus
    parallax form: in a rigid scene the displacement is affine in position plus a term in
    depth) to ``kpts1`` by least squares, refitted on the better half of the neighbours.
    ``neighbours`` (from an earlier call's result) skips the neighbour search. ``queries``
    ``(B, N)`` bool: the matches to judge (default all); the others get ``err = inf``,
    ``spread = radius = 0``, ``enough = False`` and neighbour index 0, at no cost.
    ``compare_plain=True`` also fits the plain affine map in ``kpts0`` on the same
    neighbourhoods (``plain_err``), sharing the neighbour search; a ``(B, N)`` bool tensor
    fits it on those queries only (``plain_err = inf`` elsewhere): enough for a statistic over
    the pair, at a fraction of the cost.

    Returns:
        :class:`LocalResiduals`.
    """
    B, N, _ = kpts0.shape
    device = kpts0.device
    queries = torch.ones(B, N, dtype=torch.bool, device=device) if queries is None else queries
    x1 = kpts1.double()
    x0 = kpts0.double()
    reg = x0 if regress_on is None else regress_on.double()
    feats = features.double()
    nn = knn_indices(feats, candidates, k, queries=queries) if neighbours is None else neighbours  # (B, N, k)
    kk = nn.shape[-1]
    qb, qi = torch.nonzero(queries, as_tuple=True)  # the rows to judge, flat
    want_plain = isinstance(compare_plain, torch.Tensor) or bool(compare_plain)
    if isinstance(compare_plain, torch.Tensor):  # the compared queries first: they fill the first slices
        compared = gather_rows(compare_plain, qb, qi)
        order = torch.argsort((~compared).to(torch.int8), stable=True)
        qb, qi = qb[order], qi[order]
        n_plain = int(compared.sum())  # one host read
    else:
        n_plain = len(qb) if want_plain else 0
    nq = gather_rows(nn, qb, qi)  # (Q, k)

    def fit_rows(qb, qi, nq, plain):
        """err, spread, enough, radius, err_sq (and, with ``plain``, the plain model's err) of
        the queries ``(qb, qi)`` with neighbours ``nq``."""

        def gather(t):
            return gather_rows(t, qb, nq)  # (Q, k, C)

        # regressors relative to the query match: its prediction is the fitted intercept
        f_q, x1_q = gather_rows(feats, qb, qi), gather_rows(x1, qb, qi)
        n1 = gather(x1)
        radius = _lower_median((gather(feats) - f_q[:, None, :]).norm(dim=-1)) if kk else f_q.new_zeros(len(qb))
        nvalid = gather_rows(candidates, qb, nq).double()
        diff, res, w = _local_fit(gather(reg) - gather_rows(reg, qb, qi)[:, None, :], n1, nvalid, x1_q)
        err_q = diff.norm(dim=-1)
        spread_q = kept_median(res, w) if kk else err_q.new_zeros(len(qb))
        out = [err_q, spread_q, w.sum(-1) >= 4, radius, diff.square().sum(-1)]
        if plain:
            out.append(_local_fit(gather(x0) - gather_rows(x0, qb, qi)[:, None, :], n1, nvalid, x1_q)[0].norm(dim=-1))
        return out

    # on the CPU, the queries in slices of about _LOCAL_ELEMENTS (query, neighbour) rows:
    # cache-sized temporaries; every query's numbers are its own either way. The plain model is
    # fitted in the slices that hold compared queries.
    step = max(1, _LOCAL_ELEMENTS // max(kk, 1)) if device.type == "cpu" else max(len(qb), 1)
    parts = [fit_rows(qb[a : a + step], qi[a : a + step], nq[a : a + step], a < n_plain) for a in range(0, max(len(qb), 1), step)]

    def joined(col):
        return col[0] if len(col) == 1 else torch.cat(col)

    def scatter(v, fill, n=None):
        """``(B, N)`` of ``fill`` with the first ``n`` queries' values (default all)."""
        full = torch.full((B, N), fill, dtype=v.dtype, device=device)
        return full.index_put((qb[:n], qi[:n]), v[:n])

    inf = float("inf")
    err, spread, enough, radius, err_sq = (joined([p[j] for p in parts]) for j in range(5))
    plain_err = None
    if want_plain:  # the slices that held compared queries carry the plain model's err
        plain_err = scatter(joined([p[5] for p in parts if len(p) > 5]), inf, n_plain) if n_plain else torch.full((B, N), inf, dtype=x1.dtype, device=device)
    return LocalResiduals(scatter(err, inf), scatter(spread, 0.0), scatter(enough, False), scatter(radius, 0.0), nn, scatter(err_sq, inf),
                          plain_err)


def local_affine_consistency(
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    candidates: torch.Tensor,
    features: torch.Tensor,
    *,
    k: int = 16,
    tau: float = 3.0,
    c: float = 3.0,
    regress_on: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Candidates consistent with the local affine motion of their pseudo-3D neighbours.

    Args:
        kpts0, kpts1: ``(B, N, 2)``.
        candidates: ``(B, N)`` bool, the matches to judge (neighbours are taken among them).
        features: ``(B, N, D)`` neighbour-search space, e.g. ``(x, y, d)``.
        regress_on: optional regressors of the local model (see :func:`local_affine_residuals`).

    Returns:
        ``(B, N)`` bool: error below ``max(tau, c * spread)``; False outside ``candidates`` and
        where fewer than 4 neighbours exist.
    """
    if kpts0.shape[1] == 0:
        return candidates.clone()
    r = local_affine_residuals(kpts0, kpts1, candidates, features, k=k, regress_on=regress_on)
    return candidates & r.enough & (r.err < torch.clamp(c * r.spread, min=tau))
