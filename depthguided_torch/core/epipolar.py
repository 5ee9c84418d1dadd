"""Batched, masked robust fundamental-matrix estimation (normalised 8-point RANSAC).

Used by the ``"epipolar_local"`` strategy of the filter as a global epipolar gate. Same design
as :mod:`depthguided_torch.core.robust`: every problem's minimal samples come from the counter-based
hash of ``(seed, real rows, hypothesis index)``, hypotheses are scored in chunks of ``chunk``
(preemptively where problems are large: see ``_PRESCORE_ROWS``), the adaptive stopping rule is
evaluated per problem after every chunk, and the winner is refined by 8-point fits on its
inliers, each kept where it lowers the truncated squared Sampson error (MSAC score) of all rows.

The search runs in two rounds whatever the batch: the first chunk of every problem and up to
three 8-point refits of its winner on its inliers, each from the last (local optimisation: a
refit replaces the winner where it has more inliers, so the iteration bound starts from a count
that the noise of a minimal sample does not deflate), then one host read of the chunks each
problem may still need (its iteration bound only shrinks as its best model improves) and, per group of similar
need, all those chunks at once, with the
chunk-by-chunk stopping emulated on the device (:func:`_sequential_winner`): the same models as
a chunk-by-chunk loop, with a host-sync count that does not grow with the batch, the rows or the
inlier ratio (one for the block plan, one per block for round 2's plan).

The residual is the Sampson distance in pixels (``sqrt`` of the first-order geometric error),
the quantity OpenCV's ``findFundamentalMat`` thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import torch

from .check import InvalidInputError, check_positive, describe
from .geometry import apply_transform, normalization_transform
from .noise import noise_adaptive_gate
from .sampling import iteration_bound, resolve_seed, sample_indices

__all__ = ["FundamentalFit", "fit_fundamentals", "sampson_distance_sq"]


@dataclass
class FundamentalFit:
    """``F (P, 3, 3)`` (``x1^T F x0 = 0``), ``inliers (P, K)``, ``num_inliers (P,)``, ``success (P,)``."""

    F: torch.Tensor
    inliers: torch.Tensor
    num_inliers: torch.Tensor
    success: torch.Tensor


def sampson_distance_sq(F: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """Squared Sampson distance; F ``(P, 3, 3)`` or ``(P, C, 3, 3)``, points ``(P, K, 2)`` ->
    ``(P, K)`` or ``(P, C, K)``.

    Many models per problem (``C`` hypotheses) are scored by one matrix product (see
    :func:`sampson_distance_sq_many`); one model per problem element-wise.
    """
    if F.ndim == 4:
        return sampson_distance_sq_many(F, x0, x1)
    # F x0 and F^T x1 entry by entry: multiply-adds with F's entries broadcast over the rows
    # (a (P, K, 3) @ (P, 3, 3) product is one small GEMM per problem: 2-4x the time on the CPU)
    u0, v0 = x0.unbind(-1)
    u1, v1 = x1.unbind(-1)
    f = F.reshape(F.shape[0], 1, 9).unbind(-1)  # (P, 1) each
    a0 = torch.addcmul(torch.addcmul(f[2], f[0], u0), f[1], v0)  # rows: F @ x0
    a1 = torch.addcmul(torch.addcmul(f[5], f[3], u0), f[4], v0)
    a2 = torch.addcmul(torch.addcmul(f[8], f[6], u0), f[7], v0)
    b0 = torch.addcmul(torch.addcmul(f[6], f[0], u1), f[3], v1)  # rows: F^T @ x1
    b1 = torch.addcmul(torch.addcmul(f[7], f[1], u1), f[4], v1)
    num = torch.addcmul(torch.addcmul(a2, u1, a0), v1, a1)  # x1^T F x0
    den = a0 * a0
    den = den.addcmul_(a1, a1).addcmul_(b0, b0).addcmul_(b1, b1)
    return num * num / den.clamp_min(1e-30)


def sampson_features(x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """The 15 features ``[h0, h1, h1 (x) h0]`` of every match, ``(P, K, 15)``, in which the
    Sampson numerator and gradient terms are linear (see :func:`sampson_distance_sq_many`)."""
    ones = torch.ones_like(x0[..., :1])
    h0, h1 = torch.cat([x0, ones], -1), torch.cat([x1, ones], -1)
    return torch.cat([h0, h1, (h1[..., :, None] * h0[..., None, :]).flatten(-2)], -1)


def sampson_distance_sq_many(F: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor, features: Optional[torch.Tensor] = None) -> torch.Tensor:
    """:func:`sampson_distance_sq` of ``F (P, C, 3, 3)``: the Sampson numerator and the four
    gradient terms are linear in the 15 features ``[h0, h1, h1 (x) h0]`` of a match, so all
    ``5 C`` forms come from three matrix products per problem (GEMMs, instead of ``C`` tiny
    ``(K, 3) @ (3, 3)`` products and a dozen passes over ``(C, K)`` temporaries): the rows of
    ``F`` on ``h0`` and its columns on ``h1`` (3 features each) and ``F`` itself on ``h1 (x) h0``
    (9); a third of the multiply-adds of one product of every form on all 15 features.
    ``features``: :func:`sampson_features` of ``x0``, ``x1`` where the caller scores many
    models on the same matches (then ``x0``, ``x1`` are not read)."""
    P, C = F.shape[:2]
    X = sampson_features(x0, x1) if features is None else features  # (P, K, 15)
    K = X.shape[1]
    Xt = X.transpose(-1, -2)  # (P, 15, K)
    f = F.flatten(-2)  # (P, C, 9)
    rows = f[..., :6].view(P, C, 2, 3).transpose(1, 2).reshape(P, 2 * C, 3)  # (F h0)_0, (F h0)_1
    cols = torch.stack([f[..., 0::3], f[..., 1::3]], 1).reshape(P, 2 * C, 3)  # (F^T h1)_0, (F^T h1)_1
    a = (rows @ Xt[:, 0:3]).view(P, 2, C, K)
    b = (cols @ Xt[:, 3:6]).view(P, 2, C, K)
    num = f @ Xt[:, 6:15]  # h1^T F h0 = sum_ij F_ij h1_i h0_j
    den = a[:, 0] * a[:, 0]
    den.addcmul_(a[:, 1], a[:, 1]).addcmul_(b[:, 0], b[:, 0]).addcmul_(b[:, 1], b[:, 1])
    return num * num / den.clamp_min_(1e-30)


def eight_point_system(x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """The 8-point system ``A (..., M, 9)`` (float64) of normalised points ``(..., M, 2)``: ``A f = 0``."""
    u0, v0 = x0[..., 0], x0[..., 1]
    u1, v1 = x1[..., 0], x1[..., 1]
    return torch.stack([u1 * u0, u1 * v0, u1, v1 * u0, v1 * v0, v1, u0, v0, torch.ones_like(u0)], -1).double()


def solve_eight_point(A: torch.Tensor, w: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(Weighted) 8-point solve of the system ``A (..., M, 9)`` (:func:`eight_point_system`) -> rank-2 ``F (..., 3, 3)``.

    Minimal samples (``M == 8``, no weights) take the null vector of the ``8 x 9`` system from a
    complete QR of its transpose (Householder on the system itself: better conditioned than the
    eigenvectors of ``A^T A`` and about 5x faster in batched LAPACK); larger systems the smallest
    eigenvector of ``A^T W A``. Rank 2 is enforced in closed form (:func:`_rank2`).
    """
    if w is None and A.shape[-2] == 8:
        f = torch.linalg.qr(A.transpose(-1, -2), mode="complete").Q[..., 8]
    else:
        Aw = A if w is None else A * w[..., None].double()
        f = torch.linalg.eigh(Aw.transpose(-1, -2) @ A).eigenvectors[..., 0]
    return _rank2(f.reshape(*A.shape[:-2], 3, 3))


