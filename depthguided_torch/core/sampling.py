"""Counter-based hypothesis sampling, shared by the robust estimators (homographies, fundamental and
essential matrices): a sample depends only on ``(seed, salt, number of real rows, hypothesis
index)``, so a problem's samples do not depend on the rest of its batch or on how the work is
chunked; and the adaptive iteration bound of the standard RANSAC stopping rule."""

from __future__ import annotations

import math
from typing import List, Union

import torch

from .check import InvalidInputError, describe

__all__ = ["iteration_bound", "resolve_seed", "sample_indices"]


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


def sample_indices(seed: int, n: torch.Tensor, first: int, count: int, m: int = 4, salt: int = 0x85EBCA6B) -> torch.Tensor:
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
    """The picks of :func:`sample_indices` in a few ops per draw (for larger ``m``): pick ``k`` is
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


def resolve_seed(seed: Union[None, int, torch.Generator]) -> int:
    if seed is None:
        return int(torch.randint(0, 2**31 - 1, (1,)).item())
    if isinstance(seed, torch.Generator):
        return int(torch.randint(0, 2**31 - 1, (1,), generator=seed).item())
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise InvalidInputError(f"seed must be None, an int or a torch.Generator, got {describe(seed)}")
    return seed


def iteration_bound(count: torch.Tensor, n: torch.Tensor, confidence: float, max_iters: int, sample_size: int = 4) -> torch.Tensor:
    """Hypotheses needed so that an all-inlier sample of ``sample_size`` rows (4 for a
    homography, 8 for the 8-point fundamental matrix) was drawn with ``confidence``."""
    w = (count.double() / n.double().clamp_min(1)).clamp(0.0, 1.0)
    p_good = w**sample_size
    log_fail = math.log1p(-confidence)
    denom = torch.log1p(-p_good.clamp(max=1.0 - 1e-16))
    bound = torch.where(p_good > 1e-16, torch.ceil(log_fail / denom), float(max_iters))
    return bound.clamp(1, max_iters).long()
