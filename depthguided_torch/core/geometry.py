"""Homography geometry on batched, masked point sets.

Pixel convention (used everywhere in this package)
--------------------------------------------------
Points are ``(x, y)`` pixel coordinates, ``x`` to the right (column) and ``y`` down (row).
Integer coordinates are pixel *centres*: the top-left pixel covers ``[-0.5, 0.5]^2`` and its
centre is ``(0, 0)``; an image of width ``W`` spans ``x`` in ``[-0.5, W - 0.5]``. This is
OpenCV's keypoint convention, so coordinates from ``cv2`` or kornia can be used unchanged.

A homography ``H`` maps image-0 points to image-1 points: ``dst ~ H @ [x, y, 1]^T``.
Correspondence batches are ``(P, K, 2)`` tensors with a ``(P, K)`` bool mask (True = real row;
padding holds finite zeros).
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch

__all__ = [
    "normalization_transform",
    "apply_transform",
    "project",
    "transfer_error_sq",
    "transfer_error_terms",
    "homography_from_4",
    "sample_is_good",
    "solve_minimal",
    "solve_minimal_planar",
    "weighted_dlt",
    "denormalize_homography",
]


def _norm(x: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last dim: what ``x.norm(dim=-1)`` runs, without its Python
    dispatch layers (they cost more than the kernel on small tensors)."""
    return torch.linalg.vector_norm(x, 2, -1)


def row_sum(x: torch.Tensor) -> torch.Tensor:
    """Sum over the last (rows) dimension that zero padding anywhere does not change, bit for bit.

    ``torch.sum`` reduces in vectorised blocks, so appending or interleaving zeros changes its
    rounding; a running sum adds them exactly. Used wherever padded rows meet a float reduction
    whose result decides a mask (a problem's masks must not depend on its padding).
    """
    if x.shape[-1] == 0:
        return x.sum(-1)
    return torch.cumsum(x, dim=-1)[..., -1]


def cross_matrix(v: torch.Tensor) -> torch.Tensor:
    """``[v]_x (..., 3, 3)`` of ``v (..., 3)``: ``[v]_x w = v x w``."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).view(*v.shape[:-1], 3, 3)


def hartley_normalize(points: torch.Tensor, weights: Optional[torch.Tensor]):
    """Hartley-normalised points ``(P, K, 2)``, weighted centroids ``(P, 2)`` and scales ``(P,)``
    (see :func:`normalization_transform`); ``weights`` are in the points' dtype, None: all ones
    (the same numbers without the multiplications by one)."""
    P, K = points.shape[:2]
    if weights is None and K >= 2**24:  # a running sum of ones would saturate in float32
        weights = torch.ones(P, K, dtype=points.dtype, device=points.device)
    if weights is None:
        total = torch.full((P,), float(K), dtype=points.dtype, device=points.device).clamp_min(torch.finfo(points.dtype).tiny)
        centre = row_sum(points.transpose(-1, -2)) / total[:, None]  # (P, 2)
    else:
        total = row_sum(weights).clamp_min(torch.finfo(points.dtype).tiny)
        centre = row_sum((points * weights[..., None]).transpose(-1, -2)) / total[:, None]  # (P, 2)
    diff = points - centre[:, None]
    dist = _norm(diff)  # norm: no overflow of the squares
    mean_dist = row_sum(dist if weights is None else dist * weights) / total
    scale = torch.where(mean_dist > 1e-12, (2.0**0.5) / mean_dist.clamp_min(1e-12), 1.0)
    return diff * scale[:, None, None], centre, scale


def similarity_matrices(centre: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``(P, 3, 3)`` matrices ``[[s, 0, -s cx], [0, s, -s cy], [0, 0, 1]]``."""
    zero, one = torch.zeros_like(scale), torch.ones_like(scale)
    shift = -scale[:, None] * centre
    return torch.stack([scale, zero, shift[:, 0], zero, scale, shift[:, 1], zero, zero, one], dim=-1).reshape(-1, 3, 3)