def _rank2(F: torch.Tensor) -> torch.Tensor:
    """The nearest rank-2 matrix (Frobenius) of ``F (..., 3, 3)``, in closed form (no batched 3x3
    SVD: LAPACK on tiny matrices is slow per matrix): ``F (I - v v^T)`` with ``v`` the smallest
    right singular vector of ``F``, the eigenvector of ``G = F^T F`` for its smallest eigenvalue
    ``lambda`` (the trigonometric root of ``G``'s characteristic cubic). ``v v^T`` is the
    adjugate of the rank-2 ``G - lambda I`` over its trace. Where the two smallest singular values
    are equal (no direction stands out) the adjugate vanishes and ``F`` is returned unchanged:
    finite either way."""
    tiny = torch.finfo(F.dtype).tiny
    eye = torch.eye(3, dtype=F.dtype, device=F.device)
    G = F.transpose(-1, -2) @ F
    q = G.diagonal(0, -2, -1).mean(-1)
    H = G - q[..., None, None] * eye  # eigenvalues lambda_i - q
    p = torch.linalg.matrix_norm(H) / 6**0.5
    r = (torch.linalg.det(H) / (2 * p**3).clamp_min(tiny)).clamp(-1, 1)
    H = H - (2 * p * torch.cos(torch.acos(r) / 3 + 2 * torch.pi / 3))[..., None, None] * eye  # G - lambda I
    adj = torch.linalg.cross(H.roll(-1, -2), H.roll(-2, -2))  # rows h1 x h2, h2 x h0, h0 x h1 (symmetric H)
    return F - (F @ adj) / adj.diagonal(0, -2, -1).sum(-1).clamp_min(tiny)[..., None, None]


