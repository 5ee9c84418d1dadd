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

from typing import NamedTuple, Optional

import torch

__all__ = ["knn_indices", "neighbour_consensus", "LocalResiduals", "local_affine_residuals", "local_affine_consistency"]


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
    """

    err: torch.Tensor
    spread: torch.Tensor
    enough: torch.Tensor
    radius: torch.Tensor
    neighbours: torch.Tensor


def knn_indices(points: torch.Tensor, valid: torch.Tensor, k: int, chunk: int = 1024) -> torch.Tensor:
    """``k`` nearest valid neighbours (excluding the point itself) of every point.

    Args:
        points: ``(B, N, D)``; valid: ``(B, N)``.

    Returns:
        ``(B, N, k)`` long (rows with fewer than ``k`` valid neighbours repeat the farthest one).
    """
    B, N, _ = points.shape
    out = []
    big = torch.tensor(float("inf"), dtype=points.dtype, device=points.device)
    for start in range(0, N, chunk):
        q = points[:, start : start + chunk]
        d2 = torch.cdist(q, points).pow(2)
        d2 = torch.where(valid[:, None, :], d2, big)
        rows = torch.arange(start, start + q.shape[1], device=points.device)
        d2[:, torch.arange(q.shape[1], device=points.device), rows] = big  # not itself
        out.append(torch.topk(d2, min(k, max(N - 1, 1)), dim=-1, largest=False).indices)
    return torch.cat(out, 1) if out else torch.zeros(B, 0, k, dtype=torch.long, device=points.device)


def neighbour_consensus(kpts0: torch.Tensor, kpts1: torch.Tensor, mask: torch.Tensor, k: int = 20) -> torch.Tensor:
    """Shared neighbours of every match: ``|kNN_0(i) & kNN_1(i)|``.

    ``kNN_0(i)`` are the ``k`` matches nearest to match ``i`` in image 0, ``kNN_1(i)`` those
    nearest in image 1. A true match keeps its true neighbours close in both images; a false
    match's two neighbourhoods share about ``k^2 / N`` matches by chance. Matches with a few
    shared neighbours are good seeds for a robust fit when the inlier ratio is low.

    Returns:
        ``(B, N)`` long (0 on padding).
    """
    B, N, _ = kpts0.shape
    if N < 2:
        return torch.zeros(B, N, dtype=torch.long, device=kpts0.device)
    n0 = knn_indices(kpts0.double(), mask, k)
    n1 = knn_indices(kpts1.double(), mask, k)
    valid0 = mask.gather(1, n0.reshape(B, -1)).reshape(n0.shape)
    shared = ((n0[..., :, None] == n1[..., None, :]) & valid0[..., :, None]).sum((-1, -2))
    return torch.where(mask, shared, torch.zeros_like(shared))


def _affine_fit(x0: torch.Tensor, x1: torch.Tensor, w: torch.Tensor, ridge: float = 1.0) -> torch.Tensor:
    """Weighted least-squares affine maps ``(..., D + 1, 2)`` (slopes, then intercept) from
    ``(..., k, D)`` regressors, with a ridge penalty on the slopes only: a direction the
    neighbours do not span (all at one depth, all on a line) gets a slope near 0 instead of an
    arbitrary one, so predictions near the regressors' origin stay well determined."""
    A = torch.cat([x0, torch.ones_like(x0[..., :1])], -1)  # (..., k, D + 1)
    Aw = A * w[..., None]
    D = A.shape[-1]
    penalty = torch.full((D,), float(ridge), dtype=A.dtype, device=A.device)
    penalty[-1] = 1e-9
    M = Aw.transpose(-1, -2) @ A + torch.diag(penalty)
    return torch.linalg.solve(M, Aw.transpose(-1, -2) @ x1)


def local_affine_residuals(
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    candidates: torch.Tensor,
    features: torch.Tensor,
    *,
    k: int = 16,
    regress_on: Optional[torch.Tensor] = None,
    neighbours: Optional[torch.Tensor] = None,
) -> LocalResiduals:
    """Transfer error of every match to the local motion of its neighbours.

    The ``k`` nearest candidates of match ``i`` in ``features`` (e.g. ``(x, y, w d)``) fit an
    affine map from ``regress_on`` (default ``kpts0``; pass ``(x, y, d)`` for the plane plus
    parallax form: in a rigid scene the displacement is affine in position plus a term in
    depth) to ``kpts1`` by least squares, refitted on the better half of the neighbours.
    ``neighbours`` (from an earlier call's result) skips the neighbour search.

    Returns:
        :class:`LocalResiduals`.
    """
    B, N, _ = kpts0.shape
    x1 = kpts1.double()
    reg = (kpts0 if regress_on is None else regress_on).double()
    feats = features.double()
    nn = knn_indices(feats, candidates, k) if neighbours is None else neighbours  # (B, N, k)
    kk = nn.shape[-1]

    def gather(t):
        return t.gather(1, nn.reshape(B, -1)[..., None].expand(-1, -1, t.shape[-1])).reshape(B, N, kk, t.shape[-1])

    # regressors relative to the query match: its prediction is the fitted intercept
    n0, n1 = gather(reg) - reg[:, :, None, :], gather(x1)
    radius = (gather(feats) - feats[:, :, None, :]).norm(dim=-1).median(-1).values
    nvalid = candidates.gather(1, nn.reshape(B, -1)).reshape(B, N, kk).double()
    w = nvalid
    for _ in range(2):  # fit, then refit on the better half of the neighbours
        T = _affine_fit(n0, n1, w)
        res = (torch.cat([n0, torch.ones_like(n0[..., :1])], -1) @ T - n1).norm(dim=-1)
        res_valid = torch.where(w > 0, res, torch.full_like(res, float("inf")))
        med = res_valid.median(-1, keepdim=True).values
        w = nvalid * (res <= 2.0 * med + 1e-9).double()
    pred = T[..., -1, :]
    err = (pred - x1).norm(dim=-1)
    spread = torch.nan_to_num(torch.where(w > 0, res, torch.full_like(res, float("nan"))).nanmedian(-1).values, 0.0)
    return LocalResiduals(err, spread, w.sum(-1) >= 4, radius, nn)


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
