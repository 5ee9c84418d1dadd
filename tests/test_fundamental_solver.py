"""The fundamental-matrix kernels: QR 8-point solve, closed-form rank 2, GEMM Sampson scoring."""

import numpy as np
import torch

from depthguided_torch.core.epipolar import (
    _rank2,
    eight_point_system,
    sampson_distance_sq,
    solve_eight_point,
)


def _svd_rank2(F):
    U, S, Vh = torch.linalg.svd(F)
    return (U * torch.cat([S[..., :2], torch.zeros_like(S[..., 2:])], -1)[..., None, :]) @ Vh


def _unit(F):
    F = F / F.flatten(-2).norm(dim=-1)[..., None, None]
    return F * torch.sign(F.flatten(-2).gather(-1, F.flatten(-2).abs().argmax(-1, keepdim=True)))[..., None]


def _exact_samples(N, M=8, seed=0):
    """``N`` random rank-2 ``F`` and ``M`` exact correspondences of each (``x1^T F x0 = 0``)."""
    g = torch.Generator().manual_seed(seed)
    F = _svd_rank2(torch.randn(N, 3, 3, generator=g, dtype=torch.float64))
    x0 = torch.randn(N, M, 2, generator=g, dtype=torch.float64)
    line = torch.cat([x0, torch.ones_like(x0[..., :1])], -1) @ F.transpose(-1, -2)  # F x0 in image 1
    u = torch.randn(N, M, generator=g, dtype=torch.float64)
    x1 = torch.stack([u, -(line[..., 0] * u + line[..., 2]) / line[..., 1]], -1)
    return F, x0, x1


def test_eight_point_recovers_a_known_fundamental_matrix_exactly():
    F, x0, x1 = _exact_samples(500)
    got = solve_eight_point(eight_point_system(x0, x1))
    assert torch.allclose(_unit(got), _unit(F), atol=1e-7)
    h0 = torch.cat([x0, torch.ones_like(x0[..., :1])], -1)
    h1 = torch.cat([x1, torch.ones_like(x1[..., :1])], -1)
    residual = ((h1 @ _unit(got)) * h0).sum(-1)  # x1^T F x0 on its own 8 points
    assert residual.abs().max() < 1e-7
    assert torch.linalg.svdvals(got)[:, 2].max() < 1e-9  # rank 2


def test_weighted_eight_point_on_many_rows_recovers_f():
    F, x0, x1 = _exact_samples(4, M=50, seed=1)
    w = torch.ones(4, 50, dtype=torch.float64)
    assert torch.allclose(_unit(solve_eight_point(eight_point_system(x0, x1), w)), _unit(F), atol=1e-7)


def test_closed_form_rank2_equals_the_svd_truncation():
    g = torch.Generator().manual_seed(2)
    F = torch.randn(2000, 3, 3, generator=g, dtype=torch.float64)
    near = _svd_rank2(F) + 1e-7 * torch.randn(2000, 3, 3, generator=g, dtype=torch.float64)
    for M in (F, near, 1e-6 * F):
        assert torch.allclose(_rank2(M), _svd_rank2(M), atol=1e-9 * M.abs().max().item())


def test_degenerate_samples_stay_finite():
    # repeated points, collinear points, all-zero input: no NaN/inf in the models
    x = torch.zeros(3, 8, 2, dtype=torch.float64)
    x[1] = torch.tensor([1.0, 2.0], dtype=torch.float64)
    x[2, :, 0] = torch.arange(8, dtype=torch.float64)
    F = solve_eight_point(eight_point_system(x, x.flip(1)))
    assert torch.isfinite(F).all()
    assert torch.isfinite(_rank2(torch.zeros(2, 3, 3))).all() and torch.isfinite(_rank2(torch.eye(3)[None])).all()


def test_many_models_sampson_equals_one_model_at_a_time():
    g = torch.Generator().manual_seed(3)
    F = torch.randn(2, 5, 3, 3, generator=g, dtype=torch.float64)
    x0 = 500 * torch.rand(2, 40, 2, generator=g, dtype=torch.float64)
    x1 = x0 + torch.randn(2, 40, 2, generator=g, dtype=torch.float64)
    many = sampson_distance_sq(F, x0, x1)
    one = torch.stack([sampson_distance_sq(F[:, c], x0, x1) for c in range(5)], 1)
    assert many.shape == (2, 5, 40) and torch.allclose(many, one, rtol=1e-9, atol=1e-12)


