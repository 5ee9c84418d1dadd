"""The homography engine's hypothesis search (:mod:`.robust`, steps 2-3 of its "How it works"):
problems in blocks of similar size, minimal samples drawn in chunks for every active problem at
once, a pre-test on a few fixed rows, scoring on all rows in one tensor op a chunk, the
sequential stopping rule emulated on the device, and rounds whose ends re-fit the best model so
far (a local optimisation that lowers the iteration bound)."""

from __future__ import annotations

from typing import List, Tuple

import torch

from .geometry import solve_minimal_planar
from .homography_refinement import DLTSystem, constant, refine
from .magsac import (
    LOSS_TABLE_SIZE,
    SIGMA_POSITION,
    loss_table,
    table_loss,
    table_position_scale,
)
from .sampling import iteration_bound, sample_indices

__all__ = ["LO_CANDIDATES", "lmeds_iterations", "plan_blocks", "search_block", "select_candidate"]


#: hypotheses per problem of the search's first round (each later round up to ``_ROUND_GROWTH``
#: times more). Not only a performance knob: the rounds' ends are the checkpoints of the local
#: optimisation that lowers the iteration bound (:func:`_checkpoints`), so results depend on it
#: (measured on 1024x200: 32 or 128 instead of 64 changed 7-11 problems' inliers with RANSAC);
#: they do not depend on how a round is sliced (``chunk_budget``, ``_MAX_CHUNK``)
_FIRST_CHUNK = 64
_MAX_CHUNK = 1024
#: rows of the pre-test that decides which hypotheses are scored on all rows (problems of at
#: least 4x as many rows)
_PRETEST_ROWS = 32
#: best minimal models per problem that are locally optimised; the best after refinement wins
#: (1: only the best; more candidates did not help measurably on SUIRD's hardest pair)
LO_CANDIDATES = 1


#: the checkpoints' re-fits (:func:`_lo_checkpoint`), at these multiples of the threshold (2x
#: inflates some counts of the filter's multi-structure clusters: 0.5 points of precision lost
#: on Motorcycle)
_LO_CHECK_SCHEDULE = (1.5,)


def plan_blocks(n: torch.Tensor, chunk_budget: int) -> List[Tuple[torch.Tensor, int, bool]]:
    """Group problems with at least 4 rows into blocks of similar size: ``(ids, width, full)``
    with the problems in order of size (stable), the block's largest size and whether every
    problem of the block has that size (no padding)."""
    rows = n.tolist()  # one host sync; the planning is plain Python (a few ops, whatever P)
    order = sorted((p for p in range(len(rows)) if rows[p] >= 4), key=rows.__getitem__)  # stable
    sizes = [rows[p] for p in order]
    blocks: List[Tuple[torch.Tensor, int, bool]] = []
    start = 0
    for i in range(1, len(sizes) + 1):
        if i == len(sizes) or sizes[i] > 2 * sizes[start] + 8 or (i - start + 1) * sizes[i] * 32 > chunk_budget:
            ids = torch.tensor(order[start:i], dtype=torch.long).to(n.device)
            blocks.append((ids, int(sizes[i - 1]), sizes[start] == sizes[i - 1]))
            start = i
    return blocks


def _row_features(planar):
    """``(P, 9, K)`` row features ``(x'x, x'y, x', x, y, 1, y'x, y'y, y')`` of
    :func:`~depthguided_torch.geometry.transfer_error_terms`, ordered so that the residuals
    ``u - x' w``, ``v - y' w`` and ``w`` use the contiguous feature windows 0-5, 3-8 and 3-5;
    from the planar coordinates ``(P, 4, K)`` (x, y, x', y'): products of contiguous rows."""
    x, y, u, v = planar.unbind(1)
    return torch.stack([x * u, y * u, u, x, y, torch.ones_like(x), x * v, y * v, v], dim=1)


