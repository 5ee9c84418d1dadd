"""Essential matrices of calibrated pairs: the least-squares fit and refinement of verification, and a five-point search.

:func:`fit_essential` fits E on a set of matches (a linear 8-point fit in camera coordinates
projected onto the essential manifold, then Levenberg-Marquardt on the manifold, on the Sampson
distances in pixels): verification's E of the matches the filter kept.

:func:`search_essentials` finds E among all the matches of a pair: five-point RANSAC
(Nister's solver, :func:`~.five_point.five_point_essentials`: up to ten models a sample; it
replaced kornia's ``run_5point``: the same solutions, 1.3-1.8x its speed at 256-4,096 samples a
call), batched over pairs, the models ranked by their inliers in Sampson distance on camera
coordinates (float32, the threshold over the mean focal length, as OpenCV and PoseLib rank
them; on pairs of more than 256 matches after a pre-test on 128 of them), with the project's counter-based sampler
(:func:`~depthguided_torch.core.sampling.sample_indices`: a pair's samples depend on its seed and
match count only, not on its batch) and the usual adaptive stop (an all-inlier sample of five
drawn with ``confidence``); the winner's inliers are those in pixels (Sampson distance of
``K1^-T E K0^-1``), and :func:`fit_essential` on them replaces it where that lowers the MSAC
score of all the matches. Verification runs
it where the intrinsics are known and the filter's kept matches are not one rigid motion
(:mod:`.verify`): an essential matrix has five degrees of freedom where a fundamental matrix has
seven, and on repetitive scenes a fundamental matrix can take in a shifted facade's false matches
together with the true ones, which no rigid motion with the cameras' intrinsics explains.
"""

from __future__ import annotations

import torch

from ..core.geometry import cross_matrix
from .five_point import five_point_essentials

__all__ = ["fit_essential", "pixel_fundamental", "plane_essentials", "plane_motion_essentials", "search_essentials"]


def _project_essential(E: torch.Tensor) -> torch.Tensor:
    """The nearest essential matrix (two equal singular values, one zero), unit Frobenius norm."""
    U, S, Vh = torch.linalg.svd(E)
    s = (S[:, 0] + S[:, 1]) / 2
    S = torch.stack([s, s, torch.zeros_like(s)], -1)
    E = (U * S[:, None, :]) @ Vh
    return E / E.flatten(1).norm(dim=1).clamp_min(1e-300)[:, None, None]