def test_sampson_distance_matches_its_textbook_formula():
    """One model per problem (the multiply-add kernel) against the formula in numpy, float64 and
    float32, and differentiable with respect to the points."""
    g = torch.Generator().manual_seed(4)
    F = torch.randn(3, 3, 3, generator=g, dtype=torch.float64)
    x0 = 800 * torch.rand(3, 50, 2, generator=g, dtype=torch.float64)
    x1 = x0 + 5 * torch.randn(3, 50, 2, generator=g, dtype=torch.float64)
    h0 = np.concatenate([x0.numpy(), np.ones((3, 50, 1))], -1)
    h1 = np.concatenate([x1.numpy(), np.ones((3, 50, 1))], -1)
    Fx0 = np.einsum("pij,pkj->pki", F.numpy(), h0)
    Ftx1 = np.einsum("pji,pkj->pki", F.numpy(), h1)
    want = (h1 * Fx0).sum(-1) ** 2 / (Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2 + Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2)
    got = sampson_distance_sq(F, x0, x1)
    assert got.shape == (3, 50) and np.allclose(got.numpy(), want, rtol=1e-10, atol=1e-12)
    got32 = sampson_distance_sq(F.float(), x0.float(), x1.float())
    assert got32.dtype == torch.float32 and np.allclose(got32.numpy(), want, rtol=1e-3, atol=1e-4)
    x0g = x0.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda a: sampson_distance_sq(F, a, x1), (x0g,))


def test_fit_on_degenerate_input_is_well_formed():
    from depthguided_torch.core.epipolar import fit_fundamentals

    same = torch.full((1, 30, 2), 7.0)  # every match the same point: no epipolar geometry
    line = torch.stack([torch.arange(30.0), torch.zeros(30)], -1)[None]  # collinear
    for k0, k1 in ((same, same), (line, line + 3.0)):
        fit = fit_fundamentals(k0, k1, threshold=1.5, seed=0)
        assert torch.isfinite(fit.F).all() and fit.inliers.shape == (1, 30)
        assert fit.num_inliers.item() == int(fit.inliers.sum())
        assert fit.success.item() or not fit.inliers.any()


def _noisy_two_view_problems(P=4, n=600, outliers=0.4, noise=1.2, seed=0):
    """``P`` two-view problems ``(P, n, 2)`` of random points 8-14 m away, ``noise`` px keypoint noise
    and a share of matches to random pixels; ``truth (P, n)``."""
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 0, 400], [0, 600.0, 300], [0, 0, 1]])
    src, dst, truth = [], [], []
    for _ in range(P):
        X = np.stack([rng.uniform(-5, 5, n), rng.uniform(-4, 4, n), rng.uniform(8, 14, n)], 1)
        a = rng.uniform(-0.15, 0.15)
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        t = np.array([1.0, rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)])
        proj = lambda Y: (Y @ K.T)[:, :2] / (Y @ K.T)[:, 2:]
        x0, x1 = proj(X) + rng.normal(0, noise, (n, 2)), proj(X @ R.T + t) + rng.normal(0, noise, (n, 2))
        bad = rng.random(n) < outliers
        x1[bad] = rng.uniform(0, [800, 600], (bad.sum(), 2))
        src.append(x0), dst.append(x1), truth.append(~bad)
    f32 = lambda v: torch.from_numpy(np.stack(v)).float()
    return f32(src), f32(dst), torch.from_numpy(np.stack(truth))


def test_iterated_round1_refits_shorten_the_search_on_noisy_keypoints(monkeypatch):
    """Round 1's winner refitted up to three times (``_ROUND1_REFITS``) counts more of its inliers
    than a minimal model, so the iteration bound of round 2 falls: fewer hypotheses are drawn on
    noisy keypoints (1.2 px), and the models still hold the true matches."""
    from depthguided_torch.core import epipolar

    src, dst, truth = _noisy_two_view_problems()
    drawn = {}
    score = epipolar._score_hypotheses

    def counting(act, seed, n, done, C, *args, **kwargs):
        drawn[epipolar._ROUND1_REFITS] = drawn.get(epipolar._ROUND1_REFITS, 0) + len(act) * C
        return score(act, seed, n, done, C, *args, **kwargs)

    monkeypatch.setattr(epipolar, "_score_hypotheses", counting)
    recall = {}
    for refits in (1, 3):
        monkeypatch.setattr(epipolar, "_ROUND1_REFITS", refits)
        fit = epipolar.fit_fundamentals(src, dst, threshold=3.0, seed=0)
        recall[refits] = float((fit.inliers & truth).sum() / truth.sum())
    assert drawn[3] < drawn[1]  # 0.78x here (0.84-0.93x for three other scene seeds)
    assert min(recall.values()) > 0.95