def fit_fundamentals(
    src: torch.Tensor,
    dst: torch.Tensor,
    mask: Optional[torch.Tensor] = None,
    *,
    threshold: float = 1.5,
    confidence: float = 0.999,
    max_iters: int = 2000,
    seed: Union[None, int, torch.Generator] = None,
    chunk: int = 64,
    bound_sigmas: float = 0.0,
) -> FundamentalFit:
    """Robust fundamental matrices of ``P`` problems ``(P, K, 2)`` at once (see module doc).

    ``threshold`` is on the Sampson distance in pixels. Problems with fewer than 8 real rows
    fail (``success=False``, zero ``F``, no inliers). Problems of very different sizes are fitted
    in blocks of similar size on their compacted real rows (a ragged batch is not padded to its
    largest problem); a problem's result does not depend on the rest of the batch.

    ``bound_sigmas``: 0 (default) bounds the search by the inliers within ``threshold``. Above 0,
    round 2's iteration bound counts round 1's model's inliers within the problem's
    noise-adaptive gate instead (:func:`~depthguided_torch.core.noise.noise_adaptive_gate`:
    ``bound_sigmas`` times the keypoint noise estimated from that model's Sampson distances, at
    least ``threshold``, at most 2.25 ``threshold``); models are still scored at ``threshold``.
    A threshold that is tight for the keypoints' noise undercounts the inliers, and the bound
    grows with the inverse 8th power of their share (at 1.2 px of noise and a 2 px threshold
    several times the hypotheses an all-inlier sample needs). Where the noise is low the gate
    is ``threshold``: the same models as with 0.
    """
    if not isinstance(src, torch.Tensor) or src.ndim != 3 or src.shape[-1] != 2 or src.shape != getattr(dst, "shape", None):
        raise InvalidInputError(f"src and dst must be tensors of the same shape (P, K, 2), got {describe(src)} and {describe(dst)}")
    check_positive("threshold", threshold)
    check_positive("bound_sigmas", bound_sigmas, allow_zero=True)
    seed = resolve_seed(seed)
    P, K, _ = src.shape
    device = src.device
    dtype = torch.float64 if src.dtype == torch.float64 else torch.float32
    mask = torch.ones(P, K, dtype=torch.bool, device=device) if mask is None else mask
    kw = dict(threshold=threshold, confidence=confidence, max_iters=max_iters, seed=seed, chunk=chunk, bound_sigmas=bound_sigmas)
    n_cpu = mask.sum(-1).cpu()  # one host sync: the block plan
    blocks = _plan_blocks(n_cpu)
    if len(blocks) == 1 and len(blocks[0][0]) == P and blocks[0][1] == K:
        return _fit_block(src, dst, mask, **kw, mixed=blocks[0][2])
    F = torch.zeros(P, 3, 3, dtype=dtype, device=device)
    inl = torch.zeros(P, K, dtype=torch.bool, device=device)
    success = torch.zeros(P, dtype=torch.bool, device=device)
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)  # real rows first, in order
    for ids, width, mixed in blocks:
        ids = ids.to(device)
        rows = order[ids, :width]
        at = (ids[:, None].expand_as(rows), rows)
        part = _fit_block(src[at], dst[at], mask[at], **kw, mixed=mixed)
        F = F.index_put((ids,), part.F.to(dtype))
        inl[at] = part.inliers
        success[ids] = part.success
    return FundamentalFit(F, inl, inl.sum(-1), success)


