"""Refinement of the homography engine's minimal models (:mod:`.robust`): batched weighted DLTs in
float64 coordinates normalised once on the real rows (:class:`DLTSystem`: each DLT's normal
matrix is one product of per-row terms, its eigenvector found by inverse iteration from the model
being refined), inlier re-fitting for RANSAC and LMedS, and sigma-consensus++ (iteratively
reweighted least squares with MAGSAC++ weights) for MAGSAC++. A problem that a further step cannot
change takes no more steps; the steps' host reads do not depend on the data."""

from __future__ import annotations

import torch

from .geometry import (
    denormalize_by_similarity,
    hartley_normalize,
    homography_from_4,
    row_sum,
    similarity_matrices,
)
from .magsac import magsac_terms

__all__ = ["DLTSystem", "constant", "refine", "refit_inliers"]


_REFINE_ITERS = 2
_IRLS_ITERS = 3
#: MAGSAC++ re-fits at the threshold before sigma-consensus (none: its IRLS at sigma = threshold
#: does their work; the same quality on the benchmarks and the dump check)
_MAGSAC_REFINE_ITERS = 0


#: local optimisation: re-fit on the inliers at these multiples of the threshold, then at 1x
_LO_SCHEDULE = (3.0, 1.5)


def constant(value: float, n: int, dtype: torch.dtype, device) -> torch.Tensor:
    """``(n,)`` tensor of ``value``: inf where it overflows ``dtype`` (``torch.full`` raises there)."""
    if dtype == torch.float64:  # no overflow: one op
        return torch.full((n,), float(value), dtype=dtype, device=device)
    return torch.tensor(float(value), dtype=torch.float64, device=device).to(dtype).expand(n).clone()


class DLTSystem:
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
            both, centre, scale = hartley_normalize(torch.cat([src, dst]).to(f64), torch.cat([weights, weights]) if padded else None)
            self.s, self.d = both[:P], both[P:]
            self.cd, self.sd = centre[P:], scale[P:]
            self.Ts = similarity_matrices(centre[:P], scale[:P])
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
        sub = object.__new__(DLTSystem)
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
        return denormalize_by_similarity(Hn, self.Ts, self.cd, self.sd)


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


def refine(method, system, Hn, found, threshold, n, need_quality=False):
    """Refine normalised models; returns ``Hn``, the squared inlier threshold ``(P,)`` in pixels,
    a quality if ``need_quality`` (higher is better: the inlier count (RANSAC), minus the median
    squared error (LMedS), minus the MAGSAC++ loss; else None) and the squared errors ``(P, K)``
    in pixels of the refined model."""
    P = Hn.shape[0]
    mask = system.mask
    err2 = system.err2(Hn)
    f64 = err2.dtype
    if method == "magsac++":
        t2 = constant(threshold, P, f64, err2.device).square()
        Hn, err2 = refit_inliers(system, Hn, err2, found, t2, schedule=_LO_SCHEDULE, repeats=_MAGSAC_REFINE_ITERS)
        Hn, thr2, loss, err2 = _sigma_consensus(system, Hn, err2, found, threshold)
        return Hn, thr2, (-loss if need_quality else None), err2
    if method == "lmeds":
        thr2 = _lmeds_threshold_sq(err2.detach(), mask, n)
    else:
        thr2 = constant(threshold, P, f64, err2.device).square()
    Hn, err2 = refit_inliers(system, Hn, err2, found, thr2, schedule=_LO_SCHEDULE)
    if not need_quality:
        return Hn, thr2, None, err2
    e = err2.detach()
    if method == "lmeds":
        e = torch.sort(torch.where(mask, e, torch.full_like(e, float("inf"))), dim=-1).values
        quality = -e.gather(1, (n // 2).clamp_max(e.shape[1] - 1)[:, None])[:, 0]
    else:
        quality = ((e <= thr2[:, None]) & mask).sum(-1).to(f64)
    return Hn, thr2, torch.where(found, quality, torch.full_like(quality, -float("inf"))), err2


def _lmeds_threshold_sq(err2, mask, n):
    """OpenCV's LMedS inlier rule: ``sigma = 2.5 * 1.4826 * (1 + 5 / (n - 4)) * sqrt(median)``."""
    e = torch.sort(torch.where(mask, err2, torch.full_like(err2, float("inf"))), dim=-1).values
    med = e.gather(1, (n // 2).clamp_max(e.shape[1] - 1)[:, None])[:, 0]
    factor = 2.5 * 1.4826 * (1.0 + 5.0 / (n - 4).clamp_min(1).to(err2.dtype))
    sigma = (factor * med.clamp_min(0).sqrt()).clamp_min(0.001)
    return torch.where(torch.isfinite(sigma), sigma, torch.zeros_like(sigma)) ** 2


def refit_inliers(system, Hn, err2, found, thr2, schedule=(), repeats=None):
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
    """The summed MAGSAC++ loss ``(P,)`` of squared errors ``err2 (P, K)`` (real rows; detached)
    and their weights ``(P, K)`` (0 on padding): :func:`~.magsac.magsac_terms` over the rows."""
    loss, weight = magsac_terms(err2, sigma)
    with torch.no_grad():
        loss = row_sum(loss * system.real_weight if system.padded else loss)
    return loss, (weight * system.real_weight if system.padded else weight)


def _sigma_consensus(system, Hn, err2, found, threshold):
    """Sigma-consensus++: IRLS with MAGSAC++ weights, keeping a step only if the loss drops.
    A problem whose step was not kept would take the same step again: only the others go on
    (one host sync before every step but the first, whatever the data). ``err2``: squared errors of ``Hn``; returns
    ``Hn``, ``sigma^2``, the loss and the errors."""
    sigma = constant(threshold, err2.shape[0], err2.dtype, err2.device)[:, None]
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
