"""Batched, masked robust homography estimation: RANSAC, LMedS and MAGSAC++.

One call fits many independent correspondence problems at once, on CPU or GPU::

    fit = fit_homographies(src, dst, mask, method="magsac++", threshold=3.0, seed=0)

How it works
------------
Steps 2-3 are :mod:`.homography_search`, step 4 :mod:`.homography_refinement`; the samples come from
:mod:`.sampling`, MAGSAC++'s loss and weights from :mod:`.magsac`.

1. Real rows are compacted to the front of every problem and each problem is Hartley-normalised.
2. Problems are grouped into blocks of similar size (so a 5-row problem is not padded to 300)
   sized so that ``problems * hypotheses * rows`` stays under ``chunk_budget`` elements.
3. For a block, a chunk of minimal samples is drawn for every active problem at once from a
   counter-based hash of ``(seed, number of real rows, hypothesis index)``: no per-problem RNG
   state, so a problem's result does not depend on which other problems share the batch or how
   the work is chunked. Samples are 4 distinct real rows; degenerate ones (collinear triples,
   orientation flips) are rejected. Each sample is solved in closed form (on samples laid out
   planar, hypotheses last, so that every op runs on contiguous rows) and pre-tested on 32
   fixed rows of its problem (problems of at least 128 rows); once the best so far (a running
   maximum in hypothesis order) has at least half of those rows as inliers, only hypotheses with
   at least half its pre-test inliers are scored on every row, in one tensor op for the chunk
   (below that, a 32-row count is too noisy to reject on: every hypothesis is scored; problems
   that kept few hypotheses are scored in a tier of their own). The per-problem adaptive
   stopping rule for ``confidence`` is evaluated hypothesis by hypothesis (a cumulative
   maximum of the inlier counts; the best: on equal scores the earlier hypothesis), so the
   result equals that of a sequential RANSAC loop, whatever the chunking. The search runs in a
   fixed number of rounds for the settings (64 hypotheses, then up to 4x more per round, up to
   ``max_iters``): at the start of a round one read of every problem's iteration bound plans it
   on the host (the problems that have not stopped, grouped by how many more hypotheses they
   need, in power-of-2 classes); inside a round the stop is emulated on the device (a problem
   ignores its hypotheses after its stop) and one read sizes the scored tensors after the
   pre-test of all its slices. At the end of every round but the last (fixed hypothesis
   counts), the best so far of the problems still searching is re-fitted once on its inliers
   (at 1.5x the threshold) and its inlier count lowers their bound (as LO-RANSAC: a minimal
   model's count underestimates the inlier ratio, which would about double the hypotheses
   drawn), then read again.
4. The winning minimal model is re-solved with gradients and refined with batched weighted DLT
   in float64 coordinates normalised once on the real rows (each DLT's normal matrix is one
   ``(P, 6, K) @ (P, K, 4)`` product of per-row terms, its eigenvector found by inverse
   iteration from the model being refined): inlier re-fitting for RANSAC and LMedS, the same
   at 3x and 1.5x the threshold then sigma-consensus++ iteratively reweighted least squares
   for MAGSAC++; a problem that a further step cannot change (its
   inlier set did not change, or its step was not kept) takes no more steps (the steps run,
   on no problems, once none is left: a fixed number of host reads).
   The returned ``H`` and ``weights`` are differentiable w.r.t. ``src``/``dst``.

Fits whose inputs need no gradient run in ``torch.inference_mode`` (less per-op overhead, the
same arithmetic) and return normal tensors. The search's error terms of a chunk are three batched
products on the row-feature windows each residual uses.

Host synchronisations (none per hypothesis, problem or row): one for checking the input and
one for planning the blocks; per block, one for the first round's pre-test and three per later
round (the plan, the plan after the re-fits, the pre-test; LMedS: one round), with a number
of rounds set by ``max_iters`` alone (four for 2000; none for the pre-test below 128 rows);
one before each refinement step that only the problems it can still change take (RANSAC and
LMedS: one, MAGSAC++: two),
whether or not any are left. So the count is the same for one problem or many, a thousand rows or twenty thousand;
it grows only with the number of size blocks of a ragged batch (each is fitted on its own).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import torch

from .check import (
    InvalidInputError,
    check_choice,
    check_positive,
    check_same_device,
    describe,
)
from .homography_refinement import DLTSystem, constant, refine
from .homography_search import (
    LO_CANDIDATES,
    lmeds_iterations,
    plan_blocks,
    search_block,
    select_candidate,
)
from .magsac import magsac_weight
from .sampling import resolve_seed

__all__ = ["HomographyFit", "fit_homographies", "METHODS"]


METHODS = ("ransac", "lmeds", "magsac++")


@dataclass
class HomographyFit:
    """Result of :func:`fit_homographies` for ``P`` problems of ``K`` rows.

    Attributes:
        H: ``(P, 3, 3)`` homographies mapping ``src`` to ``dst`` (identity where not successful).
        inliers: ``(P, K)`` bool, never True on padding.
        weights: ``(P, K)`` soft inlier scores in ``[0, 1]`` (0 on padding), differentiable.
        num_inliers: ``(P,)`` long.
        success: ``(P,)`` bool; False for fewer than 4 real rows or no non-degenerate sample.
        num_iterations: ``(P,)`` long, hypotheses drawn for each problem.
    """

    H: torch.Tensor
    inliers: torch.Tensor
    weights: torch.Tensor
    num_inliers: torch.Tensor
    success: torch.Tensor
    num_iterations: torch.Tensor


# ----------------------------------------------------------------------------- validation
def _validate(src, dst, mask, method, threshold, confidence, max_iters, chunk_budget):
    for name, value in (("src", src), ("dst", dst)):
        if not isinstance(value, torch.Tensor):
            raise InvalidInputError(f"{name} must be a torch.Tensor of shape (P, K, 2), got {describe(value)}")
        if value.ndim != 3 or value.shape[-1] != 2:
            raise InvalidInputError(f"{name} must have shape (P, K, 2), got {describe(value)}")
        if not value.is_floating_point():
            raise InvalidInputError(f"{name} must be a floating-point tensor, got {describe(value)}")
    if src.shape != dst.shape:
        raise InvalidInputError(f"src and dst must have the same shape, got {tuple(src.shape)} and {tuple(dst.shape)}")
    device = check_same_device(src=src, dst=dst, mask=mask if isinstance(mask, torch.Tensor) else None)
    all_real = mask is None
    if mask is None:
        mask = torch.ones(src.shape[:2], dtype=torch.bool, device=device)
    elif not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != tuple(src.shape[:2]):
        raise InvalidInputError(f"mask must be a bool tensor of shape {tuple(src.shape[:2])}, got {describe(mask)}")
    check_choice("method", method, METHODS)
    check_positive("threshold", threshold)
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not 0.0 < confidence < 1.0:
        raise InvalidInputError(f"confidence must be a number in (0, 1), got {confidence!r}")
    check_positive("max_iters", max_iters, integer=True)
    check_positive("chunk_budget", chunk_budget, integer=True)
    if all_real and src.numel():
        if not bool(torch.isfinite(src).all() & torch.isfinite(dst).all()):  # one host sync
            raise InvalidInputError("src and dst must be finite on real rows (mask True); found NaN or inf")
    elif src.numel():
        finite = torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1)
        if bool((mask & ~finite).any()):
            raise InvalidInputError("src and dst must be finite on real rows (mask True); found NaN or inf")
    return mask


# ----------------------------------------------------------------------------- public entry
def fit_homographies(
    src: torch.Tensor,
    dst: torch.Tensor,
    mask: Optional[torch.Tensor] = None,
    *,
    method: str = "ransac",
    threshold: float = 3.0,
    confidence: float = 0.999,
    max_iters: int = 2000,
    seed: Union[None, int, torch.Generator] = None,
    chunk_budget: int = 2**23,
    min_inlier_ratio: Union[float, torch.Tensor] = 0.0,
) -> HomographyFit:
    """Fit a robust homography ``dst ~ H @ src`` to each of ``P`` problems at once.

    Args:
        src, dst: ``(P, K, 2)`` float pixel coordinates (x, y); row ``k`` of problem ``p`` is one
            correspondence.
        mask: ``(P, K)`` bool, True = real row (``None``: all real). Problems may have different
            numbers of real rows; padding values are ignored.
        method: ``"ransac"``, ``"lmeds"`` or ``"magsac++"``.
        threshold: RANSAC: inlier threshold on the forward transfer error
            ``||dst - project(H, src)||`` in pixels (OpenCV's ``ransacReprojThreshold``).
            MAGSAC++: the maximum noise sigma (the loss is cut at ``3.64 * threshold``); inliers
            are the rows with error below ``threshold``. LMedS: unused; inliers follow OpenCV's
            rule ``err <= 2.5 * 1.4826 * (1 + 5 / (n - 4)) * sqrt(median squared error)``.
        confidence: probability of drawing at least one all-inlier sample (adaptive stopping;
            LMedS draws the number needed at 50 % outliers).
        max_iters: maximum hypotheses per problem.
        seed: int for reproducible results, a ``torch.Generator`` to draw one from, or None.
            The same inputs and seed give the same masks on the same device, whatever else is in
            the batch.
        chunk_budget: maximum elements of the ``(problems, hypotheses, rows)`` score tensor per
            step, which bounds peak memory (about ``20 * chunk_budget`` bytes in float32, plus at
            most about ``6 * chunk_budget`` bytes of samples kept between a round's two passes).
        min_inlier_ratio: a float or ``(P,)`` tensor in [0, 1]: the smallest inlier ratio a
            problem's search must be able to find (COLMAP's ``RANSACOptions.min_inlier_ratio``).
            The adaptive stop counts the best model's inliers as at least this share of the
            real rows, so a problem draws at most the hypotheses that find a model of this
            ratio with ``confidence``; a model with fewer inliers is still returned when found.
            0 (the default): no bound beyond ``max_iters``. LMedS ignores it.

    Returns:
        :class:`HomographyFit` on the input's device; fp16/bf16 input is computed in fp32.
    """
    mask = _validate(src, dst, mask, method, threshold, confidence, max_iters, chunk_budget)
    min_inlier_ratio = _check_ratio(min_inlier_ratio, src.shape[0], src.device)
    max_iters = min(max_iters, 2**62)  # int64 counters; more hypotheses than this are never drawn
    seed = resolve_seed(seed)
    if not torch.is_inference_mode_enabled() and not (torch.is_grad_enabled() and (src.requires_grad or dst.requires_grad)):
        # nothing to differentiate: inference mode (less per-op overhead; the same arithmetic),
        # the results cloned into normal tensors
        with torch.inference_mode():
            fit = _fit(src, dst, mask, method, threshold, confidence, max_iters, seed, chunk_budget, min_inlier_ratio)
        return HomographyFit(*(t.clone() for t in (fit.H, fit.inliers, fit.weights, fit.num_inliers, fit.success,
                                                   fit.num_iterations)))
    return _fit(src, dst, mask, method, threshold, confidence, max_iters, seed, chunk_budget, min_inlier_ratio)


def _check_ratio(ratio, P: int, device) -> torch.Tensor:
    """``min_inlier_ratio`` as a ``(P,)`` float64 tensor on ``device``; bad values name it."""
    if isinstance(ratio, torch.Tensor):
        if ratio.ndim > 1 or (ratio.ndim == 1 and ratio.shape[0] != P) or ratio.is_complex() or ratio.dtype == torch.bool:
            raise InvalidInputError(f"min_inlier_ratio must be a number or a real tensor of shape ({P},), got {describe(ratio)}")
        if ratio.device != device:
            raise InvalidInputError(f"min_inlier_ratio must be on {device} like src, got {ratio.device}")
        out = ratio.to(torch.float64).expand(P)
    elif isinstance(ratio, (int, float)) and not isinstance(ratio, bool):
        out = torch.full((P,), float(ratio), dtype=torch.float64, device=device)
    else:
        raise InvalidInputError(f"min_inlier_ratio must be a number in [0, 1] or a (P,) tensor, got {ratio!r}")
    if not isinstance(ratio, torch.Tensor) and not 0.0 <= float(ratio) <= 1.0:
        raise InvalidInputError(f"min_inlier_ratio must be in [0, 1], got {ratio!r}")
    return torch.nan_to_num(out, nan=0.0).clamp(0.0, 1.0)  # a tensor is clamped, NaN is 0 (no host sync to check it)


def _fit(src, dst, mask, method, threshold, confidence, max_iters, seed, chunk_budget, min_inlier_ratio,
         groups=None) -> HomographyFit:
    """:func:`fit_homographies` on validated arguments (``mask`` a tensor, ``seed`` an int);
    ``groups``: the blocks of :func:`plan_blocks` if known (a group of :func:`_fit_in_groups`
    is one block: not planned again, which would cost a host sync)."""
    dtype = src.dtype if src.dtype == torch.float64 else torch.float32
    P, K, _ = src.shape
    device = src.device
    src, dst = src.to(dtype), dst.to(dtype)
    n = mask.sum(-1)
    if P == 0 or K < 4:
        return _failed(P, K, dtype, device)
    groups = plan_blocks(n, chunk_budget) if groups is None else groups
    if not (len(groups) == 1 and len(groups[0][0]) == P and groups[0][1] == K):
        # problems of very different sizes (a filter batch pads every cluster to the largest) or
        # more rows than chunk_budget / 32: fit groups of similar size on compacted, trimmed rows,
        # so that the refinement's (P, K) float64 tensors are bounded by chunk_budget too
        kw = dict(method=method, threshold=threshold, confidence=confidence, max_iters=max_iters, seed=seed,
                  chunk_budget=chunk_budget)
        return _fit_in_groups(src, dst, mask, groups, dtype, kw, min_inlier_ratio)
    (ids, width, full), = groups  # all problems, all rows
    if not full:  # padding values are ignored
        src = torch.where(mask[..., None], src, torch.zeros((), dtype=dtype, device=device))
        dst = torch.where(mask[..., None], dst, torch.zeros((), dtype=dtype, device=device))

    # the refinement's system (float64, Hartley-normalised on the real rows) also gives the
    # search its coordinates: one normalisation, not a second one in the search's dtype
    system = DLTSystem(src, dst, mask, padded=not full)
    src_n, dst_n, scale_dst = system.s.detach().to(dtype), system.d.detach().to(dtype), system.sd.detach().to(dtype)
    thr2_n = (threshold * scale_dst) ** 2
    sigma_n = threshold * scale_dst
    lmeds_iters = lmeds_iterations(confidence, max_iters) if method == "lmeds" else 0

    # --- search (no autograd): compacted rows, problems in order of size
    L = LO_CANDIDATES
    search = dict(method=method, seed=seed, confidence=confidence, max_iters=max_iters, chunk_budget=chunk_budget,
                  lmeds_iters=lmeds_iters, all_real=full)
    count_floor = torch.ceil(min_inlier_ratio * n.double()).long()  # the stop's inlier count at least
    with torch.no_grad():
        if full:  # no padding: the rows and (sorted stably by size) the problems are in order
            cand_rows, drawn = search_block(src_n.detach(), dst_n.detach(), n, thr2=thr2_n, sigma=sigma_n, count_floor=count_floor,
                                             system=system, threshold=threshold, **search)
        else:
            rows = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[ids, :width]  # real rows first
            bs = src_n.detach()[ids[:, None], rows]
            bd = dst_n.detach()[ids[:, None], rows]
            idx, it = search_block(bs, bd, n[ids], thr2=thr2_n[ids], sigma=sigma_n[ids], count_floor=count_floor[ids], **search)
            picked = rows.gather(1, idx.clamp_min(0).reshape(len(ids), -1)).reshape(len(ids), L, 4)
            cand_rows = torch.full((P, L, 4), -1, dtype=torch.long, device=device)
            cand_rows[ids] = torch.where(idx >= 0, picked, torch.full_like(picked, -1))
            drawn = torch.zeros(P, dtype=torch.long, device=device)
            drawn[ids] = it
        # --- local optimisation of the best candidates; the best refined model wins
        winner = select_candidate(src, dst, mask, cand_rows, n, method, threshold, chunk_budget)
    best_rows = cand_rows.gather(1, winner[:, None, None].expand(-1, 1, 4))[:, 0]

    # --- the winning model, recomputed with gradients, refined and scored in float64 (normalised
    # once; errors in pixel units: a float32 H in pixel units loses about a pixel of transfer
    # error 1e6 px from the origin)
    f64 = torch.float64
    eye = torch.eye(3, dtype=f64, device=device).expand(P, 3, 3)
    Hn, found = system.minimal(best_rows, best_rows[:, 0] >= 0)
    Hn, thr2, _, err2 = refine(method, system, Hn, found, threshold, n)
    H = system.pixel(Hn)
    found = found & torch.isfinite(H).all(dim=(-1, -2))

    inliers = system.real((err2 < thr2[:, None]) if method == "magsac++" else (err2 <= thr2[:, None])) & found[:, None]
    if method == "magsac++":
        weights = magsac_weight(err2, constant(threshold, P, f64, device)[:, None])
    else:
        weights = (1.0 - err2 / thr2[:, None].clamp_min(1e-12)).clamp(0.0, 1.0)
    num_inliers = inliers.sum(-1)
    success = found & (num_inliers >= 4)  # implies found
    H = torch.where(success[:, None, None], H, eye).to(dtype)
    inliers = inliers & success[:, None]
    weights = torch.where(system.real(success[:, None].expand_as(weights)), weights, 0.0).to(dtype)
    return HomographyFit(H, inliers, weights, torch.where(success, num_inliers, 0), success, drawn)


def _fit_in_groups(src, dst, mask, groups, dtype, kw, min_inlier_ratio) -> HomographyFit:
    """:func:`fit_homographies` on each group ``(ids, width)`` of problems, on their real rows
    (compacted in order, trimmed to ``width``), scattered back; problems in no group (fewer than
    4 rows) fail. Equal to one call's result: a problem's draws depend only on its own rows."""
    P, K, _ = src.shape
    device = src.device
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)  # real rows first, in order
    H = torch.eye(3, dtype=dtype, device=device).repeat(P, 1, 1)
    inliers = torch.zeros(P, K, dtype=torch.bool, device=device)
    weights = torch.zeros(P, K, dtype=dtype, device=device)
    success = torch.zeros(P, dtype=torch.bool, device=device)
    drawn = torch.zeros(P, dtype=torch.long, device=device)
    for ids, width, full in groups:
        rows = order[ids, :width]
        at = (ids[:, None].expand_as(rows), rows)
        one_block = [(torch.arange(len(ids), device=device), width, full)]
        part = _fit(src[at], dst[at], mask[at], **kw, min_inlier_ratio=min_inlier_ratio[ids], groups=one_block)
        H = H.index_put((ids,), part.H)
        weights = weights.index_put(at, part.weights)
        inliers[at] = part.inliers
        success[ids] = part.success
        drawn[ids] = part.num_iterations
    return HomographyFit(H, inliers, weights, inliers.sum(-1), success, drawn)


def _failed(P: int, K: int, dtype: torch.dtype, device: torch.device) -> HomographyFit:
    """The result of problems that cannot be fitted (fewer than 4 rows)."""
    zeros = torch.zeros(P, K, dtype=dtype, device=device)
    none = torch.zeros(P, dtype=torch.long, device=device)
    return HomographyFit(
        torch.eye(3, dtype=dtype, device=device).expand(P, 3, 3).clone(),
        zeros.bool(),
        zeros,
        none,
        none.bool(),
        none.clone(),
    )