def _plan_blocks(n_cpu: torch.Tensor):
    """Problems with at least 8 rows in blocks of similar size: ``(ids, width, mixed)`` (host
    tensors; ``mixed``: the block is preemptively scored, ``width > 2 * _PRESCORE_ROWS``, and
    also holds problems of at most that many rows, which :func:`_score_hypotheses` then scores
    as they are scored alone)."""
    ids = torch.nonzero(n_cpu >= 8)[:, 0]
    if ids.numel() == 0:
        return []
    order = ids[torch.argsort(n_cpu[ids], stable=True)]
    sizes = n_cpu[order]
    # a new block where the size more than doubles (vectorised: size classes by log2)
    cls = torch.floor(torch.log2(sizes.double() / float(sizes[0]))).long()
    _, per = torch.unique_consecutive(cls, return_counts=True)
    blocks, start = [], 0
    for c in per.tolist():
        width = int(sizes[start + c - 1])
        blocks.append((order[start : start + c], width, int(sizes[start]) <= 2 * _PRESCORE_ROWS < width))
        start += c
    return blocks


#: (problem, hypothesis, row) scores per slice of a chunk at most on the CPU (see :func:`_fit_block`)
SCORE_ELEMENTS = 2**18
#: the same on other devices (GPU memory of a round's scores)
SCORE_ELEMENTS_DEVICE = 2**26

#: preemptive scoring: where problems have more than twice ``_PRESCORE_ROWS`` rows, every
#: hypothesis of a chunk is first scored on ``_PRESCORE_ROWS`` rows spread evenly over the
#: problem's real rows, and only the ``_PRESCORE_KEEP`` best of the chunk on all rows (the
#: others count -1): scoring costs ``C m + t K`` instead of ``C K`` per problem (3x less at
#: 1000 rows, 13x at 20000). A hypothesis that wins on all rows but misses the chunk's top 4
#: on 256 is rare, and the inlier refit that follows absorbs it.
_PRESCORE_ROWS = 256
_PRESCORE_KEEP = 4

#: 8-point refits of round 1's winner on its inliers (LO-RANSAC's local optimisation), iterated,
#: each kept where it has more inliers: the noisier the keypoints, the more a minimal model
#: undercounts its inliers and the longer the search that its count bounds. Three instead of one
#: (session 19, docs/performance.md): at 1.2 px of keypoint noise round 2 needs about half the
#: chunks (session 16), verify in 2D 0.79-0.83x the time (0.91-0.94x at 0.7 px, 1.02x at 0.3 px);
#: the hard scenes' F1 within +-0.004 a set (mean +0.0003), AdelaideRMF -0.0007 (one pair)
_ROUND1_REFITS = 3


def _scoring_features(src, dst, rows):
    """:func:`sampson_features` ``(P, K, 15)`` of the pixel rows ``src``/``dst (P, K, 2)``, NaN
    where ``rows`` is False: a NaN row's Sampson distance is NaN and counts as no model's inlier,
    so that counting needs no row mask. Computed once per block; the search's scoring gathers them."""
    X = sampson_features(src, dst)
    return torch.where(rows[..., None], X, torch.full((), float("nan"), dtype=X.dtype, device=X.device))