def _linear_8pt(x0n: torch.Tensor, x1n: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted linear 8-point fit of ``x1n^T M x0n = 0`` on points ``(P, K, 2)`` -> ``M (P, 3, 3)``
    (unit norm, no rank constraint)."""
    from ..core.epipolar import eight_point_system

    A = eight_point_system(x0n, x1n).to(x0n.dtype)
    M = (A * w[..., None]).transpose(-1, -2) @ A
    _, vecs = torch.linalg.eigh(M)
    return vecs[..., 0].reshape(-1, 3, 3)


def _essential_ls(x0n: torch.Tensor, x1n: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted linear 8-point fit of ``x1n^T E x0n = 0`` on normalised camera coordinates
    ``(P, K, 2)``, projected onto the essential manifold."""
    return _project_essential(_linear_8pt(x0n, x1n, w))


def _rodrigues(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of axis-angle vectors ``(..., 3)``."""
    theta = w.norm(dim=-1, keepdim=True)
    small = theta < 1e-12
    k = w / torch.where(small, torch.ones_like(theta), theta)
    Kx = cross_matrix(k)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(Kx)
    R = eye + s * Kx + (1 - c) * (Kx @ Kx)
    return torch.where(small[..., None], eye + cross_matrix(w), R)


def _pose_from_essential(E: torch.Tensor):
    """One ``(R, t)`` with ``[t]x R ~ E`` (any of the four: the sign and the twisted pair give the same E up to scale)."""
    U, _, Vh = torch.linalg.svd(E)
    U = U * torch.where(torch.det(U) < 0, -1.0, 1.0)[:, None, None].to(U.dtype)
    Vh = Vh * torch.where(torch.det(Vh) < 0, -1.0, 1.0)[:, None, None].to(U.dtype)
    W = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=E.dtype, device=E.device)
    return U @ W @ Vh, U[..., 2]


#: Levenberg-Marquardt of :func:`_refine_essential` stops a pair once its proposed step is below
#: this (radians of rotation, units of the unit translation's tangent plane): the size of the
#: finite-difference probes of its Jacobian, below which steps are rounding (measured on
#: pycolmap's scenes: steps fall to 1e-7 after 5-7 iterations, then wander at 1e-9 to 1e-11;
#: on their 12-image scenes at 0.7 and 1.2 px the stopped and the 10-iteration E agree to 5e-8,
#: with the same inliers and configurations on every pair)
_LM_STEP_TOL = 1e-7
#: ... or once a step it took lowered its cost by less than this share (the function tolerance
#: of Ceres and of MINPACK's LM): on plane-dominated UAV pairs a pair can crawl along a flat
#: valley in steps just above ``_LM_STEP_TOL``, each gaining 1e-8 of its cost or less, for the
#: rest of its ``_LM_ITERS``, and its batch waits for it (E moves by a few 1e-6 on such a crawl)
_LM_COST_TOL = 1e-8
#: steps at most: a pair that has not converged by then keeps its last model. 10 (before session
#: 22) left a pair of a 12-image scene 1.76 degrees off in batches of 16 (0.03 alone or in other
#: batchings): its linear start differs by the rounding of its batch's sums, and from the one of
#: that batch it needs 12-15 steps; with 30 every batching of that scene gave the same E to 6e-8
_LM_ITERS = 30


def _refine_essential(E, x0, x1, K0, K1, weights, iterations: int = _LM_ITERS):
    """Levenberg-Marquardt on the essential manifold (rotation and unit translation, 5 dof),
    minimising the weighted squared Sampson distances in pixels; batched over pairs (and the
    five finite-difference directions of the Jacobian evaluated in one call). At most
    ``iterations`` steps; a pair stops once its step is below ``_LM_STEP_TOL`` or a step it took
    gained less than ``_LM_COST_TOL`` of its cost (it keeps that model while the others go on:
    its result does not depend on its batch-mates), the batch once every pair has (one host read
    per step, whatever the batch)."""
    from ..core.epipolar import sampson_distance_sq_many, sampson_features

    K0i, K1i = torch.linalg.inv(K0)[:, None], torch.linalg.inv(K1).transpose(-1, -2)[:, None]
    R, t = _pose_from_essential(E)
    features = sampson_features(x0, x1)  # every model is scored on the same matches

    def model(R, t):
        return cross_matrix(t) @ R

    def cost_terms(R, t):  # R (P, C, 3, 3), t (P, C, 3) -> (P, C, K)
        return sampson_distance_sq_many(K1i @ model(R, t) @ K0i, x0, x1, features) * weights[:, None]

    e1 = torch.tensor([1.0, 0, 0], dtype=E.dtype, device=E.device)
    e2 = torch.tensor([0, 1.0, 0], dtype=E.dtype, device=E.device)

    def perturb(R, t, d, turns=None):  # R (P, 3, 3), t (P, 3), steps d (P, C, 5) -> (P, C, 3, 3), (P, C, 3)
        R2 = R[:, None] @ (_rodrigues(d[..., :3]) if turns is None else turns)  # turns: _rodrigues(d[..., :3]) if known
        # the translation moves in its tangent plane (two directions orthogonal to t)
        a = torch.where(t[:, :1].abs() < 0.9, e1, e2)
        b1 = torch.linalg.cross(t, a)
        b1 = b1 / b1.norm(dim=-1, keepdim=True)
        b2 = torch.linalg.cross(t, b1)
        t2 = t[:, None] + d[..., 3:4] * b1[:, None] + d[..., 4:5] * b2[:, None]
        return R2, t2 / t2.norm(dim=-1, keepdim=True)

    P = E.shape[0]
    lam = torch.full((P,), 1e-3, dtype=E.dtype, device=E.device)
    eps = 1e-7
    probes = (eps * torch.eye(5, dtype=E.dtype, device=E.device)).expand(P, 5, 5)
    probe_turns = _rodrigues(probes[..., :3])  # the same every step
    r0 = cost_terms(R[:, None], t[:, None])[:, 0].clamp_min(0).sqrt()
    done = torch.zeros(P, dtype=torch.bool, device=E.device)
    for _ in range(iterations):
        cost = (r0 * r0).sum(-1)
        J = ((cost_terms(*perturb(R, t, probes, probe_turns)).clamp_min(0).sqrt() - r0[:, None]) / eps).transpose(-1, -2)  # (P, K, 5)
        JtJ = J.transpose(-1, -2) @ J
        g = (J * r0[..., None]).sum(-2)
        A = JtJ + lam[:, None, None] * torch.diag_embed(torch.diagonal(JtJ, dim1=-2, dim2=-1).clamp_min(1e-12))
        step = -torch.linalg.solve(A, g[..., None])[..., 0]
        done = done | ~(step.abs().amax(-1) > _LM_STEP_TOL)  # converged (NaN steps count as done)
        R2, t2 = perturb(R, t, step[:, None])
        terms2 = cost_terms(R2, t2)[:, 0]
        cost2 = terms2.sum(-1)
        R2, t2 = R2[:, 0], t2[:, 0]
        better = ~done & torch.isfinite(cost2) & (cost2 < cost)
        R = torch.where(better[:, None, None], R2, R)
        t = torch.where(better[:, None], t2, t)
        r0 = torch.where(better[:, None], terms2.clamp_min(0).sqrt(), r0)  # the residuals of (R, t)
        lam = torch.where(better, lam * 0.3, lam * 10).clamp(1e-9, 1e6)
        done = done | (better & (cost - cost2 <= _LM_COST_TOL * cost))  # it took that step, and stops
        if bool(done.all()):
            break
    return _project_essential(model(R, t))


def _normalised(x: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera coordinates ``K^-1 [x, y, 1]`` (first two) of pixel coordinates ``(P, K, 2)``."""
    h = torch.cat([x, torch.ones_like(x[..., :1])], -1) @ torch.linalg.inv(K).transpose(-1, -2)
    return h[..., :2] / h[..., 2:]


def fit_essential(x0, x1, K0, K1, inliers, thr2: float, start=None, iterations: int = _LM_ITERS):
    """E of calibrated pairs ``(P, K, 2)`` (pixels; intrinsics ``(P, 3, 3)``) from the matches
    ``inliers (P, K)``: a weighted linear 8-point fit in camera coordinates projected onto the
    essential manifold (or ``start (P, 3, 3)``, an essential matrix near the answer), then
    Levenberg-Marquardt on the manifold (Sampson distances in pixels); returns E and those of
    ``inliers`` it explains (squared Sampson distance <= ``thr2``). ``iterations``: the
    refinement's steps at most."""
    from ..core.epipolar import sampson_distance_sq

    w = inliers.to(x0.dtype)
    E = _essential_ls(_normalised(x0, K0), _normalised(x1, K1), w) if start is None else start
    # the refinement reads only the inliers (the weights are 0 elsewhere): compacted, each pair's
    # first, trimmed to the most any pair has (one host read)
    width = max(int(inliers.sum(-1).max()), 1) if inliers.numel() else 1
    rows = torch.argsort((~inliers).to(torch.int8), dim=1, stable=True)[:, :width]
    take = lambda x: x.gather(1, rows[..., None].expand(-1, -1, x.shape[-1]))
    E = _refine_essential(E, take(x0), take(x1), K0, K1, w.gather(1, rows), iterations=iterations)
    return E, (sampson_distance_sq(pixel_fundamental(E, K0, K1), x0, x1) <= thr2) & inliers


#: hypotheses (five-point samples) of the first round of :func:`search_essentials`; each later
#: round doubles, up to _MAX_ROUND (a pair's rounds do not depend on its batch)
_FIRST_ROUND = 64
_MAX_ROUND = 1024
#: the sampler's salt of the five-point search (its own stream of samples)
_FIVE_POINT_SALT = 0x5F3759DF
#: memory bound of a scoring slice: models times matches scored at once (float32)
_SCORE_BUDGET = 2**23
#: the search's pre-test (pairs of more than twice _PRETEST_ROWS matches): every model of a slice
#: is scored on _PRETEST_ROWS of the pair's matches spread evenly, and only the _PRETEST_KEEP best
#: on all of them (the preemptive scoring of :func:`~depthguided_torch.core.epipolar.fit_fundamentals`;
#: a slice holds up to 10,000 models of up to 1,024 samples)
_PRETEST_ROWS = 128
_PRETEST_KEEP = 128


def search_essentials(x0, x1, mask, K0, K1, *, threshold: float, confidence: float = 0.999, max_iters: int = 10000,
                      seed: int = 0):
    """Robust essential matrices of ``P`` calibrated pairs by five-point RANSAC (see module doc).

    Args:
        x0, x1: ``(P, K, 2)`` pixel coordinates (pixel-centre convention) of the matches.
        mask: ``(P, K)`` bool, the real rows.
        K0, K1: ``(P, 3, 3)`` intrinsics.
        threshold: inlier threshold, px (Sampson distance of ``K1^-T E K0^-1``).
        confidence: the stop: an all-inlier sample of five drawn with this probability.
        max_iters: five-point samples per pair at most.
        seed: the sampler's seed.

    Returns:
        ``(E (P, 3, 3), inliers (P, K) bool, success (P,) bool)``: unit-norm E, its inliers among
        the real rows; pairs with fewer than five real rows, or without a model explaining five
        matches, fail (zero E, no inliers).
    """
    from ..core.epipolar import sampson_distance_sq_many, sampson_features
    from ..core.sampling import iteration_bound, sample_indices

    P, K = mask.shape
    dev, dtype = x0.device, x0.dtype
    thr2 = float(threshold) ** 2
    n = mask.sum(-1)
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)  # real rows first
    take = lambda x: x.gather(1, order[..., None].expand(-1, -1, x.shape[-1]))
    c0, c1 = take(x0), take(x1)
    rows = torch.arange(K, device=dev)[None] < n[:, None]
    y0, y1 = _normalised(c0, K0), _normalised(c1, K1)
    best = torch.zeros(P, dtype=torch.long, device=dev)
    best_E = torch.zeros(P, 3, 3, dtype=dtype, device=dev)
    # hypotheses are ranked on camera coordinates in float32, the threshold divided by the pair's
    # mean focal length (as OpenCV's and PoseLib's five-point searches do); the winner's inliers
    # and its refinement are in pixels
    focal = torch.stack([K0[:, 0, 0], K0[:, 1, 1], K1[:, 0, 0], K1[:, 1, 1]], -1).mean(-1)
    cam_thr2 = (float(threshold) / focal).square().float()
    cam_features = sampson_features(y0.float(), y1.float())
    n_host = n.tolist()  # one host read: who takes part, and the widths of the slices
    live = sorted((p for p in range(P) if n_host[p] >= 5), key=lambda p: -n_host[p])
    done, size = 0, _FIRST_ROUND
    while live and done < max_iters:
        C = min(size, max_iters - done)
        start = 0
        while start < len(live):  # slices of pairs of similar size, each scored on its own width
            width = n_host[live[start]]
            chunk = live[start:start + max(1, _SCORE_BUDGET // (10 * C * width))]
            start += len(chunk)
            ids = torch.tensor(chunk, device=dev)
            Pa = len(chunk)
            idx = sample_indices(seed, n[ids], done, C, m=5, salt=_FIVE_POINT_SALT)  # (Pa, C, 5)
            at = idx.reshape(Pa, C * 5, 1).expand(-1, -1, 2)
            s0, s1 = (y[ids].gather(1, at).reshape(Pa * C, 5, 2) for y in (y0, y1))
            E = five_point_essentials(s0, s1).reshape(Pa, C * 10, 3, 3)  # NaN where a sample has fewer real roots
            good = torch.isfinite(E).flatten(-2).all(-1)
            # about half the ten slots are empty: the models first, trimmed (one host read a slice)
            first = torch.argsort((~good).to(torch.int8), dim=1, stable=True)[:, : max(int(good.sum(-1).max()), 1)]
            E, good = E.gather(1, first[..., None, None].expand(-1, -1, 3, 3)), good.gather(1, first)
            E = torch.where(good[..., None, None], E, torch.zeros_like(E))
            feats, thr = cam_features[ids, :width], cam_thr2[ids, None, None]
            if width > 2 * _PRETEST_ROWS and E.shape[1] > _PRETEST_KEEP:
                # the pre-test: every model on _PRETEST_ROWS real rows spread evenly, the
                # _PRETEST_KEEP best of the slice (ties: the earlier model) on all of them
                sub = ((torch.arange(_PRETEST_ROWS, device=dev)[None] + 0.5) * n[ids, None] / _PRETEST_ROWS).long()
                d2s = sampson_distance_sq_many(E.float(), None, None, feats.gather(1, sub[..., None].expand(-1, -1, feats.shape[-1])))
                pre = ((d2s <= thr) & good[..., None]).sum(-1)  # (Pa, models)
                top = torch.sort(pre, dim=1, descending=True, stable=True).indices[:, :_PRETEST_KEEP]
                E, good = E.gather(1, top[..., None, None].expand(-1, -1, 3, 3)), good.gather(1, top)
            d2 = sampson_distance_sq_many(E.float(), None, None, feats)  # (Pa, models, width)
            count = ((d2 <= thr) & rows[ids, None, :width] & good[..., None]).sum(-1)
            c, j = count.max(1)
            better = c > best[ids]
            best[ids] = torch.where(better, c, best[ids])
            best_E[ids] = torch.where(better[:, None, None], E[torch.arange(Pa, device=dev), j], best_E[ids])
        done += C
        size = min(2 * size, _MAX_ROUND)
        bound = iteration_bound(best, n, confidence, max_iters, sample_size=5).tolist()  # one host read a round
        live = [p for p in live if done < bound[p]]
    return _locally_optimised(best_E, x0, x1, mask, K0, K1, thr2, best >= 5)[:3]


def pixel_fundamental(E, K0, K1):
    """``K1^-T E K0^-1``: the fundamental matrix in pixels of ``E (P, ..., 3, 3)`` (intrinsics ``(P, 3, 3)``)."""
    shape = (-1,) + (1,) * (E.ndim - 3) + (3, 3)
    return torch.linalg.inv(K1).transpose(-1, -2).reshape(shape) @ E @ torch.linalg.inv(K0).reshape(shape)


def _locally_optimised(best_E, x0, x1, mask, K0, K1, thr2: float, success, from_winner: bool = False, fit_thr2=None,
                       iterations: int = _LM_ITERS):
    """The winner ``best_E (P, 3, 3)`` of a search and its inliers among the real rows (squared
    Sampson distance in pixels <= ``thr2``), after its local optimisation: the least-squares fit
    and refinement on its inliers (:func:`fit_essential`; from the winner itself with
    ``from_winner``, else from the linear fit) replaces it where that lowers the truncated squared
    Sampson error of all matches (the MSAC score: a minimal sample's model is tilted by the noise
    of its five matches). ``fit_thr2``: the fit's matches and the MSAC truncation at this squared
    distance instead (a wider step of a graduated local optimisation); ``iterations``: the
    refinement's steps at most. Zero E and no inliers where not ``success``; also the squared
    Sampson distances ``(P, K)`` of the model returned."""
    from ..core.epipolar import msac_cost, sampson_distance_sq

    wide = thr2 if fit_thr2 is None else fit_thr2
    d2 = sampson_distance_sq(pixel_fundamental(best_E, K0, K1), x0, x1)
    E_lo, _ = fit_essential(x0, x1, K0, K1, (d2 <= wide) & mask & success[:, None], thr2, start=best_E if from_winner else None,
                            iterations=iterations)
    d2_lo = sampson_distance_sq(pixel_fundamental(E_lo, K0, K1), x0, x1)
    msac = lambda d: msac_cost(d.nan_to_num(wide), mask, wide)
    lo = (msac(d2_lo) < msac(d2)) & torch.isfinite(E_lo).flatten(1).all(-1)
    E = torch.where(lo[:, None, None], E_lo, best_E / best_E.flatten(1).norm(dim=1).clamp_min(1e-300)[:, None, None])
    d2 = torch.where(lo[:, None], d2_lo, d2)
    inl = (d2 <= thr2) & mask & success[:, None]
    return torch.where(success[:, None, None], E, torch.zeros_like(E)), inl, success, d2


def plane_essentials(H: torch.Tensor, K0: torch.Tensor, K1: torch.Tensor):
    """The essential matrices of the two rigid motions that carry a plane as the homography
    ``H (P, 3, 3)`` does (pixels, ``x1 ~ H x0``; intrinsics ``(P, 3, 3)``): ``(E (P, 2, 3, 3), ok
    (P, 2))``, unit norm, zero where not ``ok``.

    The calibrated homography ``K1^-1 H K0``, scaled to a middle singular value of 1, is ``R + t
    n^T`` (the plane ``n^T X = 1`` in camera 0's frame), and the decomposition of Ma, Soatto,
    Kosecka and Sastry (*An Invitation to 3-D Vision*, 2004, section 5.3.3; the same four
    solutions as Faugeras and Lustman's) gives two motions ``(R, t)`` with their normals, each
    up to the sign of ``t`` and ``n``, which leaves its E unchanged; ``-H`` gives the same two.
    Exactly one of them is the cameras' motion: the plane's matches cannot tell which, the
    matches off the plane can. A pure rotation (all singular values equal: no translation) has
    none (``ok`` False)."""
    Hc = torch.linalg.inv(K1) @ H @ K0
    Hc = Hc / torch.linalg.svdvals(Hc)[:, 1].clamp_min(1e-300)[:, None, None]
    lam, V = torch.linalg.eigh(Hc.transpose(-1, -2) @ Hc)  # ascending: sigma_3^2 <= 1 <= sigma_1^2
    v3, v2, v1 = V.unbind(-1)
    low, high = lam[:, 0], lam[:, 2]
    a = (1 - low).clamp_min(0).sqrt()[:, None]
    b = (high - 1).clamp_min(0).sqrt()[:, None]
    c = (high - low).clamp_min(1e-300).sqrt()[:, None]
    Hv2 = (Hc @ v2[..., None])[..., 0]
    out = []
    for u in ((a * v1 + b * v3) / c, (a * v1 - b * v3) / c):
        n = torch.linalg.cross(v2, u)
        Hu = (Hc @ u[..., None])[..., 0]
        R = torch.stack([Hv2, Hu, torch.linalg.cross(Hv2, Hu)], -1) @ torch.stack([v2, u, n], -1).transpose(-1, -2)
        E = cross_matrix(((Hc - R) @ n[..., None])[..., 0]) @ R
        out.append(E / E.flatten(1).norm(dim=1).clamp_min(1e-300)[:, None, None])
    E = torch.stack(out, 1)
    ok = torch.isfinite(E).flatten(2).all(-1) & (high - low > 1e-9)[:, None]
    return torch.where(ok[..., None, None], E, torch.zeros_like(E)), ok


#: local optimisations of :func:`plane_motion_essentials`' winner, each from the last on its
#: inliers: the plane's motion is as good as its homography, and matches far off the plane enter
#: the gate only as the refinement on the nearer ones improves it
_PLANE_LO_SCHEDULE = (3.0, 2.0, 1.5, 1.0)
#: refinement steps of the schedule's wider local optimisations at most (5: the same masks on the
#: UAV, stereo and hard benchmarks, 10-15 % slower; 2: no faster, the last refinement takes more)
_PLANE_LO_WIDE_ITERS = 3


def plane_motion_essentials(x0, x1, mask, K0, K1, H, E_prior, *, threshold: float):
    """E of calibrated pairs whose matches lie mostly on one plane, without a search: the two
    motions of the plane's homography ``H (P, 3, 3)`` (:func:`plane_essentials`) and ``E_prior
    (P, 3, 3)`` (e.g. the least-squares E of the kept matches) are the candidates, each locally
    optimised (:func:`_locally_optimised` at ``_PLANE_LO_SCHEDULE`` times ``threshold``, from the
    last); the one with the lowest MSAC cost (squared Sampson distances in pixels among the real
    rows ``mask``, truncated at the schedule's widest step) wins. Returns ``(E, inliers within
    threshold, success)`` as :func:`search_essentials` does (success: the winner explains five
    matches).

    On a plane a five-point search meets the same twofold ambiguity in every all-plane sample and
    its stop is reached on the plane's support alone, so it can end at the wrong motion (on UAV
    pairs over a ground plane with roofs off it: 5-8 % of the true matches 60 px off); here both
    motions are refined and scored on all the matches, and those off the plane decide. They
    decide only after the refinement: the plane's motion is as good as its homography, and where
    the matches off the plane lie far from it, its error there can leave them out of the gate
    (the right motion explaining no more matches than the wrong one) until the refinement on the
    nearer ones brings them in."""
    from ..core.epipolar import msac_cost

    P, C = H.shape[0], 3
    E_plane, ok = plane_essentials(H, K0, K1)
    prior_ok = torch.isfinite(E_prior).flatten(1).all(-1) & (E_prior.flatten(1).abs().amax(-1) > 0)
    prior = torch.where(prior_ok[:, None, None], E_prior, torch.zeros_like(E_prior))
    cands = torch.cat([E_plane, (prior / prior.flatten(1).norm(dim=1).clamp_min(1e-300)[:, None, None])[:, None]], 1)
    usable = torch.cat([ok, prior_ok[:, None]], 1).reshape(P * C)
    rep = lambda t: t.repeat_interleave(C, 0)  # every candidate a problem of its own
    xs0, xs1, ms, Ks0, Ks1 = rep(x0), rep(x1), rep(mask), rep(K0), rep(K1)
    thr2 = float(threshold) ** 2
    E, ok = cands.reshape(P * C, 3, 3), usable
    for factor in _PLANE_LO_SCHEDULE:  # the wider steps need not converge: a few refinement steps each
        E, inl, ok, d2 = _locally_optimised(E, xs0, xs1, ms, Ks0, Ks1, thr2, ok, from_winner=True, fit_thr2=thr2 * factor**2,
                                        iterations=_LM_ITERS if factor == 1.0 else _PLANE_LO_WIDE_ITERS)
    # the winner: the lowest MSAC cost at the schedule's widest step (a count within the gate is
    # a coin toss between two refined models of the right motion at keypoint noise near the gate;
    # the one that also explains the matches further out is the better one)
    wide = thr2 * _PLANE_LO_SCHEDULE[0] ** 2
    cost = torch.where(ok & (inl.sum(-1) >= 5), msac_cost(d2.nan_to_num(wide), ms, wide), float("inf")).view(P, C)
    _, j = cost.min(1)  # ties: the first (the plane's motions before the prior)
    pick = torch.arange(P, device=H.device) * C + j
    success = torch.isfinite(cost.gather(1, j[:, None])[:, 0])
    return (torch.where(success[:, None, None], E[pick], torch.zeros_like(E[pick])), inl[pick] & success[:, None], success)
