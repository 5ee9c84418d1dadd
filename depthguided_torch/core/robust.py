"""Batched, masked robust homography estimation: RANSAC, LMedS and MAGSAC++.

One call fits many independent correspondence problems at once, on CPU or GPU::

    fit = fit_homographies(src, dst, mask, method="magsac++", threshold=3.0, seed=0)

How it works
------------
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

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple, Union

import torch

from .check import InvalidInputError, check_choice, check_positive, check_same_device, describe
from .geometry import (
    _denormalize,
    _hartley,
    _similarity,
    homography_from_4,
    row_sum,
    solve_minimal_planar,
)

__all__ = ["HomographyFit", "fit_homographies", "METHODS", "magsac_weight", "magsac_loss"]

METHODS = ("ransac", "lmeds", "magsac++")

#: MAGSAC++ constants as in OpenCV's USAC for homographies: 4 degrees of freedom of the residual
#: and the 0.99 chi quantile ``k = 3.64`` (the loss is cut at ``k * sigma_max``).
MAGSAC_SIGMA_QUANTILE = 3.64
_SQRT_PI_2 = math.sqrt(math.pi) / 2.0
_REFINE_ITERS = 2
_IRLS_ITERS = 3
#: MAGSAC++ re-fits at the threshold before sigma-consensus (none: its IRLS at sigma = threshold
#: does their work; the same quality on the benchmarks and the dump check)
_MAGSAC_REFINE_ITERS = 0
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
_LO_CANDIDATES = 1
#: local optimisation: re-fit on the inliers at these multiples of the threshold, then at 1x
_LO_SCHEDULE = (3.0, 1.5)
#: the checkpoints' re-fits (:func:`_lo_checkpoint`), at these multiples of the threshold (2x
#: inflates some counts of the filter's multi-structure clusters: 0.5 points of precision lost
#: on Motorcycle)
_LO_CHECK_SCHEDULE = (1.5,)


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


# ----------------------------------------------------------------------------- random numbers
_M32 = 0xFFFFFFFF


def _mul32(x: torch.Tensor, c: int) -> torch.Tensor:
    """``(x * c) mod 2**32`` for ``x`` and ``c`` in ``[0, 2**32)``.

    The int64 product wraps modulo ``2**64`` (two's complement, on CPU and CUDA alike), which
    leaves its low 32 bits exact: one multiply instead of a split product (per-op overhead
    dominates the sampler of a single problem)."""
    return (x * c) & _M32


def _hash32(x: torch.Tensor, in_range: bool = False) -> torch.Tensor:
    """A 32-bit integer mixer (lowbias32), element-wise on int64 tensors (``in_range``: ``x``
    is already in ``[0, 2**32)``, as XORs of hashes and 32-bit constants are)."""
    if not in_range:
        x = x & _M32
    x = x ^ (x >> 16)
    x = _mul32(x, 0x7FEB352D)
    x = x ^ (x >> 15)
    x = _mul32(x, 0x846CA68B)
    return x ^ (x >> 16)


def _hash32_int(x: int) -> int:
    """:func:`_hash32` of a Python integer (for per-call constants: no tensor ops)."""
    x &= _M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & _M32
    return x ^ (x >> 16)


def _sample_indices(seed: int, n: torch.Tensor, first: int, count: int, m: int = 4, salt: int = 0x85EBCA6B) -> torch.Tensor:
    """``m`` distinct indices in ``[0, n)`` for hypotheses ``first .. first + count - 1``.

    Counter-based: the draws depend only on ``(seed, salt, n, hypothesis index)``, so a problem's
    samples do not depend on the rest of the batch or on chunking.

    Args:
        n: ``(Pa,)`` long, number of real rows (>= m) of each active problem.

    Returns:
        ``(Pa, count, m)`` long.
    """
    device = n.device
    base = _hash32(_hash32_int((seed & _M32) ^ salt) ^ (n & _M32), in_range=True)  # (Pa,)
    hg, salts, ks = _sampler_constants(first, count, m, device)
    stream = _hash32(base[:, None] ^ hg[None, :], in_range=True)  # (Pa, C)
    draws = _hash32(stream[..., None] ^ salts, in_range=True)  # (Pa, C, m)
    r = ((draws * (n[:, None, None] - ks)) >> 32).unbind(-1)  # pick k uniform in [0, n - k)
    if m > 4:
        return _skip_taken(r)
    picks: List[torch.Tensor] = [r[0]]
    taken = [r[0]]  # the picks so far, sorted (element-wise min/max insertion)
    for k in range(1, m):
        # skip the k rows taken already: the pick is the r_k-th of the n - k rows left
        rk = r[k]
        for t in taken:
            rk = rk + (rk >= t)
        picks.append(rk)
        if k + 1 < m:
            ins, x = [], rk
            for t in taken:
                ins.append(torch.minimum(t, x))
                x = torch.maximum(t, x)
            taken = ins + [x]
    return torch.stack(picks, dim=-1)


def _skip_taken(r) -> torch.Tensor:
    """The picks of :func:`_sample_indices` in a few ops per draw (for larger ``m``): pick ``k`` is
    the ``r_k``-th (0-based) of the rows not taken yet, which is ``r_k`` plus the number of taken
    rows ``t_j`` (sorted ascending, ``j`` from 0) with ``t_j - j <= r_k`` (``t_j - j`` free rows
    lie below ``t_j``, a non-decreasing count). The same integers as the skip loop."""
    picks: List[torch.Tensor] = [r[0]]
    taken = r[0][..., None]  # sorted
    for k in range(1, len(r)):
        free_below = taken - torch.arange(k, device=taken.device)
        pick = r[k] + (free_below <= r[k][..., None]).sum(-1)
        picks.append(pick)
        if k + 1 < len(r):
            taken = torch.sort(torch.cat([taken, pick[..., None]], -1), dim=-1).values
    return torch.stack(picks, dim=-1)


_SAMPLER_CONSTANTS = {}


def _sampler_constants(first: int, count: int, m: int, device):
    """Hashed hypothesis indices ``(count,)``, the salts ``(m,)`` and ``0 .. m - 1`` (cached)."""
    key = (first, count, m, device)
    got = _SAMPLER_CONSTANTS.get(key)
    if got is None:
        with torch.inference_mode(False):
            g = torch.arange(first, first + count, device=device, dtype=torch.long)
            ks = torch.arange(m, device=device)
            got = (_hash32(g), (ks + 1) * 0x27D4EB2F & _M32, ks)
        if len(_SAMPLER_CONSTANTS) > 256:
            _SAMPLER_CONSTANTS.clear()
        _SAMPLER_CONSTANTS[key] = got
    return got


def _resolve_seed(seed: Union[None, int, torch.Generator]) -> int:
    if seed is None:
        return int(torch.randint(0, 2**31 - 1, (1,)).item())
    if isinstance(seed, torch.Generator):
        return int(torch.randint(0, 2**31 - 1, (1,), generator=seed).item())
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise InvalidInputError(f"seed must be None, an int or a torch.Generator, got {describe(seed)}")
    return seed


# ----------------------------------------------------------------------------- MAGSAC++ terms
def _upper_gamma_1_5(x: torch.Tensor) -> torch.Tensor:
    """Upper incomplete gamma ``Gamma(3/2, x)`` (closed form)."""
    s = x.sqrt()
    return s * torch.exp(-x) + _SQRT_PI_2 * torch.erfc(s)


def _lower_gamma_2_5(x: torch.Tensor) -> torch.Tensor:
    """Lower incomplete gamma ``gamma(5/2, x)`` (closed form)."""
    s = x.sqrt()
    lower_1_5 = _SQRT_PI_2 * torch.erf(s) - s * torch.exp(-x)
    return 1.5 * lower_1_5 - x * s * torch.exp(-x)


_K2_HALF = MAGSAC_SIGMA_QUANTILE**2 / 2.0
_UPPER_K = float(_upper_gamma_1_5(torch.tensor(_K2_HALF, dtype=torch.float64)))
_LOWER_K = float(_lower_gamma_2_5(torch.tensor(_K2_HALF, dtype=torch.float64)))
_WEIGHT_MAX = _SQRT_PI_2 - _UPPER_K


def magsac_loss(err2: torch.Tensor, sigma_max: torch.Tensor) -> torch.Tensor:
    """MAGSAC++ marginalised loss of squared residuals (Barath et al. 2020, 4 DoF), divided by
    ``2 ** 2.5 / sigma_max``. ``sigma_max`` broadcasts against ``err2``."""
    s2 = sigma_max * sigma_max
    x = (err2 / (2.0 * s2)).clamp_min(1e-12)
    # outliers take the constant: clamping keeps exp/erfc off their slow paths (huge arguments)
    x = torch.where(x < _K2_HALF, x, torch.full_like(x, _K2_HALF))
    # _lower_gamma_2_5(x) and _upper_gamma_1_5(x) written out: one sqrt and one exp for both
    r = x.sqrt()
    ex = torch.exp(-x)
    re = r * ex
    lower = 1.5 * (_SQRT_PI_2 * torch.erf(r) - re) - x * r * ex
    upper = re + _SQRT_PI_2 * torch.erfc(r)
    inlier = s2 / 2.0 * lower + err2 / 4.0 * (upper - _UPPER_K)
    outlier = s2 / 2.0 * _LOWER_K + torch.zeros_like(err2)
    return torch.where(x < _K2_HALF, inlier, outlier)


def magsac_weight(err2: torch.Tensor, sigma_max: torch.Tensor) -> torch.Tensor:
    """Sigma-consensus++ weight in ``[0, 1]`` of squared residuals (0 beyond ``k * sigma_max``)."""
    x = (err2 / (2.0 * sigma_max * sigma_max)).clamp_min(1e-12)
    x = torch.where(x < _K2_HALF, x, torch.full_like(x, _K2_HALF))  # 0 beyond (and no slow paths)
    w = (_upper_gamma_1_5(x) - _UPPER_K) / _WEIGHT_MAX
    return torch.where(x < _K2_HALF, w.clamp(0.0, 1.0), torch.zeros_like(w))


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


# ----------------------------------------------------------------------------- the search
def _iteration_bound(count: torch.Tensor, n: torch.Tensor, confidence: float, max_iters: int, sample_size: int = 4) -> torch.Tensor:
    """Hypotheses needed so that an all-inlier sample of ``sample_size`` rows (4 for a
    homography, 8 for the 8-point fundamental matrix) was drawn with ``confidence``."""
    w = (count.double() / n.double().clamp_min(1)).clamp(0.0, 1.0)
    p_good = w**sample_size
    log_fail = math.log1p(-confidence)
    denom = torch.log1p(-p_good.clamp(max=1.0 - 1e-16))
    bound = torch.where(p_good > 1e-16, torch.ceil(log_fail / denom), float(max_iters))
    return bound.clamp(1, max_iters).long()


def _plan_blocks(n: torch.Tensor, chunk_budget: int) -> List[Tuple[torch.Tensor, int, bool]]:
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


_LOSS_TABLE_SIZE = 4096


#: the look-up table's losses are integers in units of ``2**-_LOSS_FIXED_BITS`` sigma_max^2
_LOSS_FIXED_BITS = 20
#: bound of the table's entries (the loss grows up to the outlier loss)
_LOSS_FIXED_MAX = int(round(0.5 * _LOWER_K * 2.0**_LOSS_FIXED_BITS)) + 1


def _magsac_loss_table(device) -> torch.Tensor:
    """MAGSAC++ loss per unit ``sigma_max^2`` at ``x = err^2 / (2 sigma_max^2)`` on a grid of
    ``[0, k^2 / 2]``, plus the outlier loss as the last entry (scoring by look-up, as OpenCV).

    In fixed point (int32): an integer sum is exact in any order, so it can use the vectorised
    ``sum`` (a float sum would need a running sum, ten times slower, to be independent of
    padding) and it is the same on every device. Built once per device (one transfer, not one
    per fit)."""
    got = _LOSS_TABLES.get(device)
    if got is None:
        with torch.inference_mode(False):
            x = torch.linspace(0.0, _K2_HALF, _LOSS_TABLE_SIZE, dtype=torch.float64)
            table = magsac_loss(2.0 * x, torch.tensor(1.0, dtype=torch.float64))
            table = torch.cat([table, torch.tensor([0.5 * _LOWER_K], dtype=torch.float64)])
            table = torch.round(table * 2.0**_LOSS_FIXED_BITS).to(torch.int32)
            got = _LOSS_TABLES[device] = torch.empty_like(table, device=device).copy_(table)
    return got


_LOSS_TABLES = {}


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
    ``num / den`` is the loss table's position (:func:`_magsac_table_loss`; inliers: rows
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
        pos = num.div_(den.clamp_min_(1e-24)).nan_to_num_(nan=float(_LOSS_TABLE_SIZE)).clamp_(max=_LOSS_TABLE_SIZE)
        inl = torch.le(pos, _SIGMA_POSITION)
    if rows is not None:
        inl.logical_and_(rows)
    count = inl.sum(-1, dtype=torch.int32).long()
    if method == "ransac":
        return count.to(num.dtype), count
    return -_magsac_table_loss(pos, rows, table), count


#: table position of an error of sigma (``x = 1 / 2``)
_SIGMA_POSITION = 0.5 * (_LOSS_TABLE_SIZE - 1) / _K2_HALF


def _magsac_den_scale(sigma: torch.Tensor) -> torch.Tensor:
    """Per-problem scale of the transfer error's ``w`` such that ``num / den`` is the loss
    table's position ``err^2 / (2 sigma^2) * (size - 1) / (k^2 / 2)`` (one multiply fewer per
    scored element than scaling ``num``)."""
    return sigma * math.sqrt(2.0 * _K2_HALF / (_LOSS_TABLE_SIZE - 1))


def _magsac_table_loss(pos, rows, table):
    """Summed MAGSAC++ loss ``(Pa, C)`` (float64, in table units) at table positions ``pos``
    (in ``[0, size]``) by look-up."""
    index = pos.to(torch.int32)  # truncation, as .long() (which is ten times slower)
    loss = torch.index_select(table, 0, index.view(-1)).view_as(index)
    if rows is not None:
        loss.masked_fill_(~rows, 0)
    # int32 sums are vectorised (int64 ones are not: 15x slower); both are exact
    fits_int32 = loss.shape[-1] * _LOSS_FIXED_MAX < 2**31
    return loss.sum(-1, dtype=torch.int32 if fits_int32 else torch.int64).to(torch.float64)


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
        self.score_dtype = torch.float64 if method == "magsac++" else src.dtype  # see _magsac_table_loss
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
        self.den_scale = self.thr if method == "ransac" else _magsac_den_scale(sigma) if method == "magsac++" else None
        self.src, self.dst, self.thr2, self.all_real = src, dst, thr2, all_real  # for _lo_checkpoint
        # the fit's refinement system where its problems and rows are the block's (no padding):
        # the checkpoints re-fit on it instead of building their own (pixel errors)
        self.system, self.threshold = system, threshold
        self.table = _magsac_loss_table(device) if method == "magsac++" else None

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
        Pb, device, L = block.Pb, block.n.device, _LO_CANDIDATES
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


def _search_block(src, dst, n, **settings):
    """Best minimal sample of every problem in a block (normalised, compacted coordinates;
    ``all_real``: every problem has ``Kb`` rows, no padding).

    Returns the sample indices of the ``_LO_CANDIDATES`` best hypotheses ``(Pb, L, 4)`` (best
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
    top_score = state.best_score[:, None] if _LO_CANDIDATES == 1 else state.top_score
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
        thr2 = _const(block.threshold, ids.numel(), torch.float64, n.device).square()[:, None]  # inf on overflow
    else:
        mask = torch.arange(block.Kb, device=n.device)[None, :] < n[:, None]
        system = _System(block.src[ids], block.dst[ids], mask, padded=not block.all_real, normalise=False)
        thr2 = block.thr2[ids, None]
    rows4 = state.top_idx[ids, 0]
    Hn, found = system.minimal(rows4, torch.isfinite(state.best_score[ids]) & (rows4[:, 0] >= 0))
    err2, best = system.err2(Hn), state.best_count[ids]
    for factor in _LO_CHECK_SCHEDULE:
        Hn, ok = system.dlt(system.real(err2 <= (factor * factor) * thr2), Hn)
        err2 = system.err2(Hn)
        count = system.real(err2 <= thr2).sum(-1)
        best = torch.maximum(best, torch.where(ok & found, count, 0))
    need = _iteration_bound(torch.maximum(best, block.count_floor[ids]), n, block.confidence, block.max_iters)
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
    idx = _sample_indices(block.seed, block.pick(block.n, ids), first, count)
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
        need = _iteration_bound(torch.maximum(run_count, pick(block.count_floor)[:, None]), pick(block.n)[:, None],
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
    if _LO_CANDIDATES == 1:  # the best so far, just found: no merge needed (top_score is best_score)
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
    seed = _resolve_seed(seed)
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
    ``groups``: the blocks of :func:`_plan_blocks` if known (a group of :func:`_fit_in_groups`
    is one block: not planned again, which would cost a host sync)."""
    dtype = src.dtype if src.dtype == torch.float64 else torch.float32
    P, K, _ = src.shape
    device = src.device
    src, dst = src.to(dtype), dst.to(dtype)
    n = mask.sum(-1)
    if P == 0 or K < 4:
        return _failed(P, K, dtype, device)
    groups = _plan_blocks(n, chunk_budget) if groups is None else groups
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
    system = _System(src, dst, mask, padded=not full)
    src_n, dst_n, scale_dst = system.s.detach().to(dtype), system.d.detach().to(dtype), system.sd.detach().to(dtype)
    thr2_n = (threshold * scale_dst) ** 2
    sigma_n = threshold * scale_dst
    lmeds_iters = _lmeds_iterations(confidence, max_iters) if method == "lmeds" else 0

    # --- search (no autograd): compacted rows, problems in order of size
    L = _LO_CANDIDATES
    search = dict(method=method, seed=seed, confidence=confidence, max_iters=max_iters, chunk_budget=chunk_budget,
                  lmeds_iters=lmeds_iters, all_real=full)
    count_floor = torch.ceil(min_inlier_ratio * n.double()).long()  # the stop's inlier count at least
    with torch.no_grad():
        if full:  # no padding: the rows and (sorted stably by size) the problems are in order
            cand_rows, drawn = _search_block(src_n.detach(), dst_n.detach(), n, thr2=thr2_n, sigma=sigma_n, count_floor=count_floor,
                                             system=system, threshold=threshold, **search)
        else:
            rows = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[ids, :width]  # real rows first
            bs = src_n.detach()[ids[:, None], rows]
            bd = dst_n.detach()[ids[:, None], rows]
            idx, it = _search_block(bs, bd, n[ids], thr2=thr2_n[ids], sigma=sigma_n[ids], count_floor=count_floor[ids], **search)
            picked = rows.gather(1, idx.clamp_min(0).reshape(len(ids), -1)).reshape(len(ids), L, 4)
            cand_rows = torch.full((P, L, 4), -1, dtype=torch.long, device=device)
            cand_rows[ids] = torch.where(idx >= 0, picked, torch.full_like(picked, -1))
            drawn = torch.zeros(P, dtype=torch.long, device=device)
            drawn[ids] = it
        # --- local optimisation of the best candidates; the best refined model wins
        winner = _select_candidate(src, dst, mask, cand_rows, n, method, threshold, chunk_budget)
    best_rows = cand_rows.gather(1, winner[:, None, None].expand(-1, 1, 4))[:, 0]

    # --- the winning model, recomputed with gradients, refined and scored in float64 (normalised
    # once; errors in pixel units: a float32 H in pixel units loses about a pixel of transfer
    # error 1e6 px from the origin)
    f64 = torch.float64
    eye = torch.eye(3, dtype=f64, device=device).expand(P, 3, 3)
    Hn, found = system.minimal(best_rows, best_rows[:, 0] >= 0)
    Hn, thr2, _, err2 = _refine(method, system, Hn, found, threshold, n)
    H = system.pixel(Hn)
    found = found & torch.isfinite(H).all(dim=(-1, -2))

    inliers = system.real((err2 < thr2[:, None]) if method == "magsac++" else (err2 <= thr2[:, None])) & found[:, None]
    if method == "magsac++":
        weights = magsac_weight(err2, _const(threshold, P, f64, device)[:, None])
    else:
        weights = (1.0 - err2 / thr2[:, None].clamp_min(1e-12)).clamp(0.0, 1.0)
    num_inliers = inliers.sum(-1)
    success = found & (num_inliers >= 4)  # implies found
    H = torch.where(success[:, None, None], H, eye).to(dtype)
    inliers = inliers & success[:, None]
    weights = torch.where(system.real(success[:, None].expand_as(weights)), weights, 0.0).to(dtype)
    return HomographyFit(H, inliers, weights, torch.where(success, num_inliers, 0), success, drawn)


def _lmeds_iterations(confidence: float, max_iters: int) -> int:
    """Hypotheses LMedS draws: those needed at 50 % outliers."""
    return int(min(max_iters, _iteration_bound(torch.tensor([1]), torch.tensor([2]), confidence, 10**9)))


def _const(value: float, n: int, dtype: torch.dtype, device) -> torch.Tensor:
    """``(n,)`` tensor of ``value``: inf where it overflows ``dtype`` (``torch.full`` raises there)."""
    if dtype == torch.float64:  # no overflow: one op
        return torch.full((n,), float(value), dtype=dtype, device=device)
    return torch.tensor(float(value), dtype=torch.float64, device=device).to(dtype).expand(n).clone()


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


class _System:
    """The refinement's view of ``P`` problems in float64, Hartley-normalised once on the real
    rows: weighted DLTs are one product of per-row normal-matrix terms computed here, and
    residuals are evaluated in normalised coordinates (returned in pixel units). Differentiable
    w.r.t. ``src`` and ``dst``."""

    def __init__(self, src, dst, mask, padded=True, normalise=True):
        f64 = torch.float64
        P = src.shape[0]
        self.mask = mask
        self.padded = padded  # False: every row is real (``mask`` all True)
        self.real_weight = mask.to(torch.float64) if padded else None  # (a product is faster than a where)
        if normalise:
            # src and dst normalised as one batch (half the ops of two calls, the same arithmetic)
            weights = mask.to(f64) if padded else None
            both, centre, scale = _hartley(torch.cat([src, dst]).to(f64), torch.cat([weights, weights]) if padded else None)
            self.s, self.d = both[:P], both[P:]
            self.cd, self.sd = centre[P:], scale[P:]
            self.Ts = _similarity(centre[:P], scale[:P])
            self.inv_sd = (1.0 / self.sd)[:, None]
        else:  # coordinates normalised already (the search's): errors in their units, no pixel()
            self.s, self.d = src.to(f64), dst.to(f64)
            self.cd = self.sd = self.Ts = None
            self.inv_sd = torch.ones((P, 1), dtype=f64, device=src.device)
        x, y = self.s.unbind(-1)
        u, v = self.d.unbind(-1)
        xy = x * y
        one = torch.ones_like(x)
        self.hom, self.dst_planar = torch.stack([x, y, one], dim=1), torch.stack([u, v], dim=1)  # for err2
        # the distinct entries of q q^T, q = (x, y, 1) (a third less traffic than all nine; the
        # same sums: each is one row of the product)
        self.qq = torch.stack([x * x, xy, y * y, x, y, one], dim=1)  # (P, 6, K)
        # normal matrix blocks: weighted sums of q q^T with the weights w, w u, w v, w (u^2 + v^2)
        self.mult = torch.stack([one, u, v, u * u + v * v], dim=-1)  # (P, K, 4)

    def subset(self, ids, points=False):
        """The view of problems ``ids`` only, for refinement steps that only some need: what
        :meth:`dlt`, :meth:`err2` and :meth:`real` use (fewer copies), with ``points`` also
        the coordinates of :meth:`minimal`."""
        sub = object.__new__(_System)
        for name in ("mask", "real_weight", "inv_sd", "qq", "mult", "hom", "dst_planar") + (("s", "d") if points else ()):
            value = getattr(self, name)
            setattr(sub, name, None if value is None else value[ids])
        sub.padded = self.padded
        return sub

    def real(self, rows):
        """``rows & mask`` (bool ``(P, K)``), skipped without padding."""
        return rows & self.mask if self.padded else rows

    def dlt(self, w, start):
        """Weighted DLT ``(P, K)`` weights -> normalised ``Hn (P, 3, 3)`` and ``ok (P,)``: the
        unit eigenvector of the normal matrix's smallest eigenvalue, by inverse iteration from
        the normalised model ``start (P, 3, 3)`` (the model being refined: close to it)."""
        P = w.shape[0]
        # (P, 6, K) @ (P, K, 4): the 24 block sums (a sixth of the memory traffic of one
        # product with precomputed (P, 24, K) terms)
        S = (self.qq @ (self.mult * w.to(self.qq.dtype)[..., None])).reshape(P, 24)
        M = (S @ _m_map(S)).view(P, 9, 9)  # M + shift I (:func:`_smallest_eigenvector`)
        # coordinates whose squares overflow float64 give 0 * inf = nan
        finite = torch.isfinite(M).all(dim=(-1, -2))
        M = torch.where(finite[:, None, None], M, _eye9(M))
        Hn = _smallest_eigenvector(M, start.reshape(P, 9)).reshape(P, 3, 3)
        ok = ((w if w.dtype == torch.bool else w > 0).sum(-1) >= 4) & finite & torch.isfinite(Hn).all(dim=(-1, -2))
        return Hn, ok

    def err2(self, Hn):
        """Squared transfer errors ``(P, K)`` in pixels of normalised models."""
        # project() on planar homogeneous coordinates (one (P, 3, 3) @ (P, 3, K) product with
        # contiguous rows, instead of a (P, K, 2) @ (P, 2, 3) product and an add) with a
        # sign-keeping guard |w| >= 1e-12 (a torch.where on a bool mask costs more than the
        # rest on CPU)
        uvw = Hn @ self.hom
        w = uvw[:, 2:]
        w = torch.copysign(w.abs().clamp_min(1e-12), w)
        diff = (uvw[:, :2] / w - self.dst_planar) * self.inv_sd[:, :, None]
        return torch.addcmul(diff[:, 0].square(), diff[:, 1], diff[:, 1])

    def minimal(self, rows4, found):
        """Normalised models of 4-row samples ``(P, 4)`` and which are usable."""
        P = rows4.shape[0]
        g = rows4.clamp_min(0)[..., None].expand(-1, -1, 2)
        Hn = homography_from_4(self.s.gather(1, g), self.d.gather(1, g))
        ok = found & torch.isfinite(Hn).all(dim=(-1, -2))
        eye = torch.eye(3, dtype=Hn.dtype, device=Hn.device).expand(P, 3, 3)
        return torch.where(ok[:, None, None], Hn, eye), ok

    def pixel(self, Hn):
        """``Td^-1 @ Hn @ Ts`` in pixel units (``H[2, 2] = 1`` where possible)."""
        return _denormalize(Hn, self.Ts, self.cd, self.sd)


#: inverse iterations of :func:`_smallest_eigenvector`
_INVERSE_ITERS = 3
#: its shift, relative to the trace: keeps the factorisation of a singular (exact-data) normal
#: matrix definite, while a step still shrinks the other directions by ``lambda_2 / shift``
_INVERSE_SHIFT = 1e-10


def _smallest_eigenvector(M: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    """Unit eigenvector ``(P, 9)`` of the smallest eigenvalue of symmetric positive
    semi-definite ``M (P, 9, 9)``, given shifted (``M + shift I``, :func:`_with_shift`; the
    DLT's map folds the shift in: no ops), by ``_INVERSE_ITERS`` steps of inverse iteration from
    ``start (P, 9)`` on one Cholesky factor of it: each step shrinks the error by
    ``lambda_1 / lambda_2``, tiny for a DLT normal matrix near its model (the noise over the
    coordinates' extent), so a few steps from the model being refined converge. A tenth of
    the time of ``torch.linalg.eigh``, which computes all nine; differentiable. Non-finite
    where the factorisation fails."""
    L, _ = torch.linalg.cholesky_ex(M)
    x = start[..., None]
    for _ in range(_INVERSE_ITERS):  # normalised once (each step scales by at most 1 / shift)
        x = torch.cholesky_solve(x, L)
    return (x / torch.linalg.vector_norm(x, dim=1, keepdim=True))[..., 0]


def _with_shift(M: torch.Tensor) -> torch.Tensor:
    """``M + shift I`` with ``shift = _INVERSE_SHIFT * trace(M)``, what :func:`_smallest_eigenvector` takes."""
    shift = _INVERSE_SHIFT * M.diagonal(dim1=-2, dim2=-1).sum(-1)
    return M + shift[:, None, None] * _eye9(M)


#: index of the entry ``(r, c)`` of ``q q^T`` among its distinct entries ``x^2, xy, y^2, x, y, 1``
_QQ_ENTRY = ((0, 1, 3), (1, 2, 4), (3, 4, 5))


def _m_map_cpu() -> torch.Tensor:
    """``(24, 81)`` map from the block sums ``S[4 i + b]`` (distinct entry ``i`` of ``q q^T``,
    :data:`_QQ_ENTRY`, block ``b`` of the weights ``w, w u, w v, w (u^2 + v^2)``) to the 9x9 DLT
    normal matrix ``M = [[S0, 0, -S1], [0, S0, -S2], [-S1, -S2, S3]]`` plus the shift of
    :func:`_smallest_eigenvector` (``_INVERSE_SHIFT * trace(M)`` on the diagonal, linear in
    ``S`` too): one product instead of a gather, a sign multiply and the shift's five ops; off
    the diagonal every entry of ``M`` is one term of it times +-1 (exact)."""
    m = torch.zeros(24, 9, 9, dtype=torch.float64)
    blocks = {(0, 0): (0, 1), (1, 1): (0, 1), (0, 2): (1, -1), (2, 0): (1, -1), (1, 2): (2, -1), (2, 1): (2, -1), (2, 2): (3, 1)}
    for (bi, bj), (b, sign) in blocks.items():
        for r in range(3):
            for c in range(3):
                m[4 * _QQ_ENTRY[r][c] + b, 3 * bi + r, 3 * bj + c] = sign
    trace = m.diagonal(dim1=-2, dim2=-1).sum(-1)  # (24,) each sum's coefficient in trace(M)
    return (m + _INVERSE_SHIFT * trace[:, None, None] * torch.eye(9, dtype=torch.float64)).reshape(24, 81)


_M_MAP = _m_map_cpu()
_M_MAP_CACHE = {}


_EYE9 = {}


def _eye9(M):
    key = (M.device, M.dtype)
    if key not in _EYE9:
        with torch.inference_mode(False):
            _EYE9[key] = torch.eye(9, dtype=M.dtype, device=M.device)
    return _EYE9[key]


def _m_map(S):
    key = (S.device, S.dtype)
    if key not in _M_MAP_CACHE:
        with torch.inference_mode(False):  # a normal tensor: also used by differentiable fits
            _M_MAP_CACHE[key] = torch.empty_like(_M_MAP, device=S.device, dtype=S.dtype).copy_(_M_MAP)
    return _M_MAP_CACHE[key]


def _refine(method, system, Hn, found, threshold, n, need_quality=False):
    """Refine normalised models; returns ``Hn``, the squared inlier threshold ``(P,)`` in pixels,
    a quality if ``need_quality`` (higher is better: the inlier count (RANSAC), minus the median
    squared error (LMedS), minus the MAGSAC++ loss; else None) and the squared errors ``(P, K)``
    in pixels of the refined model."""
    P = Hn.shape[0]
    mask = system.mask
    err2 = system.err2(Hn)
    f64 = err2.dtype
    if method == "magsac++":
        t2 = _const(threshold, P, f64, err2.device).square()
        Hn, err2 = _refit_inliers(system, Hn, err2, found, t2, schedule=_LO_SCHEDULE, repeats=_MAGSAC_REFINE_ITERS)
        Hn, thr2, loss, err2 = _sigma_consensus(system, Hn, err2, found, threshold)
        return Hn, thr2, (-loss if need_quality else None), err2
    if method == "lmeds":
        thr2 = _lmeds_threshold_sq(err2.detach(), mask, n)
    else:
        thr2 = _const(threshold, P, f64, err2.device).square()
    Hn, err2 = _refit_inliers(system, Hn, err2, found, thr2, schedule=_LO_SCHEDULE)
    if not need_quality:
        return Hn, thr2, None, err2
    e = err2.detach()
    if method == "lmeds":
        e = torch.sort(torch.where(mask, e, torch.full_like(e, float("inf"))), dim=-1).values
        quality = -e.gather(1, (n // 2).clamp_max(e.shape[1] - 1)[:, None])[:, 0]
    else:
        quality = ((e <= thr2[:, None]) & mask).sum(-1).to(f64)
    return Hn, thr2, torch.where(found, quality, torch.full_like(quality, -float("inf"))), err2


def _select_candidate(src, dst, mask, cand_rows, n, method, threshold, chunk_budget):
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
        system = _System(rep(src), rep(dst), rep(mask))
        Hn, found = system.minimal(rows4, rows4[:, 0] >= 0)
        _, _, q, _ = _refine(method, system, Hn, found, threshold, rep(n), need_quality=True)
        quality[sl] = q.reshape(p, L)
    return quality.argmax(1)


def _lmeds_threshold_sq(err2, mask, n):
    """OpenCV's LMedS inlier rule: ``sigma = 2.5 * 1.4826 * (1 + 5 / (n - 4)) * sqrt(median)``."""
    e = torch.sort(torch.where(mask, err2, torch.full_like(err2, float("inf"))), dim=-1).values
    med = e.gather(1, (n // 2).clamp_max(e.shape[1] - 1)[:, None])[:, 0]
    factor = 2.5 * 1.4826 * (1.0 + 5.0 / (n - 4).clamp_min(1).to(err2.dtype))
    sigma = (factor * med.clamp_min(0).sqrt()).clamp_min(0.001)
    return torch.where(torch.isfinite(sigma), sigma, torch.zeros_like(sigma)) ** 2


def _refit_inliers(system, Hn, err2, found, thr2, schedule=(), repeats=None):
    """Local optimisation: re-fit on the inliers at each multiple of the threshold in
    ``schedule``, then up to ``_REFINE_ITERS`` times at the threshold itself, keeping a step only
    if the number of inliers at the threshold does not drop. Returns ``Hn`` and its squared errors.

    A re-fit at the threshold on the set it was fitted on changes nothing, so after a step at
    the threshold only the problems whose inlier set changed take the next one (one host sync
    before each step at the threshold but the first, whatever the data)."""
    t2 = thr2[:, None]
    inl = system.real(err2 <= t2)
    cnt = inl.sum(-1)
    live = None  # the problems whose next step can change something (None: all)
    factors = tuple(schedule) + (1.0,) * (_REFINE_ITERS if repeats is None else repeats)
    for step, factor in enumerate(factors):
        if _none_left(live):  # the step's ops skipped; its host read (below) still runs
            if factor == 1.0 and step + 1 < len(factors):
                live = _still_live(live, live.new_zeros(0, dtype=torch.bool))
            continue
        view = _LiveView(system, live)
        sub, pick = view.system, view.pick
        e2, inl_now, cnt_now = pick(err2), pick(inl), pick(cnt)
        fit_on = inl_now if factor == 1.0 else sub.real(e2 <= (factor * factor) * pick(t2))
        H2, ok = sub.dlt(fit_on, pick(Hn))
        err2_new = sub.err2(H2)
        inl2 = sub.real(err2_new <= pick(t2))
        cnt2 = inl2.sum(-1)
        better = view.gate(ok & pick(found) & (cnt2 >= cnt_now))
        inl_next = torch.where(better[:, None], inl2, inl_now)
        Hn = view.put(Hn, torch.where(better[:, None, None], H2, pick(Hn)))
        err2 = view.put(err2, torch.where(better[:, None], err2_new, e2))
        inl = view.put(inl, inl_next)
        cnt = view.put(cnt, torch.where(better, cnt2, cnt_now))
        if factor == 1.0 and step + 1 < len(factors):
            # the next re-fit at the threshold would be on the set just fitted (or just
            # rejected) for the problems whose inlier set did not change: nothing would change
            live = view.still_live((inl_next != fit_on).any(-1))
    return Hn, err2


def _none_left(live) -> bool:
    """Whether no problem takes the next refinement step (``live`` empty: its size is known on
    the host, no read): its ops on empty tensors are skipped (their per-op cost is most of a
    single problem's step)."""
    return live is not None and live.numel() == 0


#: a refinement step gathers its live problems while they are fewer than this share of the batch
_GATHER_BELOW = 0.5


class _LiveView:
    """The problems ``live`` (None: all) of a refinement step: gathered (``system``, ``pick``
    and ``put`` select and write back their rows) while they are fewer than half the batch,
    else the step runs on every problem and ``gate`` drops the others' updates (a gather of
    the system's tensors costs about as much as the step's own ops on them). The same results
    either way: problems are independent."""

    def __init__(self, system, live):
        P = system.mask.shape[0]
        self.live = live
        self.gathered = live is not None and live.numel() < _GATHER_BELOW * P
        self.system = system.subset(live) if self.gathered else system
        self.in_live = None  # (P,) bool of the live problems where the step runs on all
        if live is not None and not self.gathered:
            self.in_live = torch.zeros(P, dtype=torch.bool, device=live.device).index_fill_(0, live, True)

    def pick(self, x):
        """The live problems' rows of ``x`` (all of them where the step runs on all)."""
        return x[self.live] if self.gathered else x

    def put(self, full, part):
        """``full`` with the step's rows replaced by ``part`` (out of place: differentiable)."""
        return full.index_put((self.live,), part) if self.gathered else part

    def gate(self, better):
        """``better`` (over the step's rows), False for the problems that are not live."""
        return better if self.in_live is None else better & self.in_live

    def still_live(self, again):
        """The live problems for which ``again`` (over the step's rows) is True, in the batch's
        numbering (:func:`_still_live`: one host sync)."""
        if not self.gathered and self.live is not None:
            ids = _still_live(None, again & self.in_live)
            return self.live if ids is None or ids.numel() == self.live.numel() else ids
        return _still_live(self.live, again)


def _still_live(live, again):
    """The problems of ``live`` for which ``again`` (over ``live``) is True; None while that is
    still all of them (one host sync, also once none are left: the later steps then run on
    empty tensors, so that the number of syncs does not depend on the data)."""
    ids = torch.nonzero(again)[:, 0]
    if ids.numel() == again.shape[0]:
        return live
    return ids if live is None else live[ids]


def _magsac_terms(system, err2, sigma):
    """The summed MAGSAC++ loss ``(P,)`` of squared errors ``err2 (P, K)`` (real rows; the
    errors detached: it only decides which steps are kept) and their weights ``(P, K)`` (0 on
    padding): :func:`magsac_loss` and :func:`magsac_weight` sharing one ``sqrt``, ``exp`` and
    ``erfc``, and without element-wise selections (``torch.where`` on a bool mask costs ten
    float ops on CPU): beyond ``k sigma`` the clamped ``x`` gives ``Gamma(3/2, x) = Gamma(3/2,
    k^2 / 2)`` exactly, so the weight is 0 there and the loss the outlier loss (up to
    rounding). The same weights; the loss uses ``erf = 1 - erfc``."""
    s2 = sigma * sigma
    x = (err2 / (2.0 * sigma * sigma)).clamp(1e-12, _K2_HALF)  # as magsac_weight: the same weights
    r = x.sqrt()
    re = r * torch.exp(-x)
    erfc = torch.erfc(r)
    upper = re + _SQRT_PI_2 * erfc  # Gamma(3/2, x)
    weight = ((upper - _UPPER_K) / _WEIGHT_MAX).clamp(0.0, 1.0)
    with torch.no_grad():
        lower = 1.5 * (_SQRT_PI_2 * (1.0 - erfc) - re) - x * re  # gamma(5/2, x)
        loss = s2 / 2.0 * lower + err2 / 4.0 * (upper - _UPPER_K).clamp_min(0.0)
        loss = row_sum(loss * system.real_weight if system.padded else loss)
    return loss, (weight * system.real_weight if system.padded else weight)


def _sigma_consensus(system, Hn, err2, found, threshold):
    """Sigma-consensus++: IRLS with MAGSAC++ weights, keeping a step only if the loss drops.
    A problem whose step was not kept would take the same step again: only the others go on
    (one host sync before every step but the first, whatever the data). ``err2``: squared errors of ``Hn``; returns
    ``Hn``, ``sigma^2``, the loss and the errors."""
    sigma = _const(threshold, err2.shape[0], err2.dtype, err2.device)[:, None]
    loss, w = _magsac_terms(system, err2, sigma)
    live = None
    for step in range(_IRLS_ITERS):
        if _none_left(live):  # the step's ops skipped; its host read (below) still runs
            if step + 1 < _IRLS_ITERS:
                live = _still_live(live, live.new_zeros(0, dtype=torch.bool))
            continue
        view = _LiveView(system, live)
        sub, pick = view.system, view.pick
        e2, sig = pick(err2), pick(sigma)
        H2, ok = sub.dlt(pick(w), pick(Hn))
        err2_new = sub.err2(H2)
        loss2, w2 = _magsac_terms(sub, err2_new, sig)
        loss_now = pick(loss)
        better = view.gate(ok & pick(found) & (loss2 < loss_now))
        Hn = view.put(Hn, torch.where(better[:, None, None], H2, pick(Hn)))
        err2 = view.put(err2, torch.where(better[:, None], err2_new, e2))
        loss = view.put(loss, torch.where(better, loss2, loss_now))
        w = view.put(w, torch.where(better[:, None], w2, pick(w)))
        if step + 1 < _IRLS_ITERS:
            live = view.still_live(better)
    return Hn, sigma[:, 0].square(), torch.where(found, loss, torch.full_like(loss, float("inf"))), err2
