"""The ``"epipolar_local"`` strategy of :func:`~.filter.depth_guided_filter` (the project's own,
beyond the paper; the steps in :func:`run_epipolar_local`): consensus seeds, batched global
fundamental matrix and homography, depth's choice and refit of the fundamental matrix, the
noise-adaptive epipolar gate, and the local plane-plus-parallax check of every candidate."""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, NamedTuple

import torch

from .degeneracy import within_a_line
from .filter_result import FilterResult
from .noise import median_over, noise_adaptive_gate
from .robust import HomographyFit, fit_homographies

if TYPE_CHECKING:
    from .epipolar import FundamentalFit

__all__ = ["epipolar_threshold", "gate_noise_sigmas", "run_epipolar_local"]


#: a seeded global model replaces the one fitted on all matches when it has this many times more inliers
_SEED_GAIN = 1.1


def _joined(a, b):
    """Two fits (dataclasses of per-problem tensors, e.g. ``FundamentalFit``) as one, ``a``'s
    problems first."""
    return type(a)(*(torch.cat([getattr(a, f.name), getattr(b, f.name).to(getattr(a, f.name).dtype)]) for f in dataclasses.fields(a)))


def _expand_half(x: torch.Tensor, fitted2: torch.Tensor, B: int) -> torch.Tensor:
    """Per-problem values ``x`` of the problems ``fitted2 (B + m,)`` of a ``2B`` batch (all
    matches ``0..B-1`` first, then ``m`` seeded ones), or of all ``2B``, as values of all ``2B``:
    a seeded problem not fitted gets its pair's all-matches value."""
    m = fitted2.numel() - B  # known on the host: no seeded fit means no gather and no scatter
    twice = (2,) + (1,) * (x.dim() - 1)
    if m == 0:
        return (x if x.shape[0] == B else x[:B]).repeat(twice)
    if x.shape[0] != B + m:  # all 2B: read the fitted ones
        x = x[fitted2]
    return x[:B].repeat(twice).index_put((fitted2[B:],), x[B:])


def _two_halves(fit, fitted2: torch.Tensor, B: int):
    """:func:`_expand_half` of every field of a fit (a dataclass of per-problem tensors)."""
    return type(fit)(*(_expand_half(getattr(fit, f.name), fitted2, B) for f in dataclasses.fields(fit)))


def _best_of_two(inliers2: torch.Tensor, B: int) -> torch.Tensor:
    """Per pair, whether the second half of a ``(2B, N)`` inlier batch (the seeded fits) wins."""
    return inliers2[B:].sum(-1) > _SEED_GAIN * inliers2[:B].sum(-1)


def _depth_choice(share2: torch.Tensor, seeded: torch.Tensor, margin: float, B: int) -> torch.Tensor:
    """Per pair ``(B, 1)``, whether the seeded fit wins: where the two fits' depth consistencies
    ``share2 (2B,)`` (all matches first) differ by more than ``margin``, the more consistent
    one; elsewhere ``seeded`` (the support rule of :func:`_best_of_two`)."""
    gap = (share2[B:] - share2[:B])[:, None]
    return torch.where(gap.abs() > margin, gap > 0, seeded)


#: the completed model replaces the searched one where the share of its inliers that follow its law
#: of parallax in depth (core.parallax.parallax_depth_consistency: 0.6-1.0 for the true model of
#: a hard scene pair, below 0.35 for plane-degenerate models that took in false matches and for
#: repetition-shifted ones) is at least _PARALLAX_FLOOR and either _PARALLAX_MARGIN larger, or,
#: where the searched model is plane-dominated (at least _PLANE_DOMINATED of its inliers on the
#: plane), no smaller than _SHARE_SLACK less while the completion keeps _KEPT_SHARE of the
#: searched model's inliers and adds _MORE_INLIERS (a superset: the plane's matches and those
#: off it that a degenerate model missed)
_PARALLAX_FLOOR = 0.5
_PARALLAX_MARGIN = 0.2
_PLANE_DOMINATED = 0.5
_SHARE_SLACK = 0.05
_KEPT_SHARE = 0.98
_MORE_INLIERS = 1.02


#: the depth-consistent refit runs only for the pairs whose chosen model's share of inliers that
#: follow its law of parallax in depth is below this: a model whose inliers already follow depth
#: is left alone. Measured: the right models of the synthetic scenes have 0.74-1.0 with noisy
#: depth (``--depth-noise 0.5``: 0.74-0.88, where a refit on the followers lost up to 16 % of
#: the matches at 0.82 and 0.88), the hard scenes' models that took in repetition's false matches
#: 0.18-0.81; 0.8 keeps the goal datasets' masks, 0.9 cost synthetic 20 at S = 0.5 0.005 F1
_REFIT_BELOW = 0.8


def _depth_refit(F, f_err, f_ok, kpts0, kpts1, depth, f_thr, iters, known=None, known_ok=None):
    """The chosen models ``F (B, 3, 3)`` with their squared Sampson distances ``f_err (B, N)``,
    each replaced by its depth-consistent refit (:func:`~depthguided_torch.core.parallax.depth_consistent_refit`)
    where the chosen model's share of inliers that follow depth is below ``_REFIT_BELOW`` and the
    refit's share is at least ``_PARALLAX_FLOOR`` and no lower (``depth`` ``(B, N)``, NaN where
    unknown). ``known (B,)``: that share where ``known_ok (B,)`` (the depth choice's, on the same
    model and inliers), computed here only for the other pairs. One host read: the pairs to look at."""
    from .parallax import depth_consistent_refit, parallax_depth_consistency

    x0, x1 = kpts0.double(), kpts1.double()
    thr2 = f_thr * f_thr
    if known is None:
        known, known_ok = torch.zeros(F.shape[0], dtype=torch.float64, device=F.device), torch.zeros_like(f_ok[:, 0])
    todo = torch.nonzero(~known_ok | (known < _REFIT_BELOW)).flatten()  # the host read
    if todo.numel() == 0:
        return F, f_err
    before = torch.where(known_ok[todo], known[todo],
                         parallax_depth_consistency(F[todo], x0[todo], x1[todo], (f_err[todo] <= thr2) & f_ok[todo], depth[todo]))
    F2, err2, after = depth_consistent_refit(F[todo], x0[todo], x1[todo], f_ok[todo], depth[todo], threshold=f_thr, iters=iters)
    take = (before < _REFIT_BELOW) & (after >= _PARALLAX_FLOOR) & (after >= before)
    F, f_err = F.clone(), f_err.clone()
    F[todo] = torch.where(take[:, None, None], F2, F[todo])
    f_err[todo] = torch.where(take[:, None], err2, f_err[todo])
    return F, f_err