def _inlier_counts(Fp, features, thr2):
    """Inlier counts ``(A, C)`` of pixel-space ``Fp (A, C, 3, 3)`` on the rows of
    ``features (A, K, 15)`` (:func:`_scoring_features`: NaN rows never count)."""
    err = sampson_distance_sq_many(Fp, None, None, features)
    return torch.count_nonzero(err <= thr2[:, None, None], dim=-1)


def _score_hypotheses(act, seed, n, done, C, chunk, sc, dc, feat_c, rows, thr2, to_pixels, dtype, mixed=False):
    """Hypotheses ``done .. done + C - 1`` of the problems ``act`` (``C / chunk`` chunks of
    ``chunk`` from ``done``): normalised ``F (A, C, 3, 3)`` and their inlier counts ``(A, C)``
    (-1 for a non-finite model, and for the hypotheses that preemptive scoring drops: it keeps
    the best ``_PRESCORE_KEEP`` of every chunk). ``mixed``: the block (wider than
    ``2 * _PRESCORE_ROWS``) also holds problems of at most that many rows, which are scored on
    all of them as alone (see :func:`_prescore_rows`). ``feat_c``: the block's
    :func:`_scoring_features` of its compacted pixel rows (``rows`` real)."""
    A, K = len(act), feat_c.shape[1]
    idx = sample_indices(seed, n[act], done, C, m=8, salt=0x68E31DA4)

    def g(pts):
        return pts[act].gather(1, idx.reshape(A, -1, 1).expand(-1, -1, 2)).reshape(A, C, 8, 2)

    Fc = solve_eight_point(eight_point_system(g(sc), g(dc))).to(dtype)
    Fp = to_pixels(Fc, act)
    Fp = Fp / Fp.flatten(-2).norm(dim=-1).clamp_min(1e-30)[..., None, None]
    finite = torch.isfinite(Fc).all(-1).all(-1)
    feat_a, thr2_a = feat_c.index_select(0, act), thr2[act]
    if K <= 2 * _PRESCORE_ROWS or chunk <= _PRESCORE_KEEP:
        count = _inlier_counts(Fp, feat_a, thr2_a)
        return Fc, torch.where(finite, count, torch.full_like(count, -1))
    t = _PRESCORE_KEEP
    sub, sub_rows = _prescore_rows(n[act], rows[act], mixed)
    feat_sub = feat_a.gather(1, sub[..., None].expand(-1, -1, feat_a.shape[-1]))
    feat_sub = torch.where(sub_rows[..., None], feat_sub, torch.full((), float("nan"), dtype=feat_sub.dtype, device=feat_sub.device))
    pre = _inlier_counts(Fp, feat_sub, thr2_a)
    pre = torch.where(finite, pre, torch.full_like(pre, -1))
    nch = -(-C // chunk)
    pad = nch * chunk - C  # the last chunk may be short (max_iters): pads rank last and are dropped
    pre = torch.cat([pre, torch.full((A, pad), -2, dtype=pre.dtype, device=act.device)], 1) if pad else pre
    local = torch.sort(pre.view(A, nch, chunk), dim=-1, descending=True, stable=True).indices[..., :t]  # ties: first
    top = (local + chunk * torch.arange(nch, device=act.device)[:, None]).reshape(A, nch * t)
    real = top < C
    top_c = top.clamp(max=C - 1)
    count_t = _inlier_counts(Fp.gather(1, top_c[..., None, None].expand(-1, -1, 3, 3)), feat_a, thr2_a)
    count_t = torch.where(finite.gather(1, top_c) & real, count_t, torch.full_like(count_t, -1))
    count = torch.full((A, nch * chunk), -1, dtype=count_t.dtype, device=act.device).scatter(1, top, count_t)
    return Fc, count[:, :C]


def _prescore_rows(n, rows, mixed):
    """The rows ``(A, m)`` on which preemptive scoring scores every hypothesis, and which of them
    count: ``_PRESCORE_ROWS`` real rows spread evenly; in a ``mixed`` block (``m`` twice that) a
    problem of at most ``2 * _PRESCORE_ROWS`` rows takes all of them instead. Its prescores are
    then its exact counts, and the best of each chunk (all that the search reads of a chunk) is
    among the ``_PRESCORE_KEEP`` it keeps: the result it gets alone, fully scored."""
    K, m = rows.shape[1], _PRESCORE_ROWS
    j = torch.arange(2 * m if mixed else m, device=n.device)
    sub = ((j[None].double() + 0.5) * n[:, None].double() / m).long().clamp(max=K - 1)  # spread evenly
    if not mixed:
        return sub, rows.gather(1, sub)
    small = (n <= 2 * m)[:, None]
    sub = torch.where(small, j[None], sub)
    return sub, rows.gather(1, sub) & (small | (j[None] < m))


def _scored_per_problem(C: int, K: int, chunk: int, mixed: bool = False) -> int:
    """(hypothesis, row) scores per problem of :func:`_score_hypotheses` for ``C`` hypotheses on
    ``K`` rows: all of them, or with preemptive scoring ``_PRESCORE_ROWS`` rows (twice as many
    in a ``mixed`` block) for every hypothesis and all rows for the ``_PRESCORE_KEEP`` best of
    each chunk."""
    if K <= 2 * _PRESCORE_ROWS or chunk <= _PRESCORE_KEEP:
        return C * K
    return C * _PRESCORE_ROWS * (2 if mixed else 1) + -(-C // chunk) * _PRESCORE_KEEP * K


def _score_in_slices(ids, seed, n, done, C, chunk, sc, dc, feat_c, rows, thr2, to_pixels, dtype, mixed=False):
    """:func:`_score_hypotheses` of the problems ``ids`` in slices of about ``SCORE_ELEMENTS``
    (problem, hypothesis, row) scores on the CPU (cache-sized temporaries), ``SCORE_ELEMENTS_DEVICE``
    elsewhere; every problem's numbers are its own either way."""
    K = feat_c.shape[1]
    budget = SCORE_ELEMENTS if ids.device.type == "cpu" else SCORE_ELEMENTS_DEVICE
    step = max(1, budget // _scored_per_problem(C, K, chunk, mixed))
    parts = [_score_hypotheses(ids[a : a + step], seed, n, done, C, chunk, sc, dc, feat_c, rows, thr2, to_pixels, dtype, mixed)
             for a in range(0, ids.numel(), step)]
    return parts[0] if len(parts) == 1 else (torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]))


def _plan_round(need, device):
    """Round 2's groups ``(ids, chunks)`` from every problem's chunks still needed (a host list):
    problems in power-of-2 classes of need, each group running its largest need (so no problem
    runs more than twice the chunks it needs, and one problem alone runs exactly its own)."""
    classes = {}
    for p, c in enumerate(need):
        if c > 0:
            classes.setdefault((c - 1).bit_length(), []).append(p)
    return [(torch.tensor(ps, device=device), max(need[p] for p in ps)) for _, ps in sorted(classes.items())]


def _sequential_winner(Fc, count, best, best_F, n, done, chunk, bound_of, own):
    """The best model after the chunks of ``Fc (G, C, 3, 3)`` / ``count (G, C)`` (hypotheses
    from ``done``), exactly as a chunk-by-chunk search would end: a chunk's best replaces the
    model where it has more inliers, and a problem stops after the first chunk at which its
    iteration bound is reached, or after its own ``own (G,)`` chunks of the plan (later chunks
    are ignored: they were evaluated only because the problem's group runs its largest need, and
    reading them would make a problem's result depend on its batch-mates). No host syncs."""
    G, C = count.shape
    nch = -(-C // chunk)
    pad = nch * chunk - C
    cnt = torch.cat([count, torch.full((G, pad), -2, dtype=count.dtype, device=count.device)], 1) if pad else count
    cb, jb = cnt.view(G, nch, chunk).max(-1)  # each chunk's best, first index on ties
    run = torch.cummax(torch.maximum(cb, best[:, None]), dim=1).values  # the best after each chunk
    done_c = torch.clamp(done + chunk * (torch.arange(nch, device=count.device) + 1), max=done + C)
    # without bound_sigmas the bound stops a problem within its plan; with it the plan may end first
    stop = (bound_of(run, n[:, None]) <= done_c) | (torch.arange(1, nch + 1, device=count.device)[None] >= own[:, None])
    last = torch.where(stop.any(1), stop.int().argmax(1), torch.full_like(best, nch - 1))
    cb = torch.where(torch.arange(nch, device=count.device)[None] <= last[:, None], cb, torch.full_like(cb, -2))
    final = torch.maximum(best, cb.amax(1))
    first = (cb == final[:, None]).int().argmax(1)  # the first chunk that reached it
    j = jb.gather(1, first[:, None])[:, 0] + chunk * first
    improved = final > best
    F_new = Fc[torch.arange(G, device=count.device), j].double()
    return final, torch.where(improved[:, None, None], F_new, best_F)


def _fit_block(src, dst, mask, *, threshold, confidence, max_iters, seed, chunk, bound_sigmas=0.0, mixed=False) -> FundamentalFit:
    P, K, _ = src.shape
    device = src.device
    dtype = torch.float64 if src.dtype == torch.float64 else torch.float32
    mask = torch.ones(P, K, dtype=torch.bool, device=device) if mask is None else mask
    src = torch.where(mask[..., None], src.to(dtype), torch.zeros((), dtype=dtype, device=device))
    dst = torch.where(mask[..., None], dst.to(dtype), torch.zeros((), dtype=dtype, device=device))
    n = mask.sum(-1)
    T0, T1 = normalization_transform(src, mask), normalization_transform(dst, mask)
    s, d = apply_transform(T0, src), apply_transform(T1, dst)
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)
    compact = lambda pts: pts.gather(1, order[..., None].expand(-1, -1, 2))
    sc, dc, src_c, dst_c = compact(s), compact(d), compact(src), compact(dst)
    rows = torch.arange(K, device=device)[None] < n[:, None]
    feat_c = _scoring_features(src_c, dst_c, rows)
    thr2 = torch.full((P,), float(threshold) ** 2, dtype=dtype, device=device)
    to_pixels = lambda Fn, a: T1[a].transpose(-1, -2)[:, None] @ Fn @ T0[a][:, None]
    best_F = torch.zeros(P, 3, 3, dtype=torch.float64, device=device)
    best = torch.full((P,), -1, dtype=torch.long, device=device)
    score = lambda ids, done, C: _score_in_slices(ids, seed, n, done, C, chunk, sc, dc, feat_c, rows, thr2, to_pixels, dtype, mixed)
    bound_of = lambda best_, n_: iteration_bound(best_, n_, confidence, max_iters, sample_size=8)
    everyone = torch.arange(P, device=device)

    def pix(Fn):
        """A normalised model in pixel units, unit Frobenius norm."""
        Fp = to_pixels(Fn[:, None], everyone)[:, 0]
        return Fp / Fp.flatten(-2).norm(dim=-1).clamp_min(1e-30)[:, None, None]

    A = eight_point_system(s, d)  # the 8-point system of all rows (local optimisation, refit)
    with torch.no_grad():
        # round 1: the first chunk of every problem (a block's problems all have 8 rows or more)
        C = min(chunk, max_iters)
        Fc, count = score(everyone, 0, C)
        best, j = count.max(1)
        best_F = torch.where((best > -1)[:, None, None], Fc[everyone, j].double(), best_F)  # -1: no finite model yet
        done = C
        # local optimisation of round 1's winner: up to _ROUND1_REFITS 8-point refits on its
        # inliers, each kept where it has more inliers; the result is the model to beat, and
        # round 2's bound comes from its count (a minimal sample's model undercounts: the noise
        # of its 8 rows tilts it, the more so the noisier the keypoints)
        inl = (sampson_distance_sq(pix(best_F.to(dtype)), src, dst) <= thr2[:, None]) & mask
        for step in range(_ROUND1_REFITS):
            F_lo = solve_eight_point(A, inl.to(dtype)).to(dtype)
            inl_lo = (sampson_distance_sq(pix(F_lo), src, dst) <= thr2[:, None]) & mask
            lo = inl_lo.sum(-1)
            better = (best >= 8) & (lo > best) & torch.isfinite(F_lo).flatten(-2).all(-1)
            best, best_F = torch.where(better, lo, best), torch.where(better[:, None, None], F_lo.double(), best_F)
            if step + 1 < _ROUND1_REFITS:  # the next refit's inliers
                inl = torch.where(better[:, None], inl_lo, inl)
        # round 2: the chunks a problem may still need (its bound only shrinks as its best
        # model improves), planned from one host read; with bound_sigmas, from the count of
        # round 1's model's inliers at the problem's noise-adaptive gate
        bound_count = best
        if bound_sigmas:
            err = sampson_distance_sq(pix(best_F.to(dtype)), src, dst).double()
            gate, _ = noise_adaptive_gate(err, mask, float(threshold), 1.5 * float(threshold), float(bound_sigmas))
            wide = ((err <= gate.square()) & mask).sum(-1)
            bound_count = torch.where(best >= 8, torch.maximum(best, wide), best)
        need = torch.ceil((bound_of(bound_count, n) - done).clamp_min(0) / chunk).long()
        groups = _plan_round(need.tolist(), device) if done < max_iters else []
        for ids, chunks in groups:
            Fc, count = score(ids, done, min(chunks * chunk, max_iters - done))
            best[ids], best_F[ids] = _sequential_winner(Fc, count, best[ids], best_F[ids], n[ids], done, chunk, bound_of, need[ids])
    # refine on the inliers (8-point), a few iterations; a refit replaces the model
    # when it lowers the truncated squared Sampson error (MSAC score) of all rows
    F = pix(best_F.to(dtype))
    refit = lambda w: pix(solve_eight_point(A, w.to(dtype)).to(dtype))
    F, err, _ = refine_on_inliers(F, sampson_distance_sq(F, src, dst), refit, src, dst, mask, thr2[:, None], best >= 8)
    inl = (err <= thr2[:, None]) & mask
    success = (best >= 8) & (inl.sum(-1) >= 8)
    inl = inl & success[:, None]
    return FundamentalFit(torch.where(success[:, None, None], F, torch.zeros_like(F)), inl, inl.sum(-1), success)


def msac_cost(err2: torch.Tensor, rows: torch.Tensor, thr2) -> torch.Tensor:
    """The truncated squared error ``err2 (..., K)`` summed over ``rows`` -> ``(...)`` (``thr2`` a
    number or a tensor that broadcasts)."""
    return torch.where(rows, err2.clamp(max=thr2), torch.zeros_like(err2)).sum(-1)


def refine_on_inliers(F, err, refit, src, dst, mask, thr2, usable, iters: int = 3):
    """Pixel-space models ``F (P, 3, 3)`` with their squared Sampson distances ``err (P, K)`` on
    ``src, dst``, refined by ``iters`` refits on their inliers within ``thr2`` (``refit``: inlier
    mask -> pixel-space models), each kept where it lowers the MSAC cost of the real rows
    ``mask`` (and the problem is ``usable``). Returns ``(F, err, cost)``."""
    cost = msac_cost(err, mask, thr2)
    for _ in range(iters):
        F2 = refit((err <= thr2) & mask)
        err2 = sampson_distance_sq(F2, src, dst)
        cost2 = msac_cost(err2, mask, thr2)
        ok = usable & (cost2 <= cost) & torch.isfinite(F2).flatten(-2).all(-1)
        F = torch.where(ok[:, None, None], F2, F)
        err, cost = torch.where(ok[:, None], err2, err), torch.where(ok, cost2, cost)
    return F, err, cost
