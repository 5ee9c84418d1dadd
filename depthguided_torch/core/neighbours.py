"""Exact k-nearest-neighbour search over the matches of a batch of pairs: ``knn_indices``
(``(B, N, k)`` neighbour indices among candidate matches, on the CPU through a k-d tree,
:mod:`.kdtree`, and on other devices through a grid search in tensor ops: the same answers)
and ``knn_within`` (the neighbours among a subset, read from an earlier search's lists)."""

from __future__ import annotations

from typing import Optional

import torch

from .check import InvalidInputError, check_choice
from .kdtree import KDTree

__all__ = ["gather_rows", "knn_indices", "knn_within"]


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


def gather_rows(t: torch.Tensor, b: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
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
    tree_x, query_x = gather_rows(x, pb, pi), gather_rows(x, qb, qi)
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
    inside = torch.gather(subset, 1, neighbours.reshape(B, N * K)).view(B, N, K)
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