def _plane_parallax(epi2, f_err2, own_in, own_share, glob2, h_err2, k0x2, k1x2, fit_masks, depth2, f_thr, thr, conf, fitted=None):
    """The global fundamental matrices, each replaced by its completion from the problem's own
    global homography (:func:`~depthguided_torch.core.parallax.plane_parallax_fundamentals`)
    where depth prefers the completion (see ``_PARALLAX_MARGIN``;
    :func:`~depthguided_torch.core.parallax.parallax_depth_consistency`, ``own_share (2B,)``
    that of the searched models' inliers ``own_in (2B, N)`` among their problem's rows, ``depth2 (2B, N)`` image
    0's depth, NaN where unknown; ``h_err2`` the homographies' squared transfer errors); the
    models' squared Sampson distances on all matches; and their depth consistencies. Only the
    problems whose own model leaves room for that (and are ``fitted (2B,)``, default all) are
    completed (one host read)."""
    from .epipolar import FundamentalFit, sampson_distance_sq
    from .parallax import parallax_depth_consistency, plane_parallax_fundamentals

    k0, k1 = k0x2.double(), k1x2.double()
    t2 = f_thr * f_thr
    own_n = own_in.sum(-1)
    on_plane = ((h_err2 < thr * thr) & own_in).sum(-1)
    plane_dominated = glob2.success & (on_plane >= _PLANE_DOMINATED * own_n)
    room = glob2.success & ((own_share <= 1.0 - _PARALLAX_MARGIN) | plane_dominated)
    room = room if fitted is None else room & fitted
    todo = torch.nonzero(room)[:, 0]  # one host read, whatever the batch
    if todo.numel() == 0:
        return epi2, f_err2, own_share
    pp, _ = plane_parallax_fundamentals(glob2.H[todo].double(), k0[todo], k1[todo], fit_masks[todo], threshold=f_thr, plane_threshold=thr,
                                        samples=conf["parallax_samples"], seed=conf["seed"])
    pp_err2 = sampson_distance_sq(pp.F, k0[todo], k1[todo])
    pp_in = (pp_err2 <= t2) & fit_masks[todo] & pp.success[:, None]
    pp_share = parallax_depth_consistency(pp.F, k0[todo], k1[todo], pp_in, depth2[todo])
    todo_share, own_n = own_share[todo], own_n[todo]
    superset = ((pp_in & own_in[todo]).sum(-1) >= _KEPT_SHARE * own_n) & (pp_in.sum(-1) >= _MORE_INLIERS * own_n)
    completes = plane_dominated[todo] & superset & (pp_share >= todo_share - _SHARE_SLACK)
    better = pp.success & (pp_share >= _PARALLAX_FLOOR) & ((pp_share >= todo_share + _PARALLAX_MARGIN) | completes)
    F, err2, inl = epi2.F.clone(), f_err2.clone(), epi2.inliers.clone()
    F[todo] = torch.where(better[:, None, None], pp.F.to(F.dtype), F[todo])
    err2[todo] = torch.where(better[:, None], pp_err2, err2[todo])
    inl[todo] = torch.where(better[:, None], pp.inliers, inl[todo])
    success = epi2.success.clone()
    success[todo] = success[todo] | better
    share = own_share.clone()
    share[todo] = torch.where(better, pp_share, todo_share)
    return FundamentalFit(F, inl, inl.sum(-1), success), err2, share


#: candidates per problem at most on which "is depth sharp?" compares the plain affine model
#: with the depth model: the pair's median ratio needs a sample, not every match (pairs with
#: fewer candidates use all of them). 256 (session 14; was 2048): the ragged benchmark batch in
#: one call 0.92x the time, the six goal datasets' masks and weights bit for bit, 25 of 27 hard
#: scene runs unchanged and two within 0.0001 F1. Step 5 reads the pair's coherence (the median
#: miss of its neighbours' prediction) on the same sample since session 20, so that a pair where
#: the local check abstains fits no other candidate's local model
_GAIN_SAMPLE = 256


def _where_pairs(pairs: torch.Tensor, a, b):
    """The :class:`~depthguided_torch.core.consistency.LocalResiduals` ``a`` on the pairs ``pairs
    (B,)``, ``b`` elsewhere, field by field (``b``'s where ``a`` has none)."""
    pick = lambda x, y: y if x is None or y is None else torch.where(pairs.view(-1, *([1] * (x.ndim - 1))), x, y)
    return type(a)(*(pick(x, y) for x, y in zip(a, b)))