def normalization_transform(points: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Hartley normalisation of weighted point sets.

    Args:
        points: ``(P, K, 2)``.
        weights: ``(P, K)`` non-negative (a bool mask works as 0/1 weights).

    Returns:
        ``(P, 3, 3)`` similarity ``T`` that moves the weighted centroid to the origin and scales
        the weighted mean distance to ``sqrt(2)``. Empty or single-point sets get a pure
        translation (scale 1), so ``T`` is always finite and invertible.
    """
    _, centre, scale = hartley_normalize(points, weights.to(points.dtype))
    return similarity_matrices(centre, scale)


def apply_transform(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a similarity ``(P, 3, 3)`` (no projective part) to ``(P, K, 2)`` points."""
    return points @ T[:, :2, :2].transpose(-1, -2) + T[:, None, :2, 2]


def project(H: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Project ``(..., K, 2)`` points with ``(..., 3, 3)`` homographies (broadcast over ``...``)."""
    uvw = torch.matmul(points, H[..., :, :2].transpose(-1, -2)) + H[..., None, :, 2]  # (..., K, 3)
    w = uvw[..., 2:]
    w = torch.where(w.abs() < 1e-12, 1e-12, w)
    return uvw[..., :2] / w


def transfer_error_sq(H: torch.Tensor, src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """Squared forward transfer error ``||dst - project(H, src)||^2``.

    Shapes:
        H ``(P, C, 3, 3)`` (C hypotheses per problem) with src, dst ``(P, K, 2)`` -> ``(P, C, K)``;
        or H ``(P, 3, 3)`` -> ``(P, K)``.
    """
    if H.ndim == 4:
        num, den = transfer_error_terms(H, src, dst)
        return num / den.clamp_min(1e-24)
    diff = project(H, src) - dst
    return diff[..., 0].square() + diff[..., 1].square()


def transfer_error_terms(
    H: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, den_scale: Optional[torch.Tensor] = None
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Numerator and denominator of the squared transfer error of many hypotheses.

    ``err^2 = num / den`` with ``num = (u - x' w)^2 + (v - y' w)^2`` and ``den = w^2`` where
    ``(u, v, w) = H @ (x, y, 1)``; comparing ``num <= t^2 den`` avoids a division. The residuals
    ``u - x' w`` and ``v - y' w`` are linear in the row features
    ``(x, y, 1, x'x, x'y, x', y'x, y'y, y')``, so one batched matrix product evaluates them and
    ``w`` for all hypotheses on all rows.

    Shapes:
        H ``(P, C, 3, 3)``, src, dst ``(P, K, 2)`` -> num, den ``(P, C, K)``. ``den_scale``
        ``(P,)``, optional: ``den`` becomes ``(den_scale * w)^2`` (pass ``t`` to compare
        ``num <= den`` against the threshold ``t`` without another pass over the rows).
    """
    P, C = H.shape[:2]
    K = src.shape[1]
    p = torch.cat([src, torch.ones_like(src[..., :1])], dim=-1)  # (P, K, 3)
    feats = torch.cat([p, p * dst[..., :1], p * dst[..., 1:]], dim=-1).transpose(1, 2)  # (P, 9, K)
    h0, h1, h2 = H.unbind(-2)  # (P, C, 3) rows of every hypothesis
    z = torch.zeros_like(h0)
    hw = h2 if den_scale is None else h2 * den_scale[:, None, None]
    coef = torch.cat([h0, -h2, z, h1, z, -h2, hw, z, z], dim=-1)  # (P, C, 27): 3 rows of 9 coefficients
    e = (coef.reshape(P, C * 3, 9) @ feats).reshape(P, C, 3, K)
    eu, ev, w = e.unbind(2)
    if torch.is_grad_enabled() and e.requires_grad:
        return eu.square().addcmul_(ev, ev), w.square()
    # no autograd: square in place, so that a chunk of hypotheses allocates one large buffer
    return eu.square_().addcmul_(ev, ev), w.square_()


def _triple_areas(p4: torch.Tensor) -> torch.Tensor:
    """Signed doubled areas ``(..., 4)`` of the triples (0,1,2), (0,1,3), (0,2,3), (1,2,3) of
    4-point samples ``(..., 4, 2)`` (the determinants of their homogeneous coordinates)."""
    # a_t = p_j - p_i and b_t = p_k - p_i of triple t = (i, j, k), b with x and y swapped:
    # area_t = a_x b_y - a_y b_x, the same products as four separate cross products (fewer ops)
    f = p4.flatten(-2)  # (..., 8): x0 y0 x1 y1 ...
    ia, ib, io, iso = _area_index(f.device)
    prod = (f.index_select(-1, ia) - f.index_select(-1, io)) * (f.index_select(-1, ib) - f.index_select(-1, iso))
    return prod[..., :4] - prod[..., 4:]  # the a_x b_y terms of the 4 triples, then the a_y b_x ones


_AREA_INDEX = {}


def _area_index(device):
    if device not in _AREA_INDEX:
        with torch.inference_mode(False):
            j, k, i = (1, 1, 2, 2), (2, 3, 3, 3), (0, 0, 0, 1)
            xy = lambda pts: torch.tensor([2 * q + c for c in (0, 1) for q in pts], device=device)
            yx = lambda pts: torch.tensor([2 * q + c for c in (1, 0) for q in pts], device=device)
            _AREA_INDEX[device] = (xy(j), yx(k), xy(i), yx(i))
    return _AREA_INDEX[device]


_LAMBDA_TERMS = {}


def _lambda_terms(device, dtype):
    """Index and signs that pick ``lambda = (A123, -A023, A013)`` from the 4 triple areas."""
    key = (device, dtype)
    if key not in _LAMBDA_TERMS:
        with torch.inference_mode(False):
            _LAMBDA_TERMS[key] = (torch.tensor([3, 2, 1], device=device), torch.tensor([1.0, -1.0, 1.0], dtype=dtype, device=device))
    return _LAMBDA_TERMS[key]


def _sample_scale_sq(p4: torch.Tensor) -> torch.Tensor:
    """Squared size ``(...)`` of 4-point samples: the largest squared distance from point 0."""
    d = p4[..., 1:, :] - p4[..., :1, :]
    d2 = d[..., 0].square() + d[..., 1].square()  # (reductions over tiny last dims are slow)
    return torch.maximum(torch.maximum(d2[..., 0], d2[..., 1]), d2[..., 2])


def _good_from_areas(pairs4, areas, rel_eps):
    """Non-degenerate samples ``(...)`` from the stacked samples ``(2, ..., 4, 2)`` (src, dst)
    and their triple areas ``(2, ..., 4)``."""
    tol = (rel_eps * _sample_scale_sq(pairs4) + torch.finfo(pairs4.dtype).tiny)[..., None]
    ok = (areas.abs() > tol).all(0) & (areas[0] * areas[1] > 0)
    return ok.all(-1)


def sample_is_good(src4: torch.Tensor, dst4: torch.Tensor, rel_eps: float = 1e-6) -> torch.Tensor:
    """Reject degenerate minimal samples.

    A sample of 4 correspondences ``(..., 4, 2)`` is good when no three points are collinear in
    either image (triangle area above ``rel_eps`` times the squared size of the sample) and every
    triple keeps its orientation (the homography does not fold the plane, as OpenCV's sample
    check requires).

    Returns:
        ``(...)`` bool.
    """
    pairs4 = torch.stack([src4, dst4])
    return _good_from_areas(pairs4, _triple_areas(pairs4), rel_eps)


def _columns_adjugate(p4: torch.Tensor) -> torch.Tensor:
    """Adjugate ``(..., 3, 3)`` of ``M = [c0 c1 c2]`` with columns the homogeneous points 0-2:
    its rows are ``c1 x c2``, ``c2 x c0`` and ``c0 x c1``."""
    x, y = p4[..., :3, 0], p4[..., :3, 1]
    xs, ys = x.roll(-1, -1), y.roll(-1, -1)  # point i + 1
    xt, yt = x.roll(-2, -1), y.roll(-2, -1)  # point i + 2
    return torch.stack([ys - yt, xt - xs, xs * yt - xt * ys], dim=-1)  # row i = c_{i+1} x c_{i+2}


def _homography_from_areas(src4, dst4, areas):
    """``H = B_dst adj(B_src)`` with the projective bases ``B = M diag(lambda)``,
    ``lambda = adj(M) p3 = (A123, -A023, A013)``: ``H = M_dst diag(g) adj(M_src)`` with
    ``g_i = lambda_dst_i * prod_{j != i} lambda_src_j``. ``areas``: ``(2, ..., 4)`` triple areas
    of ``src4`` and ``dst4``."""
    index, sign = _lambda_terms(areas.device, areas.dtype)
    ls, ld = (areas.index_select(-1, index) * sign).unbind(0)
    g = ld * ls.roll(-1, -1) * ls.roll(-2, -1)  # (..., 3)
    Md = torch.cat([dst4[..., :3, :], torch.ones_like(dst4[..., :3, :1])], dim=-1).transpose(-1, -2)
    H = (Md * g[..., None, :]) @ _columns_adjugate(src4)
    return H / _norm(H.flatten(-2)).clamp_min(1e-30)[..., None, None]


def homography_from_4(src4: torch.Tensor, dst4: torch.Tensor) -> torch.Tensor:
    """Closed-form homography from 4 correspondences ``(..., 4, 2)`` -> ``(..., 3, 3)``.

    Uses the projective-basis construction ``H = B_dst @ adj(B_src)`` written out with the
    samples' triangle areas (no SVD, fully batched). The result is scaled to unit Frobenius norm.
    Degenerate samples give non-finite or meaningless matrices; filter them with
    :func:`sample_is_good` first.
    """
    return _homography_from_areas(src4, dst4, _triple_areas(torch.stack([src4, dst4])))


def solve_minimal(src4: torch.Tensor, dst4: torch.Tensor, rel_eps: float = 1e-6) -> Tuple[torch.Tensor, torch.Tensor]:
    """:func:`homography_from_4` and :func:`sample_is_good` in one pass (they share the samples'
    triangle areas, computed for ``src4`` and ``dst4`` stacked). Returns ``H (..., 3, 3)`` and
    ``good (...)``; ``good`` also requires a finite ``H``."""
    pairs4 = torch.stack([src4, dst4])
    areas = _triple_areas(pairs4)
    H = _homography_from_areas(src4, dst4, areas)
    good = _good_from_areas(pairs4, areas, rel_eps) & torch.isfinite(H.flatten(-2).sum(-1))
    return H, good


def solve_minimal_planar(samples: torch.Tensor, rel_eps: float = 1e-6) -> Tuple[torch.Tensor, torch.Tensor]:
    """:func:`solve_minimal` on samples laid out planar: ``(2, 4, 2, ...)`` (src / dst, point,
    x / y, then the batch), bit for bit the same ``H (..., 3, 3)`` and ``good (...)``.

    With the batch last every op runs on long contiguous rows; the ``(..., 4, 2)`` layout makes
    each op work on tiny trailing dimensions, which is several times slower on CPU for the
    thousands of hypotheses of a search chunk. ``H = M_dst diag(g) adj(M_src)`` is summed in the
    order of the small-matrix ``bmm`` kernel that :func:`_homography_from_areas` uses
    (``((p0 + p1) + p2)``), and the normalisation runs in the usual layout."""
    f = samples.reshape(2, 8, *samples.shape[3:])  # x0 y0 x1 y1 ... of src and of dst
    ia, ib, io, iso = _area_index(f.device)
    prod = (f.index_select(1, ia) - f.index_select(1, io)) * (f.index_select(1, ib) - f.index_select(1, iso))
    areas = prod[:, :4] - prod[:, 4:]  # (2, 4, ...) triple areas of src and dst
    # degenerate samples: as _good_from_areas
    dx, dy = (samples[:, 1:] - samples[:, :1]).unbind(2)
    d0, d1, d2 = (dx.square() + dy.square()).unbind(1)  # (2, ...) each
    size_sq = torch.maximum(torch.maximum(d0, d1), d2)
    tol = (rel_eps * size_sq + torch.finfo(samples.dtype).tiny)[:, None]
    ok = ((areas.abs() > tol).all(0) & (areas[0] * areas[1] > 0)).all(0)
    # the homography: as _homography_from_areas
    index, sign = _lambda_terms(areas.device, areas.dtype)
    ls, ld = (areas.index_select(1, index) * sign.view(3, *([1] * (areas.ndim - 2)))).unbind(0)
    g = ld * ls.roll(-1, 0) * ls.roll(-2, 0)  # (3, ...)
    (x, y), (xd, yd) = (pts.unbind(1) for pts in samples[:, :3].unbind(0))  # points 0-2: (3, ...)
    md_g = torch.stack([xd * g, yd * g, g])  # (3 rows, 3 columns j, ...): M_dst diag(g)
    xs, ys, xt, yt = x.roll(-1, 0), y.roll(-1, 0), x.roll(-2, 0), y.roll(-2, 0)
    adj = torch.stack([ys - yt, xt - xs, xs * yt - xt * ys], dim=1)  # (3 rows j, 3 columns, ...)
    t0, t1, t2 = (md_g[:, :, None] * adj[None]).unbind(1)  # (3, 3, ...) for j = 0, 1, 2
    H = t0 + t1 + t2
    H = H.movedim((0, 1), (-2, -1)).contiguous()
    H = H / _norm(H.flatten(-2)).clamp_min(1e-30)[..., None, None]
    return H, ok & torch.isfinite(H.flatten(-2).sum(-1))


def weighted_dlt(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Weighted, normalised direct linear transform, batched over problems.

    Each correspondence contributes its two DLT rows scaled by ``sqrt(weight)``; the homography
    is the eigenvector of the smallest eigenvalue of the 9x9 normal matrix, computed in float64
    in Hartley-normalised coordinates. Differentiable w.r.t. ``src``, ``dst`` and ``weights``.

    Args:
        src, dst: ``(P, K, 2)``.
        weights: ``(P, K)`` non-negative; padding must have weight 0.

    Returns:
        H ``(P, 3, 3)`` in pixel coordinates (``H[2, 2] = 1`` where possible, else unit norm)
        in the dtype of ``src``, and ``ok (P,)`` bool: at least 4 positive weights and a finite,
        well-conditioned solution.
    """
    out_dtype = src.dtype
    src64, dst64, w64 = src.double(), dst.double(), weights.double()
    s, cs, ss = hartley_normalize(src64, w64)
    d, cd, sd = hartley_normalize(dst64, w64)
    # DLT rows per correspondence with q = (x, y, 1): a = (-q, 0, u q), b = (0, -q, v q), so the
    # normal matrix M = sum_k w_k (a a^T + b b^T) has 3x3 blocks that are weighted sums of q q^T
    # with the weights w, w u, w v and w (u^2 + v^2): one batched product gives all four
    x, y = s[..., 0], s[..., 1]
    u, v = d[..., 0], d[..., 1]
    one = torch.ones_like(x)
    xy = x * y
    qq = torch.stack([x * x, xy, x, xy, y * y, y, x, y, one], dim=1)  # (P, 9, K): q q^T, row-major
    coef = torch.stack([w64, w64 * u, w64 * v, w64 * (u * u + v * v)], dim=1)  # (P, 4, K)
    S = (coef @ qq.transpose(1, 2)).reshape(-1, 4, 3, 3)  # (P, 4, 3, 3)
    S1, Su, Sv, Suv = S.unbind(1)
    zero = torch.zeros_like(S1)
    M = torch.cat(
        [torch.cat([S1, zero, -Su], -1), torch.cat([zero, S1, -Sv], -1), torch.cat([-Su, -Sv, Suv], -1)], dim=-2
    )  # (P, 9, 9)
    # coordinates whose squares overflow float64 (|x| > 1e150) give 0 * inf = nan: eigh would raise
    finite = torch.isfinite(M).all(dim=(-1, -2))
    M = torch.where(finite[:, None, None], M, torch.eye(9, dtype=M.dtype, device=M.device))
    _, vecs = torch.linalg.eigh(M)
    Hn = vecs[..., 0].reshape(-1, 3, 3)
    H = denormalize_by_similarity(Hn, similarity_matrices(cs, ss), cd, sd)
    count = (weights > 0).sum(-1)
    ok = (count >= 4) & finite & torch.isfinite(H).all(dim=(-1, -2))
    return H.to(out_dtype), ok


def denormalize_homography(Hn: torch.Tensor, Ts: torch.Tensor, Td: torch.Tensor) -> torch.Tensor:
    """``H = Td^-1 @ Hn @ Ts``, scaled so that ``H[2, 2] = 1`` (unit norm if ``H[2, 2] ~ 0``).

    ``Ts``, ``Td``: similarities of :func:`normalization_transform`."""
    scale = Td[:, 0, 0]
    return denormalize_by_similarity(Hn, Ts, -Td[:, :2, 2] / scale[:, None], scale)


def denormalize_by_similarity(Hn, Ts, centre_d, scale_d):
    """``Td^-1 @ Hn @ Ts`` with ``Td^-1 = [[1/s, 0, cx], [0, 1/s, cy], [0, 0, 1]]``, normalised."""
    inv = 1.0 / scale_d
    zero, one = torch.zeros_like(inv), torch.ones_like(inv)
    Td_inv = torch.stack([inv, zero, centre_d[:, 0], zero, inv, centre_d[:, 1], zero, zero, one], dim=-1).reshape(-1, 3, 3)
    H = Td_inv @ Hn @ Ts
    h22 = H[:, 2, 2]
    norm = _norm(H.flatten(-2))
    use_h22 = h22.abs() > 1e-8 * norm
    denom = torch.where(use_h22, h22, norm.clamp_min(1e-30))
    return H / denom[:, None, None]