def _error_terms(H, feats, den_scale=None):
    """:func:`~depthguided_torch.geometry.transfer_error_terms` (no autograd) on precomputed
    :func:`_row_features`: ``num, den (P, C, K)``. Three products on the features each residual
    uses (15 multiply-adds per hypothesis and row instead of 27 with zeros)."""
    h0, h1, h2 = H.unbind(-2)  # (P, C, 3)
    hw = h2 if den_scale is None else h2 * den_scale[:, None, None]
    eu = torch.cat([-h2, h0], dim=-1) @ feats[:, 0:6]  # (P, C, K)
    ev = torch.cat([h1, -h2], dim=-1) @ feats[:, 3:9]
    w = hw @ feats[:, 3:6]
    return eu.square_().addcmul_(ev, ev), w.square_()


def _score_chunk(method, num, den, rows, n, table):
    """Scores (higher is better) and inlier counts ``(Pa, C)`` of a chunk of hypotheses.

    ``rows`` ``(Pa, 1, K)`` marks real rows (None: all real). For RANSAC ``den`` already holds
    the squared threshold (inliers: ``num <= den``); for MAGSAC++ ``den`` is scaled so that
    ``num / den`` is the loss table's position (:func:`table_loss`; inliers: rows
    within sigma).
    """
    if method == "lmeds":
        e = num / den.clamp_min(1e-24)
        if rows is not None:
            e = torch.where(rows, e, torch.full_like(num, float("inf")))
        # the median, but never one of the 4 residuals the minimal sample fits exactly (n < 8)
        k = torch.minimum((n // 2).clamp_min(4), n - 1)
        med = torch.sort(e, dim=-1).values.gather(-1, k[:, None, None].expand(-1, e.shape[1], 1))[..., 0]
        return -med, torch.zeros_like(med, dtype=torch.long)
    if method == "ransac":
        inl = torch.le(num, den)
    else:
        # table positions, in place (the chunk's score tensors are the largest buffers of the
        # search: every fresh one costs page faults and memory traffic); 0 * inf (sigma_n^2
        # underflows: threshold far below the coordinates' resolution) -> outlier
        pos = num.div_(den.clamp_min_(1e-24)).nan_to_num_(nan=float(LOSS_TABLE_SIZE)).clamp_(max=LOSS_TABLE_SIZE)
        inl = torch.le(pos, SIGMA_POSITION)
    if rows is not None:
        inl.logical_and_(rows)
    count = inl.sum(-1, dtype=torch.int32).long()
    if method == "ransac":
        return count.to(num.dtype), count
    return -table_loss(pos, rows, table), count


class _Block:
    """A block's constants for the search: coordinates as row features, thresholds and the
    settings; ``pick(x, ids)`` selects the problems ``ids`` (None: all, no gather)."""

    def __init__(self, src, dst, n, *, method, thr2, sigma, seed, confidence, max_iters, chunk_budget, lmeds_iters,
                 all_real, count_floor, system=None, threshold=None):
        Pb, Kb, _ = src.shape
        device = src.device
        self.Pb, self.Kb, self.n, self.method, self.sigma, self.seed = Pb, Kb, n, method, sigma, seed
        self.count_floor = count_floor  # (Pb,) the inlier count the stop assumes at least (min_inlier_ratio)
        self.confidence, self.max_iters, self.chunk_budget, self.lmeds_iters = confidence, max_iters, chunk_budget, lmeds_iters
        self.score_dtype = torch.float64 if method == "magsac++" else src.dtype  # see table_loss
        self.pretest = method != "lmeds" and Kb >= 4 * _PRETEST_ROWS
        self.planar = torch.cat([src, dst], dim=-1).transpose(1, 2).contiguous()  # (Pb, 4, Kb): x, y, x', y'
        self.feats = _row_features(self.planar)  # (Pb, 9, Kb), once per block
        if self.pretest:
            sub = (torch.arange(_PRETEST_ROWS, device=device) * n[:, None]) // _PRETEST_ROWS  # (Pb, m) real rows
            self.feats_sub = self.feats.gather(2, sub[:, None, :].expand(-1, 9, -1))
            self.few_rows = (n < 4 * _PRETEST_ROWS)[:, None]  # too few rows for the pre-test to decide
        self.rows_all = None if all_real else (torch.arange(Kb, device=device)[None, :] < n[:, None])[:, None, :]
        self.thr = thr2.sqrt().clamp_max(torch.finfo(src.dtype).max)  # 0 * inf = nan
        # the scale of the scored error terms' denominator (see _score_chunk)
        self.den_scale = self.thr if method == "ransac" else table_position_scale(sigma) if method == "magsac++" else None
        self.src, self.dst, self.thr2, self.all_real = src, dst, thr2, all_real  # for _lo_checkpoint
        # the fit's refinement system where its problems and rows are the block's (no padding):
        # the checkpoints re-fit on it instead of building their own (pixel errors)
        self.system, self.threshold = system, threshold
        self.table = loss_table(device) if method == "magsac++" else None

    @staticmethod
    def pick(x, ids):
        return x if ids is None or x is None else x[ids]

    def slice_size(self, problems: int) -> int:
        """Hypotheses per slice of ``problems`` problems: the memory bound ``chunk_budget``."""
        return max(1, min(self.chunk_budget // max(problems * self.Kb, 1), _MAX_CHUNK))


class _SearchState:
    """Per-problem state of the search ``(Pb, ...)``: the best hypothesis so far (score, inlier
    count, sample, or the ``L`` best), the pre-test's running maximum, and the emulated
    sequential stop: whether the problem stopped, after how many hypotheses, and the iteration
    bound at the last hypothesis it evaluated."""

    def __init__(self, block: _Block):
        Pb, device, L = block.Pb, block.n.device, LO_CANDIDATES
        self.best_score = torch.full((Pb,), -float("inf"), dtype=block.score_dtype, device=device)
        self.best_count = torch.zeros(Pb, dtype=torch.long, device=device)
        self.best_pc = torch.zeros(Pb, dtype=torch.int32, device=device)
        self.top_score = torch.full((Pb, L), -float("inf"), dtype=block.score_dtype, device=device)
        self.top_g = torch.full((Pb, L), -1, dtype=torch.long, device=device)
        self.top_idx = torch.full((Pb, L, 4), -1, dtype=torch.long, device=device)
        self.drawn = torch.zeros(Pb, dtype=torch.long, device=device)
        self.stopped = torch.zeros(Pb, dtype=torch.bool, device=device)
        self.need = torch.zeros(Pb, dtype=torch.long, device=device)

    def put(self, name, ids, value):
        """Replace the rows ``ids`` (None: all) of the state ``name`` by ``value``."""
        if ids is None:
            setattr(self, name, value)
        else:
            getattr(self, name)[ids] = value


def search_block(src, dst, n, **settings):
    """Best minimal sample of every problem in a block (normalised, compacted coordinates;
    ``all_real``: every problem has ``Kb`` rows, no padding).

    Returns the sample indices of the ``LO_CANDIDATES`` best hypotheses ``(Pb, L, 4)`` (best
    first, ties to the earlier hypothesis; -1 where none was good) and hypotheses drawn.

    The search runs in rounds whose number depends only on the settings (:func:`_round_caps`),
    each with three host reads (:func:`_search_round`, the plan and the plan after the
    checkpoint's re-fits), whatever the number of
    problems, rows or hypotheses: round ``r`` takes every problem that has not stopped up to its
    iteration bound (read at the start of the round), at most ``caps[r]`` hypotheses, in groups
    of problems that need about as many (:func:`_plan_round`). The sequential stop is emulated
    on the device (:func:`_emulate_stop`): hypotheses after a problem's stop are evaluated but
    ignored. The bound never grows (it follows the largest inlier count so far; LMedS's is
    fixed), so a problem that has not stopped after a round has evaluated all its hypotheses up
    to the round's cap. At the checkpoints (:func:`_checkpoints`, fixed hypothesis indices) the
    best so far of those problems is locally optimised and its inlier count lowers the bound
    (:func:`_lo_checkpoint`): the count of a minimal model underestimates the inlier ratio.
    """
    block = _Block(src, dst, n, **settings)
    state = _SearchState(block)
    caps = _round_caps(block.method, block.lmeds_iters, block.max_iters)
    checkpoints = _checkpoints(block.method, block.max_iters)
    _search_round(block, state, [(None, 0, caps[0])])
    next_first = [caps[0]] * block.Pb  # host copy: hypotheses evaluated so far per problem
    for done, cap in zip(caps, caps[1:]):
        needs = torch.where(state.stopped, 0, state.need).tolist()  # one host sync per round
        if done in checkpoints:  # only the problems still searching; one more host sync
            live = [p for p, need in enumerate(needs) if need > 0]
            if live:
                _lo_checkpoint(block, state, torch.tensor(live, dtype=torch.long, device=n.device), done)
            needs = torch.where(state.stopped, 0, state.need).tolist()
        groups = _plan_round(needs, next_first, cap, block.Kb)
        _search_round(block, state, _groups_on_device(groups, block.Pb, n.device))
        for ids, first, count in groups:
            for p in ids:
                next_first[p] = first + count
    top_score = state.best_score[:, None] if LO_CANDIDATES == 1 else state.top_score
    top_idx = torch.where(torch.isfinite(top_score)[..., None], state.top_idx, -1)
    return top_idx, state.drawn


#: smallest group of a round, in hypotheses (smaller classes are merged: fewer, larger ops)
_MIN_GROUP = 16
#: each round goes up to this many times the hypotheses of the previous one (at most)
_ROUND_GROWTH = 4
#: the classes of a round's groups: ``_MIN_GROUP`` times powers of this
_CLASS_GROWTH = 2


def _round_caps(method: str, lmeds_iters: int, max_iters: int) -> List[int]:
    """Hypotheses per problem at most after each round: ``_FIRST_CHUNK`` (LMedS: all it draws),
    growing ``_ROUND_GROWTH``-fold up to ``max_iters``. A fixed list for the settings, so that
    the number of rounds (and of host reads) does not depend on the data; it bounds what a
    problem evaluates past its stop to ``_ROUND_GROWTH`` times what it drew."""
    if method == "lmeds":  # its bound is fixed: one round
        return [min(lmeds_iters, max_iters)]
    return _geometric_caps(max_iters)


def _geometric_caps(max_iters: int) -> List[int]:
    """``_FIRST_CHUNK``, then ``_ROUND_GROWTH`` times more each, up to ``max_iters``."""
    caps = [min(_FIRST_CHUNK, max_iters)]
    while caps[-1] < max_iters:
        caps.append(min(caps[-1] * _ROUND_GROWTH, max_iters))
    return caps


def _checkpoints(method: str, max_iters: int) -> frozenset:
    """Hypothesis counts after which the search locally optimises the best so far to lower the
    iteration bound (:func:`_lo_checkpoint`): the ends of the rounds but the last. A function
    of the settings only (not of the rounds a search is cut into), so that results do not
    depend on the rounds; none for LMedS (a fixed number of hypotheses)."""
    return frozenset() if method == "lmeds" else frozenset(_geometric_caps(max_iters)[:-1])


def _lo_checkpoint(block: _Block, state: _SearchState, ids: torch.Tensor, done: int) -> None:
    """Lower the iteration bound of the problems ``ids`` that have not stopped (all of them have
    evaluated ``done`` hypotheses) with the inlier count of their best minimal model re-fitted
    once (DLT, float64) on its inliers at ``_LO_CHECK_SCHEDULE`` times the threshold, as
    LO-RANSAC updates its stop with the locally optimised model: a minimal model's count underestimates the inlier ratio (its noise), so without
    this the search draws about twice the hypotheses the confidence needs. The bound is that of
    the largest count, the re-fit's or any hypothesis's; a problem whose bound is now reached
    stops here. No host reads; the best hypothesis is unchanged. Without padding the re-fit runs
    on the fit's refinement system (the block's problems and rows: no second system built)."""
    n = block.n[ids]
    if block.system is not None:
        system = block.system if ids.numel() == block.Pb else block.system.subset(ids, points=True)
        thr2 = constant(block.threshold, ids.numel(), torch.float64, n.device).square()[:, None]  # inf on overflow
    else:
        mask = torch.arange(block.Kb, device=n.device)[None, :] < n[:, None]
        system = DLTSystem(block.src[ids], block.dst[ids], mask, padded=not block.all_real, normalise=False)
        thr2 = block.thr2[ids, None]
    rows4 = state.top_idx[ids, 0]
    Hn, found = system.minimal(rows4, torch.isfinite(state.best_score[ids]) & (rows4[:, 0] >= 0))
    err2, best = system.err2(Hn), state.best_count[ids]
    for factor in _LO_CHECK_SCHEDULE:
        Hn, ok = system.dlt(system.real(err2 <= (factor * factor) * thr2), Hn)
        err2 = system.err2(Hn)
        count = system.real(err2 <= thr2).sum(-1)
        best = torch.maximum(best, torch.where(ok & found, count, 0))
    need = iteration_bound(torch.maximum(best, block.count_floor[ids]), n, block.confidence, block.max_iters)
    state.best_count[ids], state.need[ids] = best, need
    state.stopped[ids] = need <= done


def _plan_round(needs: List[int], next_first: List[int], cap: int, rows: int):
    """Groups ``(problem ids, first hypothesis, count)`` of the problems still searching (``need``
    > 0; a problem that has not stopped needs more than it evaluated) up to their bound, at most
    ``cap``, by the hypotheses they still need in power-of-2 classes
    (at least ``_MIN_GROUP``, at most to ``cap``). Plain Python on the host (a few entries per
    problem, no tensor ops)."""
    classes = {}
    for p, (need, first) in enumerate(zip(needs, next_first)):
        if need <= 0 or first >= cap:
            continue
        todo = min(need, cap) - first
        count = _MIN_GROUP
        while count < todo:
            count *= _CLASS_GROWTH
        count = min(cap - first, count)
        classes.setdefault((first, count), []).append(p)
    return _merge_small_groups([(ids, first, count) for (first, count), ids in sorted(classes.items())], rows)


#: a group whose problems would evaluate fewer extra scored elements than this in the next larger
#: group of the same first hypothesis joins it (its own ops would cost more than the extra work)
_GROUP_OVERHEAD = 2**17


def _merge_small_groups(groups, rows: int):
    """Merge each group (sorted by first hypothesis, then count) into the next one of the same
    first hypothesis while its problems would score fewer than ``_GROUP_OVERHEAD`` extra
    elements there (fewer, larger ops; results do not change)."""
    merged = []
    for ids, first, count in groups:
        while merged and merged[-1][1] == first and len(merged[-1][0]) * (count - merged[-1][2]) * rows < _GROUP_OVERHEAD:
            ids = merged.pop()[0] + ids
        merged.append((ids, first, count))
    return merged


def _groups_on_device(groups, Pb: int, device):
    """The groups of :func:`_plan_round` with their problem ids on the device: one copy of all
    of them (a fixed number of transfers per round), sliced; None for a group of every problem."""
    if len(groups) == 1 and len(groups[0][0]) == Pb:
        return [(None, groups[0][1], groups[0][2])]
    every = torch.tensor([p for ids, _, _ in groups for p in ids], dtype=torch.long, device=device)
    out, start = [], 0
    for ids, first, count in groups:
        out.append((every[start:start + len(ids)], first, count))
        start += len(ids)
    return out


def _search_round(block: _Block, state: _SearchState, groups) -> None:
    """Evaluate hypotheses ``first .. first + count - 1`` of the problems ``ids`` (None: all) of
    every group, in slices of at most ``chunk_budget`` scored elements, updating ``state``.

    Two passes, so that the round reads the host exactly once (none without the pre-test),
    whatever the number of groups and slices: the pre-test of every slice (which hypotheses are
    scored on all rows), one read of the number kept by every problem of every slice (the sizes
    of the scored tensors: :func:`_score_tiers`), then the scoring and the emulated stop slice
    by slice in hypothesis order."""
    slices = []
    for ids, first, count in groups:
        Pa = block.Pb if ids is None else len(ids)
        step = block.slice_size(Pa)
        slices += [(ids, start, min(step, first + count - start)) for start in range(first, first + count, step)]
    if block.pretest:
        # draws and models are kept for the scoring pass while they fit the memory bound
        budget = [block.chunk_budget]
        drawn = [_pretest_slice(block, state, ids, start, C, budget) for ids, start, C in slices]
        kept = [per_problem for *_, per_problem in drawn] or [torch.zeros(0, dtype=torch.long, device=block.n.device)]
        counts = torch.cat(kept).tolist()  # one host sync (also for an empty round: a fixed count)
    else:
        drawn, counts = [None] * len(slices), []
    for (ids, start, C), pre in zip(slices, drawn):
        if pre is None:
            _score_slice(block, state, ids, start, C, None, C)
            continue
        Pa = pre[1].shape[0]
        mine, counts = counts[:Pa], counts[Pa:]
        for part, S in _score_tiers(mine, block.Kb):
            if part is None:  # every problem of the slice
                _score_slice(block, state, ids, start, C, pre, S)
                continue
            at = torch.tensor(part, dtype=torch.long, device=block.n.device)
            draws, keep, _ = pre
            draws = None if draws is None else tuple(t[at] for t in draws)
            _score_slice(block, state, at if ids is None else ids[at], start, C, (draws, keep[at], None), S)


def _score_tiers(counts: List[int], rows: int):
    """The problems of a slice in at most two tiers ``(positions or None for all, S)``, each
    scored on the most hypotheses one of its problems kept (``S``): the problems that kept few
    are not padded to the largest count when that saves more than ``_GROUP_OVERHEAD`` scored
    elements (a tier's own ops cost about that). Plain Python on the host; results do not
    depend on the tiers (problems are independent)."""
    if not counts:
        return []
    order = sorted(range(len(counts)), key=counts.__getitem__)
    most = counts[order[-1]]
    saved, split = max(((most - counts[order[i - 1]]) * i, i) for i in range(1, len(counts) + 1))
    if saved * rows < _GROUP_OVERHEAD or split == len(counts):
        return [(None, most)]
    return [(sorted(order[:split]), counts[order[split - 1]]), (sorted(order[split:]), most)]


def _draw(block: _Block, ids, first: int, count: int):
    """Samples ``(Pa, C, 4)``, their models ``(Pa, C, 3, 3)`` (identity where degenerate) and
    which are good, for hypotheses ``first .. first + count - 1`` of the problems ``ids``."""
    idx = sample_indices(block.seed, block.pick(block.n, ids), first, count)
    Hc, good = solve_minimal_planar(_planar_samples(block.pick(block.planar, ids), idx))
    Hc = torch.where(good[..., None, None], Hc, torch.eye(3, dtype=Hc.dtype, device=Hc.device))
    return idx, Hc, good


def _pretest_slice(block: _Block, state: _SearchState, ids, first: int, C: int, budget: List[int]):
    """The pre-test of a slice: on a fixed subset of rows, only hypotheses with at least half
    the subset inliers of the best so far (a running maximum in hypothesis order, so slicing
    does not matter) are scored on all rows; problems with few rows score every hypothesis.
    Returns the draws (None where they would not fit ``budget``: redrawn when scored), which
    hypotheses are kept and the number kept by each problem (on the device)."""
    idx, Hc, good = _draw(block, ids, first, C)
    pn, pd = _error_terms(Hc, block.pick(block.feats_sub, ids), den_scale=block.pick(block.thr, ids))
    pc = torch.where(good, torch.le(pn, pd).sum(-1, dtype=torch.int32), -1)
    run_pc = torch.cummax(torch.cat([block.pick(state.best_pc, ids)[:, None], pc], dim=1), dim=1).values[:, 1:]
    # the subset decides only once the best so far has a clear majority of it: with few
    # inliers (SUIRD's hardest pairs: 11 %) a subset count is too noisy to reject on
    keep = good & ((2 * pc >= run_pc) | (run_pc < _PRETEST_ROWS // 2) | block.pick(block.few_rows, ids))
    state.put("best_pc", ids, run_pc[:, -1])
    budget[0] -= idx.shape[0] * C * 13  # samples and models: 13 numbers per hypothesis
    draws = (idx, Hc, good) if budget[0] >= 0 else None
    return draws, keep, keep.sum(1)


def _score_slice(block: _Block, state: _SearchState, ids, first: int, C: int, pre, S: int) -> None:
    """Score hypotheses ``first .. first + C - 1`` of the problems ``ids`` (``pre``: the slice's
    pre-test, ``S`` the most hypotheses a problem kept) and update the best so far, emulating
    the sequential stop (:func:`_emulate_stop`)."""
    if pre is None:
        idx, Hc, good = _draw(block, ids, first, C)
        keep = good
    else:
        draws, keep, _ = pre
        idx, Hc, good = draws if draws is not None else _draw(block, ids, first, C)
    Pa = idx.shape[0]
    if S * 4 > C * 3:  # few rejected: score the whole slice
        at, Hs = None, Hc
    else:
        at = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :max(S, 1)]  # kept first
        Hs = Hc.gather(1, at[..., None, None].expand(-1, -1, 3, 3))
    # RANSAC compares num <= den directly (the threshold scales den inside the product), MAGSAC++
    # looks num / den up in its loss table (den scaled to table positions)
    num, den = _error_terms(Hs, block.pick(block.feats, ids), den_scale=block.pick(block.den_scale, ids))
    score, count = _score_chunk(block.method, num, den, block.pick(block.rows_all, ids), block.pick(block.n, ids),
                                block.table)
    if at is not None:
        score = torch.full((Pa, C), -float("inf"), dtype=score.dtype, device=score.device).scatter(1, at, score)
        count = torch.zeros((Pa, C), dtype=count.dtype, device=count.device).scatter(1, at, count)
    score = torch.where(keep, score, -float("inf"))
    count = torch.where(keep, count, 0)
    _emulate_stop(block, state, ids, first, idx, score, count)


def _emulate_stop(block: _Block, state: _SearchState, ids, first: int, idx, score, count) -> None:
    """The sequential RANSAC loop over hypotheses ``first .. first + C - 1`` of the problems
    ``ids``, from their state: after every hypothesis the running best (earlier hypothesis on
    ties) and the iteration bound of the largest inlier count so far (of any hypothesis, or of
    a local optimisation at a checkpoint: :func:`_lo_checkpoint`; for RANSAC the best's count,
    for MAGSAC++ a bound that never grows); a problem stops at the first hypothesis that
    reaches its bound. Problems that stopped before ignore the slice, and each ignores the
    hypotheses after its stop. Independent of slicing: the same as one hypothesis at a time."""
    C = score.shape[1]
    device = score.device
    pick = lambda x: block.pick(x, ids)
    prev, prev_count, stopped = pick(state.best_score), pick(state.best_count), pick(state.stopped)
    score = torch.where(stopped[:, None], -float("inf"), score)
    run_count = torch.cummax(torch.cat([prev_count[:, None], count], dim=1), dim=1).values[:, 1:]
    offsets = torch.arange(C, device=device)
    if block.method == "lmeds":
        need = torch.full_like(run_count, block.lmeds_iters)
    else:
        need = iteration_bound(torch.maximum(run_count, pick(block.count_floor)[:, None]), pick(block.n)[:, None],
                                block.confidence, block.max_iters)
    stop_here = (offsets + (first + 1))[None, :] >= need
    finished = stop_here.any(1)
    stop_at = torch.where(finished, stop_here.long().argmax(1), C - 1)
    masked = torch.where(offsets[None, :] <= stop_at[:, None], score, -float("inf"))
    j = masked.argmax(1)
    cand = masked.gather(1, j[:, None])[:, 0]
    better = cand > prev
    state.put("best_score", ids, torch.where(better, cand, prev))
    state.put("best_count", ids, torch.where(stopped, prev_count, run_count.gather(1, stop_at[:, None])[:, 0]))
    if LO_CANDIDATES == 1:  # the best so far, just found: no merge needed (top_score is best_score)
        best_idx = idx.gather(1, j[:, None, None].expand(-1, 1, 4))
        state.put("top_idx", ids, torch.where(better[:, None, None], best_idx, pick(state.top_idx)))
    else:
        _merge_top(state.top_score, state.top_g, state.top_idx, slice(None) if ids is None else ids, masked,
                   offsets + first, idx)
    state.put("drawn", ids, torch.where(stopped, pick(state.drawn), stop_at + (first + 1)))
    state.put("need", ids, need.gather(1, stop_at[:, None])[:, 0])
    state.put("stopped", ids, stopped | finished)


def _planar_samples(planar, idx):
    """The samples ``idx (Pa, C, 4)`` of ``planar (Pa, 4, K)`` coordinates as
    :func:`~depthguided_torch.geometry.solve_minimal_planar` takes them: ``(2, 4, 2, Pa, C)``."""
    Pa, C, _ = idx.shape
    picked = planar.gather(2, idx.reshape(Pa, 1, C * 4).expand(-1, 4, -1))  # (Pa, 4 coordinates, C * 4)
    return picked.view(Pa, 2, 2, C, 4).permute(1, 4, 2, 0, 3).contiguous()


def _merge_top(top_score, top_g, top_idx, act, score, g, idx):
    """Keep the best ``L`` hypotheses seen so far (ties: the earlier hypothesis), in place."""
    L = top_score.shape[1]
    Pa, C = score.shape
    sc = torch.cat([top_score[act], score], 1)
    gg = torch.cat([top_g[act], g[None, :].expand(Pa, C)], 1)
    ii = torch.cat([top_idx[act], idx], 1)
    by_g = torch.argsort(gg, dim=1, stable=True)
    sc, gg, ii = sc.gather(1, by_g), gg.gather(1, by_g), ii.gather(1, by_g[..., None].expand(-1, -1, 4))
    order = torch.argsort(sc, dim=1, descending=True, stable=True)[:, :L]
    top_score[act] = sc.gather(1, order)
    top_g[act] = gg.gather(1, order)
    top_idx[act] = ii.gather(1, order[..., None].expand(-1, -1, 4))


def lmeds_iterations(confidence: float, max_iters: int) -> int:
    """Hypotheses LMedS draws: those needed at 50 % outliers."""
    return int(min(max_iters, iteration_bound(torch.tensor([1]), torch.tensor([2]), confidence, 10**9)))


def select_candidate(src, dst, mask, cand_rows, n, method, threshold, chunk_budget):
    """Index ``(P,)`` of the candidate whose refined model is best (first on ties)."""
    P, L, _ = cand_rows.shape
    K = src.shape[1]
    if L == 1:
        return torch.zeros(P, dtype=torch.long, device=src.device)
    quality = torch.full((P, L), -float("inf"), dtype=torch.float64, device=src.device)
    step = max(1, chunk_budget // max(16 * K * L, 1))
    for start in range(0, P, step):
        sl = slice(start, min(P, start + step))
        p = sl.stop - sl.start
        rep = lambda t: t[sl].repeat_interleave(L, 0)
        rows4 = cand_rows[sl].reshape(p * L, 4)
        system = DLTSystem(rep(src), rep(dst), rep(mask))
        Hn, found = system.minimal(rows4, rows4[:, 0] >= 0)
        _, _, q, _ = refine(method, system, Hn, found, threshold, rep(n), need_quality=True)
        quality[sl] = q.reshape(p, L)
    return quality.argmax(1)