def _evenly_spaced(where: torch.Tensor, most: int) -> torch.Tensor:
    """``(B, N)`` bool: every ``ceil(n / most)``-th True of each row of ``where`` (``n`` its
    count), so at most ``most`` a row, spread over the row; all of them where ``n <= most``."""
    rank = where.long().cumsum(-1) - 1
    stride = ((where.sum(-1, keepdim=True) + most - 1) // most).clamp_min(1)
    return where & (rank % stride == 0)


def _merge_local(first, rest, sample: torch.Tensor):
    """One :class:`~depthguided_torch.core.consistency.LocalResiduals` ``(B, N)`` of two calls on
    disjoint queries: ``first``'s rows where ``sample``, ``rest``'s elsewhere (each query's
    numbers are its own: the same as one call on both). ``plain_err`` (fitted on the sample only)
    is ``inf`` outside it."""
    pick = lambda a, b: torch.where(sample[..., None] if a.ndim == 3 else sample, a, b)
    merged = {f: pick(getattr(first, f), getattr(rest, f)) for f in first._fields if f != "plain_err"}
    plain = None if first.plain_err is None else torch.where(sample, first.plain_err, torch.full_like(first.plain_err, float("inf")))
    return type(first)(**merged, plain_err=plain)


def epipolar_threshold(conf: dict, with_depth: bool) -> float:
    """The epipolar gate's threshold of ``epipolar_local`` in px before noise widens it:
    ``f_threshold``, or by default half of ``threshold`` with depth (the depth-guided local check
    is sharp) and two thirds of it without. ``conf``: a complete filter configuration."""
    if conf["f_threshold"] is not None:
        return conf["f_threshold"]
    return (0.5 if with_depth else 2.0 / 3.0) * conf["threshold"]


def gate_noise_sigmas(conf: dict, with_depth: bool) -> float:
    """How many times a pair's keypoint noise the epipolar gate widens to: ``noise_sigmas``, or by
    default 4 with depth and 3 without (the gate alone decides more there). ``conf``: a complete
    filter configuration."""
    return conf["noise_sigmas"] if conf["noise_sigmas"] is not None else (4.0 if with_depth else 3.0)


def _local_check(conf, kpts0, kpts1, mask, d0, d1, candidates, consensus_nn, tol, with_depth, B, reciprocal=None):
    """Steps 3-5 of :func:`run_epipolar_local`: which candidates agree with their neighbours'
    local motion (``keep``, ``(B, N)``) and each one's squared ratio of error to limit (0 where
    the check abstains, inf where it could not judge). ``reciprocal``: ``(r0, r1, usable)``,
    the normalised reciprocals of the two images' depth and the pairs that have them, for the
    parallax term (``parallax_depth``); None: the depth as given."""
    from .consistency import local_affine_residuals
    from .neighbours import knn_indices, knn_within

    # 3. depth-guided local motion, from both images
    if with_depth:
        da, db = d0[..., None].to(torch.float64), d1[..., None].to(torch.float64)
        x0, x1 = kpts0.double(), kpts1.double()
        views = ((x0, x1, torch.cat([x0, conf["depth_weight"] * da], -1), torch.cat([x0, da], -1)),
                 (x1, x0, torch.cat([x1, conf["depth_weight"] * db], -1), torch.cat([x1, db], -1)))
    else:
        views = ((kpts0, kpts1, kpts0, None), (kpts1, kpts0, kpts1, None))
    k = conf["neighbors"]
    # only the candidates are judged (their neighbours are candidates too)
    # both views in one call (2B problems)
    cat = lambda j: None if views[0][j] is None else torch.cat([views[0][j].double(), views[1][j].double()], 0)
    cand2 = candidates.repeat(2, 1)
    halves = lambda r: [type(r)(*(None if f is None else f[:B] for f in r)), type(r)(*(None if f is None else f[B:] for f in r))]
    # the sample on which steps 4 and 5 read the pair's statistics (evenly spaced, at most
    # _GAIN_SAMPLE candidates a pair): its local fits come first
    sample = _evenly_spaced(candidates, _GAIN_SAMPLE)
    sample2 = sample.repeat(2, 1)
    # without depth both views search the images' own coordinates, as the consensus did over
    # all matches: the candidates' neighbours are read from its lists where they hold enough.
    # With depth the pseudo-3D search runs per view: image 0's for every candidate, image 1's
    # for the sample here and below for the candidates image 0's fit rejects (each also asks
    # one candidate of every pair, so that the searches run the same way whatever the data)
    one = candidates & (candidates.long().cumsum(-1) == 1)
    if with_depth:
        feats = cat(2)
        local_nn = torch.cat([knn_indices(feats[:B], candidates, k, queries=candidates),
                              knn_indices(feats[B:], candidates, k, queries=sample | one)], 0)
    else:
        local_nn = knn_within(cat(2), cand2, k, consensus_nn)

    regressors = [cat(3)]  # the local model's regressors (x, y, d) of both views (2B problems)

    def fit_local(queries, compare_plain):
        return halves(local_affine_residuals(cat(0), cat(1), cand2, cat(2), k=k, regress_on=regressors[0], queries=queries,
                                             neighbours=local_nn, compare_plain=compare_plain))

    if with_depth and reciprocal is not None:
        # the parallax term is exact in inverse depth (x' ~ H x + e' / Z): the reciprocal of the
        # depth replaces it where asked, or (auto) where its local fits predict the pair's sample
        # better. The sample is fitted both ways in one call (4B problems: each query's numbers
        # are its own), the plain model on the first form's half only (it does not depend on it)
        r0, r1, usable = reciprocal
        inverse_regressors = torch.cat([torch.cat([x0, r0[..., None].double()], -1), torch.cat([x1, r1[..., None].double()], -1)], 0)
        twice = lambda t: torch.cat([t, t], 0)
        both = local_affine_residuals(twice(cat(0)), twice(cat(1)), twice(cand2), twice(cat(2)), k=k,
                                      regress_on=torch.cat([regressors[0], inverse_regressors], 0), queries=twice(sample2),
                                      neighbours=twice(local_nn), compare_plain=torch.cat([sample2, torch.zeros_like(sample2)], 0))
        quarters = [type(both)(*(None if f is None else f[j * B:(j + 1) * B] for f in both)) for j in range(4)]
        first, second = quarters[:2], [q._replace(plain_err=None) for q in quarters[2:]]  # the plain model's errors are first's
        if conf["parallax_depth"] == "inverse":
            use = usable
        else:
            typical = lambda fits: torch.stack([median_over(r.err, sample) for r in fits]).mean(0)
            use = usable & (typical(second) < typical(first))
        first = [_where_pairs(use, b, a) for a, b in zip(first, second)]
        regressors[0] = torch.where(use.repeat(2)[:, None, None], inverse_regressors, regressors[0])
    else:
        first = fit_local(sample2, sample2 if with_depth else False)
    # 5. is the pair's motion locally coherent? Where the typical candidate of the sample misses
    # its neighbours' prediction by more than coherence_ratio times the tolerance (a scene in
    # depth without sharp depth to guide it, foliage, wires), a miss is no evidence against a
    # match: the local check abstains there and the epipolar gate decides, so the other
    # candidates' local fits are needed only in coherent pairs
    best_err = torch.minimum(*[torch.where(r.enough, r.err, torch.full_like(r.err, float("inf"))) for r in first])
    coherent = ~(median_over(best_err, sample)[:, None] > conf["coherence_ratio"] * tol)  # (B, 1); no candidates: coherent
    # 4. is depth sharp? Exact depth of a scene with parallax cuts the local prediction error;
    # blunt depth (monocular noise, blurred edges) or a scene without parallax does not. Where it
    # is blunt, a match is rejected only when it also misses by extrapolation_ratio of its
    # neighbourhood radius: isolated true matches survive, decisive outliers do not (read on the
    # sample, whose fits are the first call's)
    slack = torch.zeros(B, 1, dtype=torch.float64, device=mask.device)
    if with_depth:
        gain = torch.stack([median_over(r.plain_err, sample) / median_over(r.err, sample).clamp_min(1e-9)
                            for r in first]).mean(0)  # plain affine maps on the same neighbourhoods
        blunt = ~(gain >= conf["parallax_gain"])  # a pair without candidates counts as blunt
        slack = conf["extrapolation_ratio"] * blunt.to(torch.float64)[:, None]

    def limit_of(r):
        return torch.maximum(torch.maximum(3.0 * r.spread, tol), slack.clamp_min(conf["radius_tolerance"]) * r.radius)

    # the other candidates of coherent pairs: a candidate passes if either view agrees, so view 1
    # is fitted only where view 0 disagrees (the same verdicts as fitting both everywhere)
    todo, none = candidates & ~sample & coherent, torch.zeros_like(candidates)
    view0 = _merge_local(first[0], fit_local(torch.cat([todo, none]), False)[0], sample)
    disagrees = todo & ~(view0.enough & (view0.err < limit_of(view0)))
    if with_depth:  # (fit_local reads local_nn when called)
        nn1 = knn_indices(feats[B:], candidates, k, queries=disagrees | one)
        local_nn = torch.cat([local_nn[:B], torch.where(disagrees[..., None], nn1, local_nn[B:])], 0)
    view1 = _merge_local(first[1], fit_local(torch.cat([none, disagrees]), False)[1], sample)
    consistent = torch.zeros_like(mask)
    local_r2 = torch.full(mask.shape, float("inf"), dtype=torch.float64, device=mask.device)
    for r in (view0, view1):
        limit = limit_of(r)
        consistent = consistent | (r.enough & (r.err < limit))
        ratio2 = r.err_sq / limit.square().clamp_min(1e-300)
        local_r2 = torch.minimum(local_r2, torch.where(r.enough, ratio2, torch.full_like(ratio2, float("inf"))))
    # 5. (the coherence read above) where the pair's motion is not locally coherent the local
    # check abstains: every candidate is kept
    abstain = ~coherent & candidates
    consistent = consistent | abstain
    local_r2 = torch.where(abstain, torch.zeros_like(local_r2), local_r2)
    keep = consistent & candidates & mask
    return keep, local_r2


#: matches per pair (evenly spaced) whose seed counts first decide whether a pair needs its seeds
#: at all (:func:`_seeds_where_needed`); a pair of at most this many matches is counted whole
_SEED_SAMPLE = 256
#: sampled seeds that a pair needs before its sample may settle that its seeds are covered
_SEED_SAMPLE_MIN = 32
#: standard errors of the sampled cover above ``seed_cover`` that settle it
_SEED_SAMPLE_Z = 2.0


def _seeds_where_needed(conf, kpts0, kpts1, mask, explained) -> torch.Tensor:
    """The seeds ``(B, N)`` of the pairs that may need their seeded fits, and ``mask`` for the
    pairs that certainly do not (the seeds decide nothing else where no 2D local check reads the
    consensus's neighbour lists).

    The seeded fits run only where the all-matches model explains less than ``seed_cover`` of
    the seeds (``explained``, step 1 of :func:`run_epipolar_local`). The seed counts of an
    evenly spaced sample of ``_SEED_SAMPLE`` matches a pair (their neighbours searched among all
    matches) estimate that share: a pair whose sampled share lies ``_SEED_SAMPLE_Z`` binomial
    standard errors above ``seed_cover`` (with at least ``_SEED_SAMPLE_MIN`` sampled seeds) is
    settled; the other matches of the other pairs are counted next, so that their seeds, cover
    and seeded fits are exactly those of a full count (a count does not depend on which other
    matches are counted; a sample that is the whole pair is the full count). The second search
    also asks one match of every other pair among its first few, and ignores it: both searches
    run the same way whatever the data (a fixed number of host reads). Most pairs are settled by the
    sample: the consensus, a kNN search of every match in both images, then costs a fifth to a
    tenth (1k / 20k matches)."""
    from .consistency import neighbour_consensus

    k, shared_min = conf["consensus_k"], conf["seed_shared"]
    sample = _evenly_spaced(mask, _SEED_SAMPLE)
    shared = neighbour_consensus(kpts0, kpts1, mask, k=k, queries=sample)
    seeds = sample & (shared >= shared_min)
    whole = (sample == mask).all(-1)
    m = seeds.sum(-1).to(torch.float64)
    share = (explained & seeds).sum(-1).to(torch.float64) / m.clamp_min(1)
    p = float(conf["seed_cover"])
    if p > 1.0:  # every pair's seeded fits run (seed_cover above 1): none is settled
        settled = torch.zeros_like(whole)
    else:
        settled = ~whole & (m >= _SEED_SAMPLE_MIN) & (share >= p + _SEED_SAMPLE_Z * torch.sqrt(p * (1.0 - p) / m.clamp_min(1)))
    counted = ~whole & ~settled
    # the other pairs take part with their first match asking among their first 2k + 2 (a tree
    # of a few points: the search's cost is the counted pairs'; its path does not change)
    rank = mask.long().cumsum(-1)
    rest = torch.where(counted[:, None], mask & ~sample, mask & (rank == 1))
    among = torch.where(counted[:, None], mask, mask & (rank <= 2 * k + 2))
    shared = torch.where(sample, shared, neighbour_consensus(kpts0, kpts1, among, k=k, queries=rest))
    seeds = torch.where(counted[:, None], mask & (shared >= shared_min), seeds)
    return torch.where(settled[:, None], mask, seeds)  # settled: no seeded fits (seeds == mask)



class _GlobalModels(NamedTuple):
    """Step 1 of :func:`run_epipolar_local`, per pair (``B`` pairs; ``2B`` rows: the fits on all
    matches first, then those on the seeds)."""

    epi2: FundamentalFit  # (2B): both halves' fundamental matrices (completed from the plane where depth preferred it)
    glob2: HomographyFit  # (2B): both halves' global homographies
    h_err2: torch.Tensor  # (2B, N) the homographies' squared transfer errors
    seeded_f: torch.Tensor  # (B, 1) whether the seeded fundamental matrix was chosen
    chosen_F: torch.Tensor  # (B, 3, 3) float64, the chosen one (refitted on the matches that follow depth where asked)
    f_err: torch.Tensor  # (B, N) its squared Sampson distances
    f_ok: torch.Tensor  # (B, N) real rows of pairs whose chosen fit succeeded
    consensus_nn: torch.Tensor | None  # the consensus's neighbour lists where the 2D local check reads them


def _global_models(conf, kpts0, kpts1, mask, d0, v0, f_thr, thr, sigmas) -> _GlobalModels:
    """Step 1 of :func:`run_epipolar_local`: the seeds, the global fundamental matrix and
    homography fitted on all matches and (where needed) on the seeds, depth's choice between them
    and its refit of the chosen fundamental matrix."""
    from .consistency import neighbour_consensus
    from .epipolar import fit_fundamentals, sampson_distance_sq
    from .geometry import transfer_error_sq
    from .parallax import parallax_depth_consistency

    B = kpts0.shape[0]
    with_depth = d0 is not None
    fit_kw = {"method": conf["method"], "threshold": thr, "confidence": conf["confidence"], "max_iters": conf["max_iters"], "seed": conf["seed"],
              "chunk_budget": conf["chunk_budget"]}
    k0x2, k1x2, real2 = kpts0.repeat(2, 1, 1), kpts1.repeat(2, 1, 1), mask.repeat(2, 1)
    f_kw = {"threshold": f_thr, "confidence": conf["confidence"], "max_iters": conf["max_iters"], "seed": conf["seed"],
            "bound_sigmas": sigmas if conf["search_noise_bound"] else 0.0}
    epi_all = fit_fundamentals(kpts0, kpts1, mask, **f_kw)
    # the seeded fits only where the all-matches model leaves seeds unexplained at the pair's
    # noise-adaptive gate (see seed_cover); elsewhere the seeded half copies the all-matches
    # fits (ties go to them: the same result)
    err_all = sampson_distance_sq(epi_all.F.double(), kpts0.double(), kpts1.double())
    ok_all = mask & epi_all.success[:, None]
    gate_all, _ = noise_adaptive_gate(err_all, ok_all, f_thr, thr, sigmas)
    explained = epi_all.inliers | ((err_all <= gate_all.square()) & ok_all)  # the fit's own inliers: at low noise exactly as before
    if with_depth or not conf["local_without_depth"]:  # no 2D local check to read the consensus's neighbour lists
        seeds, consensus_nn = _seeds_where_needed(conf, kpts0, kpts1, mask, explained), None
    else:
        shared, consensus_nn = neighbour_consensus(kpts0, kpts1, mask, k=conf["consensus_k"], return_neighbours=True)
        seeds = mask & (shared >= conf["seed_shared"])
    seeds = torch.where((seeds.sum(-1) >= 16)[:, None], seeds, mask)
    cover = (explained & seeds).sum(-1).to(torch.float64) / seeds.sum(-1).clamp_min(1).to(torch.float64)
    reseed = (seeds != mask).any(-1) & ~(cover >= conf["seed_cover"])
    fitted2 = torch.cat([torch.arange(B, device=mask.device), B + torch.nonzero(reseed).flatten()])  # (B + m,), one host read
    seeded = fitted2[B:] - B
    epi_seeded = fit_fundamentals(kpts0[seeded], kpts1[seeded], seeds[seeded], **f_kw)
    epi2 = _two_halves(_joined(epi_all, epi_seeded), fitted2, B)
    fit_masks = torch.cat([mask, torch.where(reseed[:, None], seeds, mask)], 0)
    err_seeded = sampson_distance_sq(epi_seeded.F.double(), kpts0[seeded].double(), kpts1[seeded].double()) if seeded.numel() else err_all[:0]
    f_err2 = _expand_half(torch.cat([err_all, err_seeded]), fitted2, B)
    f_in2 = (f_err2 <= f_thr * f_thr) & real2 & epi2.success[:, None]
    plane_iters = conf["max_iters"] if conf["plane_iters"] is None else min(conf["max_iters"], conf["plane_iters"])
    # the homography's search needs to find only a plane that explains plane_share of the
    # fundamental matrix's inliers among its rows (COLMAP's min_inlier_ratio, per problem)
    fit_n = fit_masks.sum(-1).clamp_min(1).to(torch.float64)
    # with search_noise_bound F's inliers are counted within the pair's noise-adaptive gate, as
    # for F's own bound: a fixed gate undercounts them at high keypoint noise and the plane's
    # search then runs on for a plane explaining a share of too few
    f_in_floor = f_in2
    if conf["search_noise_bound"]:
        f_in_floor = (f_err2 <= gate_all.repeat(2, 1).square()) & real2 & epi2.success[:, None]
    plane_floor = conf["plane_share"] * (f_in_floor & fit_masks).sum(-1).to(torch.float64) / fit_n
    glob2 = _two_halves(fit_homographies(k0x2[fitted2], k1x2[fitted2], fit_masks[fitted2], **{**fit_kw, "max_iters": plane_iters},
                                         min_inlier_ratio=plane_floor[fitted2]), fitted2, B)
    h_err2 = transfer_error_sq(glob2.H.double(), k0x2.double(), k1x2.double())
    share2 = None  # with depth: how well each fit's inliers follow its law of parallax in depth
    if with_depth and (conf["parallax_samples"] or conf["depth_choice_margin"] is not None):
        depth2 = torch.where(v0, d0, torch.full_like(d0, float("nan"))).repeat(2, 1)
        own_in2 = f_in2 & fit_masks  # each fit's inliers among its own rows
        share2 = _expand_half(parallax_depth_consistency(epi2.F[fitted2], k0x2[fitted2].double(), k1x2[fitted2].double(),
                                                         own_in2[fitted2], depth2[fitted2]), fitted2, B)
        if conf["parallax_samples"]:  # a dominant plane: F completed from it, where depth prefers it
            completed = _plane_parallax(epi2, f_err2, own_in2, share2, glob2, h_err2, k0x2, k1x2, fit_masks, depth2, f_thr, thr, conf,
                                        fitted=torch.cat([torch.ones_like(reseed), reseed]))
            epi2, f_err2, share2 = _two_halves(completed[0], fitted2, B), _expand_half(completed[1], fitted2, B), _expand_half(completed[2], fitted2, B)
    f_ok2 = real2 & epi2.success[:, None]
    seeded_f = _best_of_two((f_err2 <= f_thr * f_thr) & f_ok2, B)[:, None]  # the two fits compete at the fixed gate
    if share2 is not None and conf["depth_choice_margin"] is not None:  # ... or by depth, where it tells them apart
        seeded_f = _depth_choice(share2, seeded_f, conf["depth_choice_margin"], B)
    f_err = torch.where(seeded_f, f_err2[B:], f_err2[:B])
    f_ok = torch.where(seeded_f, f_ok2[B:], f_ok2[:B])
    chosen_F = torch.where(seeded_f[:, :, None], epi2.F[B:], epi2.F[:B]).double()
    if with_depth and conf["depth_refits"]:  # a model that took in repetition's false matches, refitted on those that follow depth
        # the depth choice's share of the all-matches fit is the chosen model's where that fit is chosen (the seeded
        # fit's was measured on its seeds only)
        known = None if share2 is None else (share2[:B], ~seeded_f[:, 0])
        chosen_F, f_err = _depth_refit(chosen_F, f_err, f_ok, kpts0, kpts1, torch.where(v0, d0, torch.full_like(d0, float("nan"))), f_thr,
                                       conf["depth_refits"], *(known or ()))
    return _GlobalModels(epi2, glob2, h_err2, seeded_f, chosen_F, f_err, f_ok, consensus_nn)


class _Gate(NamedTuple):
    """Step 2 of :func:`run_epipolar_local`, per pair."""

    candidates: torch.Tensor  # (B, N) the matches the local check judges
    planar: torch.Tensor  # (B,) pairs whose homography explains planar_ratio of the candidates (its inliers are the candidates)
    h_used: torch.Tensor  # (B, 1) pairs whose homography is a plane that matters (plane_support)
    seeded_h: torch.Tensor  # (B, 1) whether the seeded homography was chosen
    gate: torch.Tensor  # (B, 1) the noise-adaptive epipolar gate, px
    tol: torch.Tensor  # (B, 1) the local tolerance, px, grown with the noise


def _epipolar_gate(conf, models: _GlobalModels, mask, f_thr, thr, sigmas, tol: float, with_depth: bool) -> _Gate:
    """Step 2 of :func:`run_epipolar_local`: the candidates within the pair's noise-adaptive gate of
    the chosen fundamental matrix, with the global homography's inliers where it is a plane that
    matters; near-planar pairs keep the homography's inliers."""
    B = mask.shape[0]
    real2, glob2, h_err2, f_err, f_ok = mask.repeat(2, 1), models.glob2, models.h_err2, models.f_err, models.f_ok
    h_inl2 = (h_err2 < thr * thr if conf["method"] == "magsac++" else h_err2 <= thr * thr) & real2 & glob2.success[:, None]
    seeded_h = _best_of_two(h_inl2, B)[:, None]
    h_inl = torch.where(seeded_h, h_inl2[B:], h_inl2[:B])
    gate, sigma = noise_adaptive_gate(f_err, f_ok, f_thr, thr, sigmas)  # (B, 1) px
    # the local tolerance follows the noise too: a true match misses its neighbours' prediction
    # by the noise of its own keypoints and theirs (about sqrt(2) sigma per axis)
    tol = torch.maximum(torch.full_like(gate, tol), 1.5 * sigmas * sigma)
    f_inl = (f_err <= gate.square()) & f_ok
    # the homography's inliers join the gate where it is a plane that matters: it explains at
    # least plane_support of the fundamental matrix's inliers (a minimal sample's homography in a
    # scene without a dominant plane admits its own four matches, false ones included)
    h_share = (h_inl & mask).sum(-1).to(torch.float64) / (f_inl & mask).sum(-1).clamp_min(1).to(torch.float64)
    h_used = (h_share >= conf["plane_support"])[:, None]
    h_inl = h_inl & h_used
    candidates = (f_inl | h_inl) & mask
    explained = (h_inl & candidates).sum(-1).to(torch.float64) / candidates.sum(-1).clamp_min(1).to(torch.float64)
    planar_ratio = conf["planar_ratio"] if conf["planar_ratio"] is not None else (1.0 if with_depth else 0.95)
    planar = explained >= planar_ratio
    candidates = torch.where(planar[:, None], h_inl, candidates)

    return _Gate(candidates, planar, h_used, seeded_h, gate, tol)


def _soft_weights(models: _GlobalModels, gated: _Gate, mask, local_r2, degenerate, thr) -> torch.Tensor:
    """Soft scores in ``[0, 1]``: the gate (Sampson distance / the pair's gate, or the
    homography's transfer error / ``threshold``) times the local check (error to the neighbours'
    prediction / its limit), each ``1 / (1 + r^8)`` (0.5 at the tolerance); 0 on padding, on
    matches no check could score and in degenerate pairs."""
    B = mask.shape[0]
    seeded_h, glob2 = gated.seeded_h, models.glob2
    f_r2 = models.f_err / gated.gate.square()
    h_err2_picked = torch.where(seeded_h, models.h_err2[B:], models.h_err2[:B])
    h_r2 = h_err2_picked / (thr * thr)
    h_ok = torch.where(seeded_h, glob2.success[B:, None], glob2.success[:B, None])
    inf = torch.full_like(h_r2, float("inf"))
    h_r2 = torch.where(h_ok & gated.h_used, h_r2, inf)
    f_r2 = torch.where(models.f_ok & ~gated.planar[:, None], f_r2, inf)
    gate_r2 = torch.minimum(f_r2, h_r2)
    scored = mask & torch.isfinite(gate_r2) & torch.isfinite(local_r2)
    safe = lambda t: torch.where(scored, t, torch.zeros_like(t))  # no inf in the graph
    soft = lambda r2: 1.0 / (1.0 + r2.square().square())  # 1 / (1 + r^8): 0.5 at the tolerance
    scored = scored & ~degenerate[:, None]
    return torch.where(scored, soft(safe(gate_r2)) * soft(safe(local_r2)), torch.zeros_like(gate_r2)).to(glob2.weights.dtype)


def _reported_models(models: _GlobalModels, gated: _Gate, degenerate) -> dict:
    """The chosen global models, for callers that report them (``fundamental``, ``homography``:
    NaN where a fit failed or the pair is degenerate)."""
    B = degenerate.shape[0]
    epi2, glob2 = models.epi2, models.glob2
    nan = lambda t: torch.full_like(t, float("nan"))
    pick = lambda two, seeded: torch.where(seeded[:, :, None], two[B:], two[:B])
    usable = lambda ok: ok & ~degenerate[:, None, None]
    return {"fundamental": torch.where(usable(pick(epi2.success[:, None, None], models.seeded_f)), models.chosen_F.to(epi2.F.dtype),
                                       nan(epi2.F[:B])).detach(),
            "homography": torch.where(usable(pick(glob2.success[:, None, None], gated.seeded_h)), pick(glob2.H, gated.seeded_h),
                                      nan(glob2.H[:B])).detach()}


def run_epipolar_local(conf, kpts0, kpts1, mask, d0, d1, v0, v1, paper: FilterResult | None = None, reciprocal=None) -> FilterResult:
    """The ``"epipolar_local"`` strategy, batched over pairs.

    1. Seeds: matches that share at least ``seed_shared`` of their ``consensus_k`` nearest
       neighbours in image 0 and in image 1 (:func:`~depthguided_torch.core.consistency.neighbour_consensus`).
       The global homography and fundamental matrix are fitted twice, on all matches and on
       the seeds (all matches where a pair has fewer than 16 seeds); the seeded model wins
       where it has 10 % more inliers among all matches. The seeded fits run only for the
       pairs whose all-matches fundamental matrix explains less than ``seed_cover`` of their
       seeds within the pair's noise-adaptive gate (step 2; at low noise ``f_threshold``, so that
       keypoint noise alone does not make a right model look as if it missed the seeds): the
       seeded search samples and scores the seeds only, so where that model explains nearly
       all of them it would find it again (measured with the seeded fits forced everywhere:
       the seeded model never won above a cover of 0.86 at ``f_threshold``, 0.87 at twice it,
       on the project's datasets and hard scenes). With depth (and with
       ``local_without_depth=False`` in 2D) the seeds decide nothing else, so their count runs
       first on a sample of each pair and goes on to every match only where the sample cannot
       settle the cover (:func:`_seeds_where_needed`: the same seeds where they are used). Such pairs skip the
       seeded homography too: the six goal datasets keep their masks bit for bit; on pycolmap's
       generated scenes (no dominant plane, where the seeded homography often won) verification
       keeps 0.02-0.03 % more matches, precision 0.0002-0.0003 lower, recall unchanged. Seeds rescue pairs
       with few inliers (SUIRD's hardest pair: 11 % inliers), all matches keep the pairs whose
       seeds miss a plane. The fundamental matrix is fitted first: the homography serves the
       planar test and adds a dominant plane's inliers, so its search stops once it would have
       found (with ``confidence``) a plane explaining ``plane_share`` of the fundamental
       matrix's inliers (``fit_homographies(min_inlier_ratio=...)``, COLMAP's
       ``min_inlier_ratio`` per pair); a scene without a dominant plane no longer runs all
       ``max_iters`` hypotheses. ``plane_iters`` caps the search too.
       With depth, each fundamental matrix may be replaced by its completion from the plane
       (``parallax_samples``, :func:`_plane_parallax`), and the two then compete by depth
       first: where the shares of their inliers whose parallax follows one law in depth
       (:func:`~depthguided_torch.core.parallax.parallax_depth_consistency`) differ by more
       than ``depth_choice_margin``, the more consistent one wins, else the one with 10 % more
       inliers (repetition gives a false model as much support as the true one). Then, with
       depth (``depth_refits``), a chosen model whose inliers follow its law of parallax in depth
       poorly (a share below ``_REFIT_BELOW``) is refitted on those that follow it
       (:func:`~depthguided_torch.core.parallax.depth_consistent_refit`) and replaced where the
       refit's share is at least ``_PARALLAX_FLOOR`` and no lower: a model that took in a shifted
       facade's false matches along its epipolar lines loses them, and the true matches they
       tilted it away from come back.
    2. Epipolar gate: candidates are the matches within the gate (Sampson distance) of the
       fundamental matrix, plus the inliers of the global homography where it explains at least
       ``plane_support`` of the fundamental matrix's inliers (0 by default: always). The gate is
       ``f_threshold``, widened per pair to ``noise_sigmas`` times the keypoint noise estimated
       from the pair's Sampson distances (at most 1.5 ``threshold``); the local tolerance of
       step 3 grows with it (1.5 ``noise_sigmas`` sigma). A pair whose global
       homography already explains ``planar_ratio`` of the candidates is planar (the
       fundamental matrix is degenerate there): its matches are the homography's inliers.
    3. Local consistency: every candidate must agree, within ``local_tolerance`` px (or 3 times
       its neighbours' own residual, or ``radius_tolerance`` times its neighbourhood's radius), with the local motion of its ``neighbors`` nearest
       candidates in pseudo-3D ``(x, y, depth_weight * d)``. With depth the local model is affine
       in ``(x, y)`` plus a term in depth (plane plus parallax: in a rigid scene the
       displacement is affine in position plus a parallax term in depth), so a neighbourhood
       that straddles a depth edge still predicts well. The check runs from image 0 (with
       depth 0) and from image 1 (with depth 1); a candidate passes if either agrees. Without
       depth the local model is a plain affine map; ``local_without_depth=False`` skips steps
       3-5 for pairs without depth (the gate decides alone, as in SfM verification, where a
       neighbour-motion veto without depth cannot tell a true match's parallax from an error).
       The parallax term is exact in inverse depth (``x' ~ H x + e' / Z``) and only
       approximately linear in depth: a neighbourhood spanning depths in a ratio of 4 (trees,
       poles, clutter) then misses its own true matches. ``parallax_depth="auto"`` fits the
       pair's sample of step 4 with the depth as given and with its reciprocal and keeps the
       form whose median prediction error is lower (the reciprocal only where every valid depth
       is positive): depth ``Z`` and inverse depth or disparity both get the exact form.
       ``"given"`` / ``"inverse"`` force one; the neighbour search keeps the depth as given.
    4. Sharp or blunt depth, per pair: depth is sharp where the depth term cuts the median
       local prediction error of the candidates by ``parallax_gain`` (compared with a plain
       affine map on the same neighbours). Where it is blunt (monocular depth, or a scene
       without parallax), the tolerance of step 3 also grows to ``extrapolation_ratio`` times
       the match's median distance to its neighbours in pseudo-3D, so only decisive outliers
       are rejected and isolated true matches, whose local model extrapolates, are kept.
       ``planar_ratio`` defaults to 0.95 without depth and is off (1.0) with depth: there the
       depth-guided check verifies the off-plane candidates itself.
    5. Coherence, per pair: where the median candidate misses its neighbours' prediction by
       more than ``coherence_ratio`` times the tolerance, neighbouring matches do not share one
       local motion (points scattered in depth without sharp depth to model the parallax:
       pycolmap's synthetic scenes, foliage, clutter), so a miss is no evidence: the local check
       abstains and the gate decides. Measured medians: at most 0.27 on the project's datasets,
       1.6-4.5 on pycolmap's scenes without depth. The median is read on the sample of step 4
       (at most ``_GAIN_SAMPLE`` candidates, evenly spaced; all of a smaller pair), whose local
       fits run first: a pair that abstains fits no other candidate's local model.
    6. Degenerate pairs: where the kept matches lie, in either image, within a line or on one
       point (their spread across the narrowest direction at most the pair's gate:
       :mod:`~depthguided_torch.core.degeneracy`), no model is determined (any F whose epipole or
       epipolar line that is explains them all, and they agree locally as well): the pair keeps
       nothing, and its ``fundamental`` and ``homography`` are NaN.

    ``paper``: the recipe's result for the same input (:func:`~.filter.depth_guided_filter` runs it
    only with ``return_clusters=True``), whose ``labels0``/``labels1``, ``homographies``,
    ``cluster_ids``, ... the result then carries; the kept matches are decided by steps 1-5 either way.
    ``weights`` are soft scores of steps 2 and 3 (see :class:`FilterResult`).
    """
    t_cluster = time.perf_counter()
    B = kpts0.shape[0]
    # padding values never enter the computation (NaN there would poison the fits' normal
    # matrices, 0 * NaN): the steps below mask their sums, not their inputs
    zero = torch.zeros((), dtype=kpts0.dtype, device=kpts0.device)
    kpts0, kpts1 = torch.where(mask[..., None], kpts0, zero), torch.where(mask[..., None], kpts1, zero)
    thr = conf["threshold"]
    with_depth = d0 is not None
    # with depth the parallax-aware local check is sharp: a tight gate and tolerance; without
    # depth the local model is a plain affine map and needs more room
    f_thr = epipolar_threshold(conf, with_depth)
    tol = conf["local_tolerance"] if conf["local_tolerance"] is not None else (4.0 / 3.0 if with_depth else 8.0 / 3.0) * thr
    sigmas = gate_noise_sigmas(conf, with_depth)

    # 1. seeds, and the global models fitted on all matches and on the seeds
    models = _global_models(conf, kpts0, kpts1, mask, d0, v0, f_thr, thr, sigmas)
    # 2. the epipolar gate; near-planar pairs keep the homography's inliers
    gated = _epipolar_gate(conf, models, mask, f_thr, thr, sigmas, tol, with_depth)
    # 3-5. the local check of every candidate
    if not (with_depth or conf["local_without_depth"]):  # the gate decides alone
        keep = gated.candidates & mask
        local_r2 = torch.zeros(mask.shape, dtype=torch.float64, device=mask.device)
    else:
        keep, local_r2 = _local_check(conf, kpts0, kpts1, mask, d0, d1, gated.candidates, models.consensus_nn, gated.tol, with_depth, B,
                                      reciprocal)
    # 6. a kept set within a line, or on one point, of either image determines no model: an F whose
    # epipole or epipolar line it is explains every match, and the matches agree locally too
    degenerate = within_a_line(kpts0, kpts1, keep, gated.gate[:, 0])
    keep = keep & ~degenerate[:, None]
    weights = _soft_weights(models, gated, mask, local_r2, degenerate, thr)
    reported = _reported_models(models, gated, degenerate)

    if mask.device.type == "cuda":
        torch.cuda.synchronize(mask.device)
    fit_s = time.perf_counter() - t_cluster
    if paper is not None:
        timings = {"clustering": paper.timings.get("clustering", 0.0), "fit": paper.timings.get("fit", 0.0) + fit_s}
        return dataclasses.replace(paper, inliers=keep, weights=weights, timings=timings, **reported)
    N = mask.shape[1]
    hdtype = kpts0.dtype if kpts0.dtype == torch.float64 else torch.float32
    no_labels = torch.full((B, N), -1, dtype=torch.long, device=mask.device)
    return FilterResult(
        inliers=keep, labels0=no_labels, labels1=no_labels.clone(), weights=weights, inliers0=keep.clone(), inliers1=keep.clone(),
        depth_used=with_depth, homographies=torch.zeros(0, 3, 3, dtype=hdtype, device=mask.device),
        cluster_ids=torch.zeros(0, 3, dtype=torch.long, device=mask.device), cluster_success=torch.zeros(0, dtype=torch.bool, device=mask.device),
        num_clusters=torch.zeros(B, 2, dtype=torch.long, device=mask.device), timings={"clustering": 0.0, "fit": fit_s}, **reported,
    )
