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

from .check import InvalidInputError, check_choice
from .kdtree import KDTree

__all__ = ["knn_indices", "knn_within", "neighbour_consensus", "LocalResiduals", "local_affine_residuals", "local_affine_consistency"]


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


_BIG = 2**62  # an index that is never a point (empty candidate slot)


def _sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distance over the last dim, summed dimension by dimension in a fixed
    order (exactly reproducible, unlike ``torch.cdist``'s matrix-product form)."""
    d = a - b
    out = d[..., 0] * d[..., 0]
    for j in range(1, d.shape[-1]):
        out = out + d[..., j] * d[..., j]
    return out


def _sq_dist_rows(points: torch.Tensor, qb: torch.Tensor, qi: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``_sq_dist(points[qb, qi][:, None], points[qb[:, None], rows])``, ``(Q, W)``, for ``points``
    ``(B, N, D)``, queries ``(qb, qi)`` ``(Q,)`` and candidate rows ``(Q, W)`` of their problem:
    the same sums in the same order (bit-identical), computed axis by axis from contiguous
    coordinate columns (1.5-2x faster on the CPU than gathering ``(Q, W, D)`` rows)."""
    B, N, D = points.shape
    flat = points.reshape(B * N, D)
    lq, lin = qb * N + qi, (qb[:, None] * N + rows).reshape(-1)
    out = None
    for j in range(D):
        c = flat[:, j].contiguous()
        d = c.index_select(0, lq)[:, None] - c.index_select(0, lin).view(rows.shape)
        out = d * d if out is None else out + d * d
    return out


def _at(t: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``t[index]`` for a 1D ``t`` and a long ``index`` of any shape: the same values through one
    flat ``index_select`` (about twice as fast as advanced indexing on the CPU)."""
    return t.index_select(0, index.reshape(-1)).view(index.shape)


def _take(t: torch.Tensor, b: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
    """``t[b, i]`` for ``t`` of shape ``(B, N, ...)`` and broadcastable long index tensors ``b``,
    ``i``: the same values as advanced indexing through one flat ``index_select`` (2-3x faster
    on the CPU)."""
    B, N = t.shape[:2]
    lin = (b * N + i) if b.dim() == i.dim() else (b.reshape(b.shape + (1,) * (i.dim() - b.dim())) * N + i)
    return t.reshape((B * N,) + t.shape[2:]).index_select(0, lin.reshape(-1)).view(lin.shape + t.shape[2:])


def _select_k(d2: torch.Tensor, cand: torch.Tensor, k: int):
    """The ``k`` smallest ``(d2, cand)`` pairs of every row, lexicographically (ties of ``d2`` go to
    the lower index ``cand``); empty slots have ``cand = _BIG`` and ``d2 = inf``.

    Args:
        d2: ``(Q, M)`` float; cand: ``(Q, M)`` long, distinct per row (M >= k).

    Returns:
        ``(idx, d2)``, each ``(Q, k)``, in ascending order.
    """
    vals, pos = torch.topk(d2, k, dim=1, largest=False, sorted=True)
    vk = vals[:, -1:]
    n_less = torch.count_nonzero(d2 < vk, dim=1)[:, None]  # all of them are among the top k
    # the slots from n_less on go to the entries equal to the k-th value, lowest index first
    eq = torch.topk(torch.where(d2 == vk, cand, torch.full_like(cand, _BIG)), k, dim=1, largest=False, sorted=True).values
    slot = torch.arange(k, device=d2.device)[None]
    take_eq = slot >= n_less
    idx = torch.where(take_eq, eq.gather(1, (slot - n_less).clamp_min(0)), cand.gather(1, pos))
    # order ties inside the top k by index too (``vals`` ascend, the slots from n_less on equal
    # vk): one sort on (run of equal values, index); indices are below 2^40, empty slots (_BIG)
    # are alike
    run = torch.cumsum(torch.cat([torch.zeros_like(idx[:, :1]), (vals[:, 1:] != vals[:, :-1]).long()], 1), 1)
    order = torch.argsort((run << 41) + idx.clamp(max=2**40), dim=1)
    return idx.gather(1, order), vals.gather(1, order)


def _knn_brute(points, valid, k, qb, qi, budget):
    """Exact kNN of the queries ``(qb, qi)`` (flat) by chunked brute force over all rows of their
    problem (see :func:`knn_indices`); ``(Q, k)``."""
    _, N, _ = points.shape
    out = torch.zeros(qb.shape[0], k, dtype=torch.long, device=points.device)
    inf = torch.tensor(float("inf"), dtype=points.dtype, device=points.device)
    cols = torch.arange(N, device=points.device)
    step = max(1, budget // max(N, 1))
    for start in range(0, qb.shape[0], step):  # memory O(step * N)
        b, i = qb[start : start + step], qi[start : start + step]
        d2 = _sq_dist(points[b, i][:, None, :], points[b])
        d2 = torch.where(valid[b] & (i[:, None] != cols[None]), d2, inf)
        out[start : start + b.shape[0]] = _select_k(d2, cols[None].expand(b.shape[0], -1), k)[0]
    return out


#: (query, candidate) pairs per group of the grid search at most on the CPU: cache-sized
#: temporaries (a ragged batch of 32 pairs ran 10-20 % slower in groups of 2^22 than of
#: 2^17-2^19; 2^18 keeps one pair of 1000 matches in one group); other devices use ``budget``
_GROUP_ELEMENTS = 2**18


def _plan_groups(total_cpu: torch.Tensor, budget: int):
    """Queries in groups of similar candidate counts: ``(order, groups)`` with ``order`` the
    queries sorted by count (a host tensor, or None for the identity) and ``groups`` a list of
    ``(start, end, width, candidates)`` host ints over ``order``. One group where padding all to
    the widest costs at most twice the candidates; else sorted by count, in power-of-2 width
    classes, each split to at most ``budget`` padded elements. ``total_cpu`` is already on the
    host; the plan reads it once (``tolist``)."""
    Q = total_cpu.numel()
    T, top = int(total_cpu.sum()), int(total_cpu.max())
    if Q * top <= 2 * T + 4096 and Q * top <= budget:
        return None, [(0, Q, top, T)]
    order = torch.argsort(total_cpu, stable=True)
    sizes = total_cpu[order].tolist()
    groups, a = [], 0
    while a < Q:
        w = 1 << max(4, (sizes[a] - 1).bit_length())  # the power-of-2 class of sizes[a] (at least 16)
        step = max(1, budget // w)
        e, T = a, 0
        while e < Q and e - a < step and max(16, sizes[e]) <= w:
            T += sizes[e]
            e += 1
        groups.append((a, e, sizes[e - 1], T))
        a = e
    return order, groups


_OFFSETS = {}


def _block_offsets(D: int, device) -> torch.Tensor:
    """``(3^D, D)`` long, the cell offsets of a 3^D block."""
    key = (D, str(device))
    if key not in _OFFSETS:
        import itertools

        with torch.inference_mode(False):  # a normal tensor: also indexes differentiable inputs
            _OFFSETS[key] = torch.tensor(list(itertools.product((-1, 0, 1), repeat=D)), dtype=torch.long, device=device)
    return _OFFSETS[key]


def _knn_few(points, valid, k, queries, want_order: bool = False):
    """The answer for problems with at most ``k`` valid points (their valid points, then the
    first rows, see :func:`knn_indices`), and zeros elsewhere: ``(out, big, order_v)`` with
    ``big`` ``(B,)`` the problems left to solve and ``order_v`` every problem's rows, valid
    first, by index (``None`` unless ``want_order`` or such problems ask)."""
    B, N, _ = points.shape
    out = torch.zeros(B, N, k, dtype=torch.long, device=points.device)
    big = valid.sum(1) > k
    qb, qi = torch.nonzero((~big)[:, None] & queries, as_tuple=True)
    order_v = torch.argsort((~valid).to(torch.int8), dim=1, stable=True) if want_order or qb.numel() else None
    if qb.numel():
        C = min(N, 2 * k + 2)
        cc = torch.sort(order_v[:, :C], dim=1).values[qb]  # index order, so that index ties match
        d2 = _sq_dist(points[qb, qi][:, None, :], points[qb[:, None], cc])
        d2 = torch.where(valid[qb[:, None], cc] & (cc != qi[:, None]), d2, torch.full_like(d2, float("inf")))
        out[qb, qi] = _select_k(d2, cc, k)[0]
    return out, big, order_v


#: extra neighbours asked of the k-d tree beyond ``k + 1`` (the query itself may be one): room
#: for ties and rounding at the ``k``-th distance before a query needs the exact fallback
_TREE_SLACK = 4
#: the share of duplicate points (matches sharing a keypoint) from which a k-d tree over the
#: distinct points answers first: below it, the few queries that meet a duplicate go the exact
#: path (COLMAP's generated scenes: about 30 % of the points of image 0, 0.6 % of the candidates)
_DUPLICATE_SHARE = 0.05


def _settled_by_tree(qi, row, dist, k, rel, margin):
    """The queries that the k-d tree's own distances settle, and their answer: ``(settled (Q,),
    idx (Q, k))`` from the proposals ``row``/``dist`` ``(Q, W)``, ``W >= k + 2``.

    A query is settled where it comes first among its proposals and the next ``k + 1`` are
    farther apart, one from the next, than twice the rounding of their distances (``rel`` of
    the distance plus ``margin``): the exact distances then order them the same way (no ties)
    and no point left out can come closer. The others go the exact path."""
    d = dist[:, 1:]
    near = ((d[:, 1 : k + 1] - d[:, :k]) <= 2.0 * (rel * d[:, k : k + 1] + margin)).any(1)
    return (row[:, 0] == qi) & ~near, row[:, 1 : k + 1]


def _duplicate_groups(pb, x):
    """Groups of identical points of one problem: ``(gid (P,), members (P,), start (U,),
    count (U,))`` for the points ``x (P, D)`` (float64) of problems ``pb (P,)``, given in
    (problem, index) order: ``members`` lists the points group by group, each group in that order.

    One sort on a hash of the coordinates' bits; points are grouped where they are equal and
    next to each other in that order. A duplicate that a hash collision separates from its
    twin stays a group of its own, whose zero distance to the twin the callers treat as a near
    tie (never as an error)."""
    h = pb * 0x1E3779B97F4A7C15
    for j in range(x.shape[1]):
        h = (h ^ x[:, j].contiguous().view(torch.int64)) * 0x100000001B3  # wraps around: a hash
    members = torch.sort(h, stable=True).indices
    xs, bs = x.index_select(0, members), _at(pb, members)
    new = (bs[1:] != bs[:-1]) | (xs[1:] != xs[:-1]).any(-1)
    gid_sorted = torch.cat([torch.zeros(1, dtype=torch.long, device=pb.device), torch.cumsum(new.long(), 0)])
    count = torch.bincount(gid_sorted)
    gid = torch.empty_like(gid_sorted).scatter_(0, members, gid_sorted)
    return gid, members, torch.cumsum(count, 0) - count, count


def _knn_unique(tree_x, pi, k, groups, rel, margin, workers):
    """kNN of every tree point through a k-d tree over the distinct points only (duplicates:
    matches sharing a keypoint). A point's neighbours are the other members of its own group,
    then the members of the nearest groups, each group in index order (its members tie
    exactly). ``(settled (P,), idx (P, k))``: settled where the distinct points' tree distances
    are apart (as in :func:`_settled_by_tree`) up to and just after the group that holds the
    last neighbour."""
    gid, members, start, count = groups
    U, P = count.numel(), gid.numel()
    W = min(k + 1 + _TREE_SLACK, U)
    distinct = tree_x.index_select(0, _at(members, start))
    tree = KDTree(distinct, workers)
    # ask in the tree's order (neighbours in memory): row r is group perm[r]
    perm = tree.order
    dist, near_g = tree.query(distinct.index_select(0, perm), W)
    # every group's first k + 1 points, its own members included: slot s lies in the
    # proposal w with cum[w - 1] <= s < cum[w]
    cum = torch.cumsum(_at(count, near_g), 1)
    # w: the proposals that hold the slots, searchsorted(cum, slots, right=True) (the number of
    # proposals whose members all come before the slot) read from a histogram of cum capped at
    # k + 1 (the same integers, in cheaper passes than searchsorted's on these short rows)
    hist = torch.zeros(U, k + 2, dtype=cum.dtype).scatter_add_(1, cum.clamp(max=k + 1), torch.ones((1, 1), dtype=cum.dtype).expand(U, W))
    w = hist.cumsum(1)[:, : k + 1].clamp_(max=W - 1)
    offset = torch.arange(k + 1) - torch.cat([torch.zeros_like(cum[:, :1]), cum], 1).gather(1, w)  # cum[w - 1], 0 for w = 0
    first = _at(pi, _at(members, (_at(start, near_g.gather(1, w)) + offset).clamp_(max=P - 1)))  # (U, k + 1)
    last = w[:, k]  # the proposal that holds the last of them
    gap_near = (dist[:, 1:] - dist[:, :-1]) <= 2.0 * (rel * dist[:, -1:] + margin)  # (U, W - 1)
    j = torch.arange(W - 1)
    settled = (near_g[:, 0] == perm) & (cum[:, -1] > k) & (last + 1 < W) & ~(gap_near & (j[None] <= last[:, None])).any(1)
    # every point: its group's list without itself (at its rank among the members)
    row = _at(torch.empty_like(perm).scatter_(0, perm, torch.arange(U)), gid)
    rank = torch.empty_like(gid).scatter_(0, members, torch.arange(P)) - _at(start, gid)
    full = first.index_select(0, row)  # (P, k + 1): its group's list
    return _at(settled, row), torch.where(torch.arange(k)[None] >= rank[:, None], full[:, 1:], full[:, :-1])


def _knn_tree(points, valid, k, queries, budget):
    """Exact kNN with one k-d tree (:class:`~.kdtree.KDTree`: pykdtree or scipy's) over the
    valid points of all problems, on the CPU.

    The problems share one tree: problem ``b`` is shifted along the first axis by ``b`` times
    three diameters of all points, so a point of another problem is always farther than every
    point of the query's own. The tree proposes the ``k + 1 + _TREE_SLACK`` nearest points.
    Most queries are settled by the tree's own distances (:func:`_settled_by_tree`: the query
    first, then neighbours farther apart than the rounding). For the others the distances are
    recomputed exactly (:func:`_sq_dist`, in the input's dtype) and the first ``k`` taken in
    (distance, index) order. That is the exact answer wherever the farthest proposal lies
    beyond the ``k``-th distance (so no point left out can tie or beat it); the few other
    queries (many equal distances: lattices) get brute force over their problem (the grid
    search where that exceeds ``budget``).
    Where every valid point asks and at least 5 % are duplicates (matches sharing a keypoint,
    as in COLMAP databases), a tree over the distinct points answers first
    (:func:`_knn_unique`), and only what it leaves open goes the way above.
    Problems with at most ``k`` valid points are solved as in the grid search.
    ``O(N log N)`` work, ``O(N k)`` memory, a fixed number of host reads for a given kind of
    input.
    """
    B = points.shape[0]
    out, big, _ = _knn_few(points, valid, k, queries)
    pb, pi = torch.nonzero(big[:, None] & valid, as_tuple=True)  # the tree's points
    qb, qi = torch.nonzero(big[:, None] & queries, as_tuple=True)
    if qb.numel() == 0:
        return out
    x = points.detach().to(torch.float64)
    tree_x, query_x = _take(x, pb, pi), _take(x, qb, qi)
    span = torch.cat([tree_x, query_x]).aminmax(dim=0)
    shift = 3.0 * float((span.max - span.min).norm()) + 1.0
    P = pb.numel()
    N = points.shape[1]
    rel, margin = 16.0 * torch.finfo(points.dtype).eps, 1e-13 * (B + 1) * shift  # rounding of the exact distances, of the shift
    workers = max(1, torch.get_num_threads())
    flat_out = out.view(-1, out.shape[-1])
    every = torch.equal(pb, qb) and torch.equal(pi, qi)  # every tree point asks
    groups = _duplicate_groups(pb, tree_x) if every else None
    tree_x[:, 0] += pb.double() * shift
    query_x[:, 0] += qb.double() * shift
    if groups is not None and groups[3].numel() < (1.0 - _DUPLICATE_SHARE) * P:  # a tree over the distinct points first
        _, members, start, count = groups
        distinct = torch.bincount(_at(pb, _at(members, start)), minlength=B)
        if bool((distinct[big] >= min(k + 1 + _TREE_SLACK, count.numel())).all()):  # proposals of the own problem only
            settled, idx = _knn_unique(tree_x, pi, k, groups, rel, margin, workers)
            done = torch.nonzero(settled).flatten()
            flat_out.index_copy_(0, pb[done] * N + pi[done], idx[done])
            rest = torch.nonzero(~settled).flatten()
            if rest.numel() == 0:
                return out
            qb, qi, query_x, every = qb[rest], qi[rest], query_x[rest], False  # the others through the full tree
    want = min(k + 1 + _TREE_SLACK, P)  # at most P: every proposal is a point
    tree = KDTree(tree_x, workers)
    if every:  # ask in the tree's order
        order = tree.order  # neighbours in memory, 10-25 % faster
        qb, qi, query_x = qb[order], qi[order], tree_x[order]
    dist, ind = tree.query(query_x, want)
    row = _at(pi, ind)
    n_valid = valid.sum(1)
    small = bool((n_valid[big] < want).any())  # a problem this small also sees other problems' points
    if want >= k + 2 and not small:
        settled, idx = _settled_by_tree(qi, row, dist, k, rel, margin)
        done = torch.nonzero(settled).flatten()
        flat_out.index_copy_(0, qb[done] * N + qi[done], idx[done])
        rest = torch.nonzero(~settled).flatten()  # the others, exactly (no early return: a fixed number of host reads)
        qb, qi, dist, ind, row = qb[rest], qi[rest], dist[rest], ind[rest], row[rest]
    own = row != qi[:, None]
    if small:
        own &= _at(pb, ind) == qb[:, None]
    d2 = _sq_dist_rows(points.detach(), qb, qi, row)
    d2 = d2.masked_fill_(~own, float("inf"))  # d2 is this function's own temporary
    # the proposals come in (nearly) ascending order: one stable sort; where equal distances
    # meet among the first k + 1, a sort on (run of equal distances, index) orders them
    val, pos = torch.sort(d2, dim=1, stable=True)
    idx = row.gather(1, pos[:, :k])
    head = val[:, : k + 1] if want > k else val
    tie = (head[:, 1:] == head[:, :-1]).any(1)
    # exact unless a point beyond the proposals could tie with or beat the k-th distance
    # (margins: the rounding of the exact distances in their dtype, and of the tree's shift)
    kth = val[:, k - 1].to(torch.float64).sqrt()
    exact = (dist[:, -1] > kth * (1.0 + rel) + margin) | (want == P)
    ties = torch.nonzero(tie & exact).flatten()
    if ties.numel():  # equal distances in index order: one sort on (run of equal distances, index)
        v = val[ties]
        run = torch.cumsum(torch.cat([torch.zeros_like(v[:, :1], dtype=torch.long), (v[:, 1:] != v[:, :-1]).long()], 1), 1)
        key = torch.where(own[ties], row[ties], torch.full_like(row[ties], _BIG)).gather(1, pos[ties])
        idx[ties] = torch.sort((run << 41) + key.clamp(max=2**40), dim=1).values[:, :k] & (2**41 - 1)
    flat_out.index_copy_(0, qb * out.shape[1] + qi, idx)  # out[qb, qi] = idx, one flat copy
    redo = torch.nonzero(~exact).flatten()
    if redo.numel():  # exact at any number of ties: brute force over their problems, or the grid
        rb, ri = qb[redo], qi[redo]
        if redo.numel() * points.shape[1] <= budget:
            out[rb, ri] = _knn_brute(points, valid, k, rb, ri, budget)
        else:
            again = torch.zeros_like(queries).index_put_((rb, ri), torch.ones_like(redo, dtype=torch.bool))
            out[rb, ri] = _knn_grid(points, valid, k, again, budget)[rb, ri]
    return out


def _knn_grid(points, valid, k, queries, budget, samples=32, rounds=2, quantile=0.75):
    """Exact kNN with a uniform grid per problem, batched over problems.

    Every problem gets a cell size near the distance of its points' ``k``-th neighbour (the
    ``quantile`` of ``samples`` brute-force queries); a dense table over the problem's bounding
    box (or a sorted list of its occupied cells where that table would be large) holds the
    valid points of every cell, and the candidates of a query are those of the ``3^D`` cells
    around its own. The result is exact where the ``k``-th candidate is closer than the border of
    those cells; the other queries are repeated with twice the cell size, and after ``rounds``
    by brute force over their problem. Problems with at most ``k`` valid points are solved by
    brute force on their valid points and first rows. A constant number of host syncs per
    round, whatever ``B`` and ``N``; memory ``O(N k)``.
    """
    _, N, D = points.shape
    device, dtype = points.device, points.dtype
    out, big_pairs, order_v = _knn_few(points, valid, k, queries, want_order=True)
    n_valid = valid.sum(1)
    x64 = points.to(torch.float64)

    # --- the grid, for the other problems
    qmask = big_pairs[:, None] & queries
    todo_b, todo_i = torch.nonzero(qmask, as_tuple=True)
    if todo_b.numel() == 0:
        return out
    pts_mask = big_pairs[:, None] & valid
    # cell size: a quantile of the k-th neighbour distance of `samples` valid points per problem
    S = samples
    rank = ((torch.arange(S, device=device, dtype=torch.float64) + 0.5)[None] * n_valid[:, None].double() / S).long()
    sidx = order_v.gather(1, rank.clamp(max=N - 1))  # (B, S) valid rows
    xs = x64.gather(1, sidx[..., None].expand(-1, -1, D))  # (B, S, D)
    d2s = None  # (B, S, N): _sq_dist axis by axis, without a (B, S, N, D) temporary
    for j in range(D):
        dj = xs[:, :, None, j] - x64[:, None, :, j]
        d2s = dj.mul_(dj) if d2s is None else d2s.add_(dj.mul_(dj))
    d2s = torch.where(valid[:, None, :] & (sidx[..., None] != torch.arange(N, device=device)), d2s, torch.full_like(d2s, float("inf")))
    kth = torch.topk(d2s, min(k, N), dim=-1, largest=False).values[..., -1].sqrt()
    kth = torch.where(torch.isfinite(kth), kth, torch.zeros_like(kth))
    cell = torch.quantile(kth, quantile, dim=1)
    use = (pts_mask | qmask)[..., None]
    lo = torch.where(use, x64, torch.full_like(x64, float("inf"))).amin(1)  # (B, D)
    hi = torch.where(use, x64, torch.full_like(x64, -float("inf"))).amax(1)
    lo = torch.where(big_pairs[:, None], lo, torch.zeros_like(lo))
    hi = torch.where(big_pairs[:, None], hi, torch.zeros_like(hi))
    extent = (hi - lo).amax(1)
    cell = torch.maximum(cell, extent / 2048.0).clamp_min(1e-300)  # at most 2048 cells per axis
    margin = 1e-9 * (lo.abs().amax(1) + hi.abs().amax(1) + extent + 1.0)
    offsets = _block_offsets(D, device)  # (3^D, D)
    O = offsets.shape[0]

    pb, pi = torch.nonzero(pts_mask, as_tuple=True)  # grid points (flat, by (pair, row))
    for rnd in range(rounds + 1):
        if todo_b.numel() == 0:
            break
        if rnd == rounds:  # brute force over the rest
            out[todo_b, todo_i] = _knn_brute(points, valid, k, todo_b, todo_i, budget)
            break
        s = cell * (2.0**rnd)
        # cells per axis, with a border of one cell either side (and one for rounding)
        G = (torch.floor((hi - lo) / s[:, None]).long() + 4) * big_pairs[:, None]  # (B, D)
        ncell = G.prod(1)
        base = torch.cumsum(ncell, 0) - ncell
        strides = torch.flip(torch.cumprod(torch.flip(torch.cat([G[:, 1:], torch.ones_like(G[:, :1])], 1), [1]), 1), [1])
        stats = torch.stack([ncell.sum(), torch.tensor(pb.numel(), device=device)]).cpu()  # host sync (one per round)
        dense = int(stats[0]) <= 8 * int(stats[1]) + 4096

        def cells(b, i):
            return (torch.floor((x64[b, i] - lo[b]) / s[b][:, None]).long() + 1).clamp(min=torch.zeros_like(G[b]), max=G[b] - 1)

        def key(b, c):
            return base[b] + (c * strides[b]).sum(-1)

        pkey = key(pb, cells(pb, pi))
        pkey_sorted, perm = torch.sort(pkey, stable=True)
        sorted_row = pi[perm]
        sorted_axes = points[pb[perm], sorted_row].T.contiguous()  # (D, points): one contiguous row per axis
        qc = cells(todo_b, todo_i)  # (Q, D)
        nkey = key(todo_b[:, None], qc[:, None, :] + offsets[None])  # (Q, 3^D); in range thanks to the border
        if dense:
            counts = torch.zeros(int(stats[0]), dtype=torch.long, device=device).index_add_(0, pkey, torch.ones_like(pkey))
            starts = torch.cumsum(counts, 0) - counts
            cnt, st = counts[nkey], starts[nkey]
        else:
            ukeys, counts = torch.unique_consecutive(pkey_sorted, return_counts=True)
            starts = torch.cumsum(counts, 0) - counts
            at = torch.searchsorted(ukeys, nkey).clamp(max=ukeys.numel() - 1)
            hit = ukeys[at] == nkey
            cnt = torch.where(hit, counts[at], torch.zeros_like(at))
            st = torch.where(hit, starts[at], torch.zeros_like(at))
        total = cnt.sum(1)
        # distance from the query to the border of its 3^D block, in every axis
        xq = x64[todo_b, todo_i]
        lo_q, s_q = lo[todo_b], s[todo_b][:, None]
        low = lo_q + (qc - 2).double() * s_q  # cell c covers [lo + (c - 1) s, lo + c s)
        high = lo_q + (qc + 1).double() * s_q
        cover = torch.minimum(xq - low, high - xq).amin(1) - margin[todo_b]
        ok_all = torch.zeros(todo_b.shape[0], dtype=torch.bool, device=device)
        plan_order, groups = _plan_groups(total.cpu(), min(budget, _GROUP_ELEMENTS) if device.type == "cpu" else budget)
        plan_order = torch.arange(todo_b.shape[0], device=device) if plan_order is None else plan_order.to(device)
        for a, e, width, T in groups:  # no host syncs in here
            sel = plan_order[a:e]
            Qg, M = e - a, max(width, k)
            cg = cnt[sel].reshape(-1)
            # flat candidate t of query q_local: sorted point spos, padded slot `flat` (1-D
            # index_select/index_copy_: the same values as advanced indexing, fewer passes);
            # seg[t]: the (query, cell) segment of candidate t (repeat_interleave written as a
            # cumulative count of segment starts, without its output-size sync)
            ends = torch.cumsum(cg, 0)
            seg = torch.zeros(T + 1, dtype=torch.long, device=device).index_add_(0, ends - cg, torch.ones_like(cg))
            seg = seg.cumsum_(0)[:T].sub_(1)
            t = torch.arange(T, device=device)
            spos = (st[sel].reshape(-1) - (ends - cg)).index_select(0, seg).add_(t)
            tot = total[sel]
            q_local = seg // O
            flat = t.sub_((torch.cumsum(tot, 0) - tot - M * torch.arange(Qg, device=device)).index_select(0, q_local))
            qb_, qi_ = todo_b[sel], todo_i[sel]
            row = sorted_row.index_select(0, spos)
            # _sq_dist axis by axis on contiguous rows (the same sums in the same order)
            q_axes = points[qb_, qi_].T.contiguous()
            d2 = None
            for j in range(D):
                dj = q_axes[j].index_select(0, q_local).sub_(sorted_axes[j].index_select(0, spos))
                d2 = dj.mul_(dj) if d2 is None else d2.add_(dj.mul_(dj))
            d2 = d2.masked_fill_(row == qi_.index_select(0, q_local), float("inf"))
            d2_pad = torch.full((Qg * M,), float("inf"), dtype=dtype, device=device).index_copy_(0, flat, d2).view(Qg, M)
            cand = torch.full((Qg * M,), _BIG, dtype=torch.long, device=device).index_copy_(0, flat, row).view(Qg, M)
            idx, val = _select_k(d2_pad, cand, k)
            r = cover[sel]
            ok = (val[:, -1].to(torch.float64) < (r * r)) & (r > 0)
            out[qb_, qi_] = torch.where(ok[:, None], idx, out[qb_, qi_])
            ok_all[sel] = ok
        todo_b, todo_i = todo_b[~ok_all], todo_i[~ok_all]
    return out


def knn_indices(points: torch.Tensor, valid: torch.Tensor, k: int, *,
                queries: Optional[torch.Tensor] = None, method: str = "auto", budget: int = 2**22) -> torch.Tensor:
    """``k`` nearest valid neighbours (excluding the point itself) of every point, exactly.

    The result is the first ``k`` of a stable sort of the squared distances (summed axis by
    axis, :func:`_sq_dist`) where invalid rows and the point itself count as infinitely far:
    ascending distance, ties to the lower index; a point with fewer than ``k`` valid neighbours
    gets them first, then the lowest-index invalid rows (or itself).

    Args:
        points: ``(B, N, D)``; valid: ``(B, N)``.
        queries: ``(B, N)`` bool, the rows to answer (default all); other rows get index 0.
        method: ``"auto"`` (``"tree"`` on the CPU, ``"grid"`` elsewhere), ``"tree"`` (one k-d
            tree for all problems, CPU tensors only: the fastest there, 5-20x the grid),
            ``"grid"`` (a uniform grid per problem, memory ``O(N k)``, any device) or
            ``"brute"`` (chunked brute force, ``O(N^2)`` work). All give the same answer.
        budget: elements of the largest temporary ``(queries, candidates)`` tensor.

    Returns:
        ``(B, N, min(k, max(N - 1, 1)))`` long (``(B, 0, k)`` for ``N = 0``).
    """
    check_choice("method", method, ("auto", "tree", "grid", "brute"))
    if method == "auto":
        method = "tree" if points.device.type == "cpu" else "grid"
    if method == "tree" and points.device.type != "cpu":
        raise InvalidInputError(f"method: 'tree' needs CPU tensors, got points on {points.device}")
    B, N, _ = points.shape
    if N == 0:
        return torch.zeros(B, 0, k, dtype=torch.long, device=points.device)
    k = min(k, max(N - 1, 1))
    queries = torch.ones(B, N, dtype=torch.bool, device=points.device) if queries is None else queries
    if N == 1:
        return torch.zeros(B, 1, 1, dtype=torch.long, device=points.device)
    if method == "brute":
        out = torch.zeros(B, N, k, dtype=torch.long, device=points.device)
        qb, qi = torch.nonzero(queries, as_tuple=True)
        out[qb, qi] = _knn_brute(points, valid, k, qb, qi, budget)
        return out
    if method == "tree":
        return _knn_tree(points, valid, k, queries, budget)
    return _knn_grid(points, valid, k, queries, budget)


def knn_within(points: torch.Tensor, subset: torch.Tensor, k: int, neighbours: torch.Tensor, **knn_options) -> torch.Tensor:
    """``knn_indices(points, subset, k, queries=subset)`` read from ``neighbours``, the exact
    lists of a superset (``knn_indices(points, valid, K, queries=valid)`` with ``valid``
    containing ``subset`` and ``K >= k``): a list restricted to the subset keeps its order, and
    every subset point left out of it is farther than all of it, so a query with at least ``k``
    subset points in its list reads its answer there. The other queries get a search of their
    own (``knn_options`` as for :func:`knn_indices`). Rows outside ``subset`` get index 0.

    Returns:
        ``(B, N, min(k, max(N - 1, 1)))`` long, equal to the search's answer.
    """
    if neighbours is None:
        return knn_indices(points, subset, k, queries=subset, **knn_options)
    B, N, K = neighbours.shape
    kk = min(k, max(N - 1, 1))
    if N < 2 or kk > K:
        return knn_indices(points, subset, k, queries=subset, **knn_options)
    inside = torch.gather(subset, 1, neighbours.reshape(B, -1)).view(B, N, K)
    inside &= neighbours != torch.arange(N, device=neighbours.device)[None, :, None]  # a short list's filler may be the point itself
    read = subset & (inside.sum(-1) >= kk)
    # the subset's, in order (a stable sort of ~inside, without the sort): the j-th inside entry
    # of a row goes to slot j - 1, the rest to a spare slot kk (rows not read keep zeros)
    rank = inside.cumsum(-1, dtype=torch.int8 if K < 128 else torch.int32)
    slot = torch.where(inside & (rank <= kk), rank - 1, kk).long()
    first = torch.zeros(B, N, kk + 1, dtype=torch.long, device=neighbours.device).scatter_(
        -1, slot, torch.arange(K, device=neighbours.device).expand(B, N, K))[..., :kk]
    own = knn_indices(points, subset, k, queries=subset & ~read, **knn_options)  # (the rest; no host read on how many)
    return torch.where(read[..., None], neighbours.gather(-1, first), own)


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
    a, b = _take(n0, qb, qi), _take(n1, qb, qi)  # (Q, k)
    valid0 = _take(mask, qb, a)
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


def _kept_median(res: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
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
        compared = _take(compare_plain, qb, qi)
        order = torch.argsort((~compared).to(torch.int8), stable=True)
        qb, qi = qb[order], qi[order]
        n_plain = int(compared.sum())  # one host read
    else:
        n_plain = len(qb) if want_plain else 0
    nq = _take(nn, qb, qi)  # (Q, k)

    def fit_rows(qb, qi, nq, plain):
        """err, spread, enough, radius, err_sq (and, with ``plain``, the plain model's err) of
        the queries ``(qb, qi)`` with neighbours ``nq``."""

        def gather(t):
            return _take(t, qb, nq)  # (Q, k, C)

        # regressors relative to the query match: its prediction is the fitted intercept
        f_q, x1_q = _take(feats, qb, qi), _take(x1, qb, qi)
        n1 = gather(x1)
        radius = _lower_median((gather(feats) - f_q[:, None, :]).norm(dim=-1)) if kk else f_q.new_zeros(len(qb))
        nvalid = _take(candidates, qb, nq).double()
        diff, res, w = _local_fit(gather(reg) - _take(reg, qb, qi)[:, None, :], n1, nvalid, x1_q)
        err_q = diff.norm(dim=-1)
        spread_q = _kept_median(res, w) if kk else err_q.new_zeros(len(qb))
        out = [err_q, spread_q, w.sum(-1) >= 4, radius, diff.square().sum(-1)]
        if plain:
            out.append(_local_fit(gather(x0) - _take(x0, qb, qi)[:, None, :], n1, nvalid, x1_q)[0].norm(dim=-1))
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
