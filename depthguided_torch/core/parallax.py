"""Plane and parallax: fundamental matrices completed from a plane, and their depth consistency.

A dominant plane makes most clean 8-point samples degenerate: their models explain the plane
and the few matches that happen to lie near their epipolar lines, and miss the true matches off
the plane; a clean sample with enough matches off the plane is rare where inliers are few.
DEGENSAC (Chum, Werner and Matas, CVPR 2005) completes the model from the plane instead: with
the plane's homography ``H`` every match satisfies ``x' ~ H x + rho e'`` (``e'`` the epipole in
image 1, ``rho`` the match's projective parallax), so ``F = [e']_x H`` and two true matches off
the plane give ``e'`` (:func:`plane_parallax_fundamentals`).

A completed model cannot be told from the searched one by its support alone. On repetitive
facades a whole plane of false matches shifted by one period along a direction ``d`` fits
``[d]_x H`` exactly (the shift lies on its epipolar lines), so a fake model can have more
inliers and a lower MSAC cost than the true one. Depth tells them apart
(:func:`parallax_depth_consistency`): for a rigid scene and any plane compatible with ``F``,
``rho = (n . X - c) / (c Z)``, which is affine in the pixel ``(x, y)`` and in ``1 / Z``; a true
model's inliers follow one such law in their depth, a shifted facade's matches do not (their
depth is the plane's, their parallax a period).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .check import check_positive
from .consistency import kept_median
from .epipolar import (
    SCORE_ELEMENTS,
    SCORE_ELEMENTS_DEVICE,
    FundamentalFit,
    eight_point_system,
    msac_cost,
    refine_on_inliers,
    sampson_distance_sq,
    sampson_distance_sq_many,
    sampson_features,
    solve_eight_point,
)
from .geometry import (
    apply_transform,
    cross_matrix,
    normalization_transform,
    transfer_error_sq,
)
from .sampling import resolve_seed, sample_indices

__all__ = ["depth_consistent_refit", "parallax_depth_consistency", "plane_parallax_fundamentals", "projective_parallax"]

#: the sampler salt of :func:`plane_parallax_fundamentals` (its own stream of two-point samples)
_PARALLAX_SALT = 0x2C1B3C6D


def plane_parallax_fundamentals(
    H: torch.Tensor,
    src: torch.Tensor,
    dst: torch.Tensor,
    mask: torch.Tensor,
    *,
    threshold: float,
    plane_threshold: float,
    samples: int = 256,
    seed: None | int | torch.Generator = None,
) -> tuple[FundamentalFit, torch.Tensor]:
    """Fundamental matrices ``F = [e']_x H`` completed from the planes ``H (P, 3, 3)`` (image 0 ->
    image 1) of ``P`` problems ``src, dst (P, K, 2)`` with real rows ``mask (P, K)``.

    The epipole ``e'`` is the meeting point of the lines through ``H x`` and ``x'`` of two matches
    off the plane: ``samples`` two-point samples per problem among the rows that miss ``H`` by
    ``plane_threshold`` px or more (counter-based draws from ``seed``, as the other fits draw:
    a problem's models do not depend on its batch). The best by the truncated squared Sampson
    error (MSAC) at ``threshold`` over the real rows (preemptively for wide problems: every model
    on ``_PRESCORE_ROWS`` rows, the ``_PRESCORE_KEEP`` best on all) is refined by three 8-point refits on its
    inliers, each kept where it lowers that cost (the refinement of
    :func:`~.epipolar.fit_fundamentals`' winner).

    Returns ``(fit, cost)``: a :class:`~.epipolar.FundamentalFit` (pixel units, unit Frobenius
    norm; ``success=False`` and a zero ``F`` where ``H`` is not finite, fewer than 2 rows lie off
    the plane or fewer than 8 rows fit) and the MSAC cost ``(P,)`` of its ``F`` (``inf`` where it
    failed). float64 throughout.
    """
    check_positive("threshold", threshold)
    check_positive("plane_threshold", plane_threshold)
    check_positive("samples", samples, integer=True)
    seed = resolve_seed(seed)
    P, K = src.shape[0], src.shape[1]
    device = src.device
    src, dst, H = src.double(), dst.double(), H.double()
    if K == 0:  # nothing to fit: shaped, failed
        failed = FundamentalFit(torch.zeros(P, 3, 3, dtype=torch.float64, device=device), mask.clone(),
                                torch.zeros(P, dtype=torch.long, device=device), torch.zeros(P, dtype=torch.bool, device=device))
        return failed, torch.full((P,), float("inf"), dtype=torch.float64, device=device)
    thr2 = float(threshold) ** 2
    usable = torch.isfinite(H).flatten(-2).all(-1)
    Hs = torch.where(usable[:, None, None], H, torch.eye(3, dtype=H.dtype, device=device))
    off = mask & (transfer_error_sq(Hs, src, dst) >= float(plane_threshold) ** 2)
    n_off = off.sum(-1)
    usable = usable & (n_off >= 2)
    order = torch.argsort((~off).to(torch.int8), dim=1, stable=True)  # the rows off the plane first
    ones = torch.ones_like(src[..., :1])
    lines = torch.linalg.cross(torch.cat([src, ones], -1) @ Hs.transpose(-1, -2), torch.cat([dst, ones], -1))  # through H x and x'
    pick = sample_indices(seed, n_off.clamp_min(2), 0, samples, m=2, salt=_PARALLAX_SALT)  # (P, C, 2)
    rows = order.gather(1, pick.reshape(P, samples * 2).clamp(max=K - 1)).view(P, samples, 2)  # (fewer than 2 off the plane: fails below)
    take = lambda j: lines.gather(1, rows[..., j, None].expand(-1, -1, 3))
    e = torch.linalg.cross(take(0), take(1))  # (P, C, 3): the epipoles in image 1
    Fc = cross_matrix(e / e.norm(dim=-1, keepdim=True).clamp_min(1e-300)) @ Hs[:, None]
    Fc = Fc / Fc.flatten(-2).norm(dim=-1).clamp_min(1e-300)[..., None, None]
    F = _best_by_msac(Fc, src, dst, mask, thr2)
    T0, T1 = normalization_transform(src, mask), normalization_transform(dst, mask)
    A = eight_point_system(apply_transform(T0, src), apply_transform(T1, dst))

    def refit(inliers):  # an 8-point fit on the inliers, in pixels, unit norm
        F2 = T1.transpose(-1, -2) @ solve_eight_point(A, inliers.double()) @ T0
        return F2 / F2.flatten(-2).norm(dim=-1).clamp_min(1e-300)[:, None, None]

    F, err, cost = refine_on_inliers(F, sampson_distance_sq(F, src, dst), refit, src, dst, mask, thr2, usable)
    inl = (err <= thr2) & mask
    success = usable & (inl.sum(-1) >= 8) & torch.isfinite(F).flatten(-2).all(-1)
    inl = inl & success[:, None]
    F = torch.where(success[:, None, None], F, torch.zeros_like(F))
    return FundamentalFit(F, inl, inl.sum(-1), success), torch.where(success, cost, torch.full_like(cost, float("inf")))


#: preemptive scoring of the completed models: where a problem has more than twice this many
#: rows, every model is first scored on this many real rows spread evenly, and only the
#: ``_PRESCORE_KEEP`` best on all (as :func:`~.epipolar.fit_fundamentals` scores its hypotheses)
_PRESCORE_ROWS = 256
_PRESCORE_KEEP = 4


def _best_by_msac(Fc: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, mask: torch.Tensor, thr2: float) -> torch.Tensor:
    """The model of ``Fc (P, C, 3, 3)`` with the lowest MSAC cost on the real rows of each problem
    (first on ties), ``(P, 3, 3)``: preemptively where problems are wide (``_PRESCORE_ROWS``)."""
    P, C, K = Fc.shape[0], Fc.shape[1], src.shape[1]
    device = src.device
    ar = torch.arange(P, device=device)
    if K > 2 * _PRESCORE_ROWS and C > _PRESCORE_KEEP:
        n = mask.sum(-1)
        order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)  # real rows first
        j = torch.arange(_PRESCORE_ROWS, device=device)
        sub = order.gather(1, ((j[None].double() + 0.5) * n[:, None].double() / _PRESCORE_ROWS).long().clamp(max=K - 1))
        take = lambda x: x.gather(1, sub[..., None].expand(-1, -1, x.shape[-1]))
        pre = _msac_scores(Fc, take(src), take(dst), mask.gather(1, sub), thr2)
        top = torch.sort(pre, dim=1, stable=True).indices[:, :_PRESCORE_KEEP]  # (P, T): lowest first, ties to the first
        cost = _msac_scores(Fc.gather(1, top[..., None, None].expand(-1, -1, 3, 3)), src, dst, mask, thr2)
        best = top.gather(1, torch.argmin(cost, dim=1, keepdim=True))[:, 0]
    else:
        best = torch.argmin(_msac_scores(Fc, src, dst, mask, thr2), dim=1)
    return Fc[ar, best]


def _msac_scores(Fc, src, dst, rows, thr2: float) -> torch.Tensor:
    """MSAC costs ``(P, C)`` of the models ``Fc (P, C, 3, 3)`` on ``rows (P, K)``, in slices of
    problems (cache-sized on the CPU); NaN models cost ``inf``."""
    P, C, K = Fc.shape[0], Fc.shape[1], src.shape[1]
    budget = SCORE_ELEMENTS if src.device.type == "cpu" else SCORE_ELEMENTS_DEVICE
    step = max(1, budget // max(C * K, 1))
    features = sampson_features(src, dst)
    cost = torch.cat([msac_cost(sampson_distance_sq_many(Fc[a : a + step], src, dst, features[a : a + step]), rows[a : a + step, None], thr2)
                      for a in range(0, P, step)])
    return torch.nan_to_num(cost, nan=float("inf"))


def projective_parallax(F: torch.Tensor, src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """The projective parallax ``rho (P, K)`` of every match under ``F (P, 3, 3)``: ``x' ~ H0 x + rho
    e'`` with ``e'`` the epipole in image 1 (``F^T e' = 0``) and ``H0 = [e']_x F`` (a homography
    compatible with ``F``; any other one changes ``rho`` by an affine function of ``x``). The
    least-squares ``rho`` of a match off its epipolar line; 0 where ``x'`` is the epipole."""
    F, src, dst = F.double(), src.double(), dst.double()
    # e' from two columns of F (each orthogonal to e'): the cross product of the pair with the
    # largest norm, stable for any rank-2 F
    cols = F.transpose(-1, -2)  # rows: the columns of F
    cand = torch.stack([torch.linalg.cross(cols[:, 0], cols[:, 1]), torch.linalg.cross(cols[:, 1], cols[:, 2]),
                        torch.linalg.cross(cols[:, 2], cols[:, 0])], 1)  # (P, 3, 3)
    e = cand.gather(1, cand.norm(dim=-1).argmax(1)[:, None, None].expand(-1, 1, 3))[:, 0]
    e = e / e.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    ones = torch.ones_like(src[..., :1])
    h1 = torch.cat([dst, ones], -1)
    a = torch.linalg.cross(h1, torch.cat([src, ones], -1) @ (cross_matrix(e) @ F).transpose(-1, -2))
    b = torch.linalg.cross(h1, e[:, None].expand_as(h1))
    return -(a * b).sum(-1) / (b * b).sum(-1).clamp_min(1e-300)


#: the residual, as a share of the parallax's median absolute deviation, within which a match
#: follows its model's law of parallax in depth (:func:`parallax_depth_consistency`)
_CONSISTENT_SHARE = 0.1


def parallax_depth_consistency(F: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, inliers: torch.Tensor,
                               depth: torch.Tensor) -> torch.Tensor:
    """How well the inliers ``(P, K)`` of ``F (P, 3, 3)`` follow one law of parallax in depth, in
    ``[0, 1]`` ``(P,)``: the share of them whose projective parallax (:func:`projective_parallax`)
    lies within ``_CONSISTENT_SHARE`` of its median absolute deviation of a robust least-squares
    fit ``rho ~ [x, y, 1, d, d^2]`` (``d`` the match's depth in image 0, standardised over the
    inliers; the quadratic term stands in for ``1 / Z`` over the depth range of a pair and for
    the scale and shift of monocular depth). Fitted three times, each on the inliers within 2.5
    times the median residual of the fit before. 0 for fewer than 12 inliers. Problems with
    more than ``_CONSISTENCY_SAMPLE`` inliers are judged on that many of them, evenly spaced in
    index order (the medians' sorts would dominate otherwise: 20,000 matches)."""
    if src.shape[1] == 0:
        return torch.zeros(src.shape[0], dtype=torch.float64, device=src.device)
    law = _depth_law(F, src, dst, inliers, depth)
    n = law.w.sum(-1).clamp_min(1).double()
    share = (law.w & (law.res <= _CONSISTENT_SHARE * law.spread[:, None])).sum(-1).double() / n
    return torch.where(law.w.sum(-1) >= 12, share, torch.zeros_like(share))


class _DepthLaw(NamedTuple):
    """The robust fit of :func:`parallax_depth_consistency` on the judged rows ``rows (P, M)``
    (``w``: the real ones): ``res`` their residuals, ``fit`` the rows within 2.5 times the
    median residual of the last fit, ``spread`` the parallax's median absolute deviation ``(P,)``."""

    rows: torch.Tensor
    w: torch.Tensor
    res: torch.Tensor
    fit: torch.Tensor
    spread: torch.Tensor


def _depth_law(F, src, dst, inliers, depth) -> _DepthLaw:
    """The law of parallax in depth of the inliers of ``F`` (:func:`parallax_depth_consistency`)."""
    rows, w = _evenly_spaced_rows(inliers & torch.isfinite(depth), _CONSISTENCY_SAMPLE)
    take = lambda t: t.gather(1, rows[..., None].expand(-1, -1, t.shape[-1]))
    src, dst, depth = take(src), take(dst), depth.gather(1, rows)
    rho = projective_parallax(F, src, dst)
    w = w & torch.isfinite(rho)
    n = w.sum(-1, keepdim=True).clamp_min(1).double()
    wd = w.double()

    def standardised(v):
        v = v.double().nan_to_num(0.0)
        centred = v - (v * wd).sum(-1, keepdim=True) / n
        return centred / ((centred.square() * wd).sum(-1, keepdim=True) / n).sqrt().clamp_min(1e-12)

    x, y, d = standardised(src[..., 0]), standardised(src[..., 1]), standardised(depth)
    X = torch.stack([x, y, torch.ones_like(x), d, d * d], -1).nan_to_num(0.0)  # (P, K, 5)
    r = rho.nan_to_num(0.0)
    fit = wd
    eye = 1e-9 * torch.eye(5, dtype=X.dtype, device=X.device)
    for _ in range(3):
        Xw = X * fit[..., None]
        beta = torch.linalg.solve(Xw.transpose(-1, -2) @ X + eye, (Xw * r[..., None]).sum(1))  # (P, 5)
        res = ((X * beta[:, None, :]).sum(-1) - r).abs()
        fit = (w & (res <= 2.5 * kept_median(res, fit)[:, None] + 1e-300)).double()
    spread = kept_median((r - kept_median(r, wd)[:, None]).abs(), wd)  # the parallax's median absolute deviation
    return _DepthLaw(rows, w, res, fit > 0, spread)


def depth_consistent_refit(F: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, mask: torch.Tensor, depth: torch.Tensor, *,
                           threshold: float, iters: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fundamental matrices ``F (P, 3, 3)`` refitted on the inliers that follow their law of
    parallax in depth.

    ``iters`` times: the rows of ``mask (P, K)`` within ``threshold`` px (Sampson) of ``F``, the
    robust law of parallax in depth of those inliers (:func:`parallax_depth_consistency`'s fit,
    on at most ``_CONSISTENCY_SAMPLE`` of them, evenly spaced; ``depth (P, K)`` image 0's depth,
    NaN where unknown), then an 8-point fit on the inliers that fit it (problems with fewer than
    8 such rows keep their model). A model that took in false matches along its epipolar lines
    (repetition: a facade shifted by one period fits as well as the true one) has them among its
    inliers but not among those that follow one law in depth, so the refit moves towards the
    model of the true matches; a right model stays where it is. Where the true matches are a
    minority of the inliers the robust law may lock onto a consistent false group instead, and
    each further refit moves further: the filter runs one (docs/results.md, session 18).

    Returns ``(F, err2, share)``: the refitted models (pixel units, unit Frobenius norm, float64),
    their squared Sampson distances ``(P, K)`` and depth consistencies ``(P,)`` (at ``threshold``).
    """
    check_positive("threshold", threshold)
    P, K = src.shape[0], src.shape[1]
    src, dst, F = src.double(), dst.double(), F.double()
    thr2 = float(threshold) ** 2
    err = sampson_distance_sq(F, src, dst)
    if K == 0:
        return F, err, torch.zeros(P, dtype=torch.float64, device=src.device)
    T0, T1 = normalization_transform(src, mask), normalization_transform(dst, mask)
    A = eight_point_system(apply_transform(T0, src), apply_transform(T1, dst))
    for _ in range(iters):
        law = _depth_law(F, src, dst, (err <= thr2) & mask, depth)
        slot = torch.where(law.w, law.rows, torch.full_like(law.rows, K))  # unused slots to a spare column
        follows = torch.zeros(P, K + 1, dtype=torch.bool, device=src.device).scatter_(1, slot, law.fit & law.w)[:, :K]
        F2 = T1.transpose(-1, -2) @ solve_eight_point(A, follows.double()) @ T0
        F2 = F2 / F2.flatten(-2).norm(dim=-1).clamp_min(1e-300)[:, None, None]
        ok = (follows.sum(-1) >= 8) & torch.isfinite(F2).flatten(-2).all(-1)
        F = torch.where(ok[:, None, None], F2, F)
        err = torch.where(ok[:, None], sampson_distance_sq(F2, src, dst), err)
    return F, err, parallax_depth_consistency(F, src, dst, (err <= thr2) & mask, depth)


#: inliers at most on which :func:`parallax_depth_consistency` judges a model
_CONSISTENCY_SAMPLE = 1024


def _evenly_spaced_rows(where: torch.Tensor, most: int):
    """Up to ``most`` of the ``True`` rows of ``where (P, K)``, evenly spaced in index order (all of
    them where there are fewer): ``(rows (P, M), valid (P, M))`` with ``M = min(most, K)``,
    invalid slots pointing at row 0."""
    K = where.shape[1]
    M = min(most, K)
    count = where.sum(-1, keepdim=True)
    j = torch.arange(M, device=where.device)[None]
    rank = torch.where(count > M, ((j.double() + 0.5) * count.double() / M).long(), j)  # the rank among the True rows
    rows = torch.searchsorted(torch.cumsum(where, -1), rank + 1).clamp(max=K - 1)  # the row of that rank
    valid = j < count
    return torch.where(valid, rows, torch.zeros_like(rows)), valid
