import numpy as np
import pytest
import torch
from homography_cases import SIZE, make_problems, random_homographies, recall_precision

import depthguided_torch as dg
from depthguided_torch.core.geometry import project, weighted_dlt

METHODS = ["ransac", "lmeds", "magsac++"]


@pytest.mark.parametrize("method", METHODS)
def test_exact_homographies_float64(method):
    src, dst, _, H = make_problems(8, 50, outliers=0.0, noise=0.0, seed=1)
    fit = dg.fit_homographies(src, dst, method=method, seed=0)
    assert fit.success.all()
    assert fit.inliers.all()
    H_true = H / H[:, 2:, 2:]
    rel = (fit.H - H_true).norm(dim=(-1, -2)) / H_true.norm(dim=(-1, -2))
    assert rel.max().item() < 1e-6
    assert fit.H.dtype == torch.float64


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("K", [200, 1000])
def test_known_homography_with_noise_and_outliers(method, K):
    src, dst, truth, _ = make_problems(4, K, outliers=0.4, noise=1.0, seed=K)
    fit = dg.fit_homographies(src.float(), dst.float(), method=method, seed=0)
    assert fit.success.all()
    recall, precision = recall_precision(fit.inliers, truth)
    assert recall >= 0.97, recall
    assert precision >= 0.99, precision
    assert fit.inliers.shape == (4, K) and fit.weights.shape == (4, K)
    assert ((fit.weights >= 0) & (fit.weights <= 1)).all()
    assert torch.equal(fit.num_inliers, fit.inliers.sum(-1))


@pytest.mark.parametrize("method", METHODS)
def test_two_planes_returns_dominant_plane(method):
    g = torch.Generator().manual_seed(3)
    K = 300
    src = torch.rand(1, K, 2, dtype=torch.float64, generator=g) * SIZE
    Ha, Hb = random_homographies(2, g, strength=2.0).unbind(0)
    on_a = torch.arange(K) < int(0.6 * K)
    dst = torch.where(on_a[None, :, None], project(Ha[None], src), project(Hb[None], src))
    dst = dst + 0.5 * torch.randn(dst.shape, dtype=torch.float64, generator=g)
    fit = dg.fit_homographies(src, dst, method=method, seed=0)
    inl = fit.inliers[0]
    assert fit.success.all()
    assert inl[on_a].float().mean() > 0.95
    assert inl[~on_a].float().mean() < 0.05


@pytest.mark.parametrize("method", METHODS)
def test_ragged_batch_equals_single_problems(method):
    g = torch.Generator().manual_seed(4)
    sizes = torch.randint(5, 301, (64,), generator=g)
    K = int(sizes.max())
    src, dst, truth, _ = make_problems(64, K, seed=5)
    mask = torch.arange(K)[None, :] < sizes[:, None]
    # scatter the real rows to random positions so that padding is interleaved
    perm = torch.argsort(torch.rand(64, K, generator=g), dim=1)
    src, dst, truth, mask = (t.gather(1, perm[..., None].expand(-1, -1, 2)) if t.ndim == 3 else t.gather(1, perm) for t in (src, dst, truth, mask))
    src = torch.where(mask[..., None], src, torch.zeros_like(src))
    dst = torch.where(mask[..., None], dst, torch.zeros_like(dst))
    fit = dg.fit_homographies(src.float(), dst.float(), mask, method=method, seed=7)
    assert not (fit.inliers & ~mask).any()
    for p in range(0, 64, 7):
        rows = mask[p]
        single = dg.fit_homographies(src[p : p + 1, rows].float(), dst[p : p + 1, rows].float(), method=method, seed=7)
        assert torch.equal(single.inliers[0], fit.inliers[p, rows]), p
    recall, precision = recall_precision(fit.inliers, truth & mask)
    assert recall > 0.95 and precision > 0.98


@pytest.mark.parametrize("method", METHODS)
def test_result_independent_of_chunking_and_batch_order(method):
    src, dst, _, _ = make_problems(12, 150, seed=8)
    a = dg.fit_homographies(src, dst, method=method, seed=11)
    b = dg.fit_homographies(src, dst, method=method, seed=11, chunk_budget=150 * 3)
    flip = torch.arange(11, -1, -1)
    c = dg.fit_homographies(src[flip], dst[flip], method=method, seed=11)
    assert torch.equal(a.inliers, b.inliers)
    assert torch.equal(a.inliers, c.inliers[flip])
    assert torch.equal(a.num_iterations, b.num_iterations)


def test_seed_reproducible_and_generator_accepted():
    src, dst, _, _ = make_problems(3, 120, seed=9)
    a = dg.fit_homographies(src, dst, seed=5)
    b = dg.fit_homographies(src, dst, seed=5)
    assert torch.equal(a.inliers, b.inliers) and torch.equal(a.H, b.H)
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert torch.equal(dg.fit_homographies(src, dst, seed=g1).inliers, dg.fit_homographies(src, dst, seed=g2).inliers)


@pytest.mark.parametrize("method", METHODS)
def test_degenerate_problems_fail_cleanly(method):
    K = 20
    src = torch.zeros(4, K, 2)
    dst = torch.zeros(4, K, 2)
    mask = torch.zeros(4, K, dtype=torch.bool)
    # 0: three points only
    src[0, :3] = torch.tensor([[0.0, 0], [10, 0], [0, 10]])
    dst[0, :3] = src[0, :3] + 1
    mask[0, :3] = True
    # 1: all collinear
    t = torch.linspace(0, 100, K)
    src[1] = torch.stack([t, 2 * t + 1], -1)
    dst[1] = src[1] + 3
    mask[1] = True
    # 2: all duplicates of one point
    src[2] = 5.0
    dst[2] = 7.0
    mask[2] = True
    # 3: all padding
    fit = dg.fit_homographies(src, dst, mask, method=method, seed=0)
    assert not fit.success.any()
    assert not fit.inliers.any()
    assert torch.equal(fit.H, torch.eye(3).expand(4, 3, 3))
    assert (fit.weights == 0).all()


def test_empty_batches():
    fit = dg.fit_homographies(torch.zeros(0, 10, 2), torch.zeros(0, 10, 2))
    assert fit.H.shape == (0, 3, 3) and fit.inliers.shape == (0, 10)
    fit = dg.fit_homographies(torch.zeros(2, 0, 2), torch.zeros(2, 0, 2))
    assert fit.inliers.shape == (2, 0) and not fit.success.any()


@pytest.mark.parametrize(
    "src, dst, mask, kwargs, match",
    [
        (torch.zeros(10, 2), torch.zeros(10, 2), None, {}, r"src must have shape \(P, K, 2\)"),
        (torch.zeros(1, 10, 3), torch.zeros(1, 10, 3), None, {}, "src must have shape"),
        (torch.zeros(1, 10, 2), torch.zeros(1, 9, 2), None, {}, "same shape"),
        (torch.zeros(1, 10, 2, dtype=torch.long), torch.zeros(1, 10, 2), None, {}, "floating-point"),
        (torch.full((1, 10, 2), float("nan")), torch.zeros(1, 10, 2), None, {}, "finite"),
        (torch.zeros(1, 10, 2), torch.full((1, 10, 2), float("inf")), None, {}, "finite"),
        (torch.zeros(1, 10, 2), torch.zeros(1, 10, 2), torch.ones(1, 9, dtype=torch.bool), {}, "mask must be a bool tensor of shape"),
        (torch.zeros(1, 10, 2), torch.zeros(1, 10, 2), torch.ones(1, 10), {}, "mask must be a bool"),
        (torch.zeros(1, 10, 2), torch.zeros(1, 10, 2), None, {"method": "prosac"}, "method must be one of"),
        (torch.zeros(1, 10, 2), torch.zeros(1, 10, 2), None, {"threshold": 0.0}, "threshold"),
        (torch.zeros(1, 10, 2), torch.zeros(1, 10, 2), None, {"confidence": 1.0}, "confidence"),
        (torch.zeros(1, 10, 2), torch.zeros(1, 10, 2), None, {"max_iters": 0}, "max_iters"),
        (torch.zeros(1, 10, 2), torch.zeros(1, 10, 2), None, {"seed": 1.5}, "seed"),
        ([[0.0, 0.0]], torch.zeros(1, 10, 2), None, {}, "torch.Tensor"),
    ],
)
def test_bad_input_raises_typed_error(src, dst, mask, kwargs, match):
    with pytest.raises(dg.InvalidInputError, match=match):
        dg.fit_homographies(src, dst, mask, **kwargs)


def test_unknown_keyword_is_an_error():
    with pytest.raises(TypeError):
        dg.fit_homographies(torch.zeros(1, 10, 2), torch.zeros(1, 10, 2), metod="ransac")


def test_nan_on_padding_is_ignored():
    src, dst, _truth, _ = make_problems(1, 100, seed=12)
    mask = torch.ones(1, 100, dtype=torch.bool)
    mask[0, -10:] = False
    src[0, -10:] = float("nan")
    fit = dg.fit_homographies(src, dst, mask, seed=0)
    assert fit.success.all() and not fit.inliers[0, -10:].any()


def test_half_precision_input_is_upcast():
    src, dst, truth, _ = make_problems(2, 200, seed=13)
    fit = dg.fit_homographies(src.half(), dst.half(), seed=0)
    assert fit.H.dtype == torch.float32 and fit.weights.dtype == torch.float32
    recall, precision = recall_precision(fit.inliers, truth)
    assert recall > 0.9 and precision > 0.97


def test_gradcheck_weighted_dlt():
    src, dst, _, _ = make_problems(1, 8, outliers=0.0, noise=0.5, seed=14)
    w = torch.rand(1, 8, dtype=torch.float64) + 0.5
    src.requires_grad_(True)
    dst.requires_grad_(True)
    w.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda s, d, ww: weighted_dlt(s, d, ww)[0], (src, dst, w))


@pytest.mark.parametrize("method", METHODS)
def test_fit_is_differentiable(method):
    src, dst, _, _ = make_problems(2, 60, outliers=0.2, noise=0.5, seed=15)
    src.requires_grad_(True)
    dst.requires_grad_(True)
    fit = dg.fit_homographies(src, dst, method=method, seed=0)
    (fit.H.sum() + fit.weights.sum()).backward()
    assert src.grad is not None and torch.isfinite(src.grad).all() and src.grad.abs().sum() > 0
    assert dst.grad is not None and torch.isfinite(dst.grad).all()


def test_agreement_with_opencv():
    cv2 = pytest.importorskip("cv2")
    src, dst, truth, _ = make_problems(100, 200, seed=16)
    flags = {"ransac": cv2.RANSAC, "lmeds": cv2.LMEDS, "magsac++": cv2.USAC_MAGSAC}
    for method, flag in flags.items():
        fit = dg.fit_homographies(src.float(), dst.float(), method=method, seed=0)
        ours, theirs = [], []
        for p in range(100):
            _, m = cv2.findHomography(src[p].numpy(), dst[p].numpy(), flag, 3.0, maxIters=2000, confidence=0.999)
            m = np.zeros(200, bool) if m is None else m[:, 0].astype(bool)
            theirs.append(recall_precision(torch.from_numpy(m), truth[p]))
            ours.append(recall_precision(fit.inliers[p], truth[p]))
        ours, theirs = np.array(ours).mean(0), np.array(theirs).mean(0)
        assert abs(ours[0] - theirs[0]) <= 0.01 or ours[0] > theirs[0], (method, ours, theirs)
        assert abs(ours[1] - theirs[1]) <= 0.01 or ours[1] > theirs[1], (method, ours, theirs)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("method", METHODS)
def test_cuda_matches_quality(method):
    src, dst, truth, _ = make_problems(16, 300, seed=17)
    fit = dg.fit_homographies(src.float().cuda(), dst.float().cuda(), method=method, seed=0)
    assert fit.H.device.type == "cuda" and fit.inliers.device.type == "cuda"
    recall, precision = recall_precision(fit.inliers.cpu(), truth)
    assert recall >= 0.97 and precision >= 0.99


@pytest.mark.parametrize("method", ["ransac", "magsac++"])
def test_pretest_keeps_quality_and_chunk_independence(method, monkeypatch):
    """The search's pre-test (hypotheses scored on all rows only if they do well on a fixed
    subset) finds models as good as scoring every hypothesis, whatever the chunking."""
    from depthguided_torch.core import homography_search

    src, dst, truth, _ = make_problems(6, 400, outliers=0.5, noise=1.0, seed=21)
    a = dg.fit_homographies(src.float(), dst.float(), method=method, seed=2)
    b = dg.fit_homographies(src.float(), dst.float(), method=method, seed=2, chunk_budget=400 * 5)
    assert torch.equal(a.inliers, b.inliers) and torch.equal(a.num_iterations, b.num_iterations)
    monkeypatch.setattr(homography_search, "_PRETEST_ROWS", 10**6)  # pre-test off: every hypothesis scored
    full = dg.fit_homographies(src.float(), dst.float(), method=method, seed=2)
    ra, pa = recall_precision(a.inliers, truth)
    rf, pf = recall_precision(full.inliers, truth)
    assert ra >= rf - 0.01 and pa >= pf - 0.01, (ra, pa, rf, pf)
    assert ra >= 0.97 and pa >= 0.99


def _mixed_problems():
    """Easy, hard, padded and tiny problems in one batch ``(6, 300)`` (several size blocks)."""
    K = 300
    parts = [make_problems(1, K, outliers=out, seed=30 + i)[:2] for i, out in enumerate((0.2, 0.85, 0.5, 0.6, 0.3, 0.4))]
    src = torch.cat([p[0] for p in parts]).float()
    dst = torch.cat([p[1] for p in parts]).float()
    mask = torch.ones(6, K, dtype=torch.bool)
    mask[2] = torch.rand(K, generator=torch.Generator().manual_seed(5)) < 0.6  # padded, scattered
    mask[3, 170:] = False  # padded, a prefix
    mask[4, 6:] = False  # tiny
    mask[5, 3:] = False  # too few rows
    return src, dst, mask


@pytest.mark.parametrize("method", METHODS)
def test_search_rounds_equal_one_hypothesis_at_a_time(method, monkeypatch):
    """The search's planned rounds (groups of problems evaluated past their stop, the stop
    emulated on the device) give bit-identical results to a search that evaluates one hypothesis
    per round for every problem that has not stopped (a sequential loop), and to slices of a
    few hypotheses."""
    from depthguided_torch.core import homography_search

    src, dst, mask = _mixed_problems()
    kw = {"method": method, "seed": 4, "max_iters": 300}
    planned = dg.fit_homographies(src, dst, mask, **kw)
    sliced = dg.fit_homographies(src, dst, mask, chunk_budget=3 * 300, **kw)
    monkeypatch.setattr(homography_search, "_round_caps", lambda method, lmeds_iters, max_iters: list(range(1, max_iters + 1)))
    monkeypatch.setattr(homography_search, "_MIN_GROUP", 1)
    sequential = dg.fit_homographies(src, dst, mask, **kw)
    assert sequential.num_iterations[1] > 64  # the hard problem needs several rounds
    for other in (sliced, sequential):
        for name in ("H", "inliers", "weights", "num_inliers", "success", "num_iterations"):
            assert torch.equal(getattr(planned, name), getattr(other, name)), name


def test_min_inlier_ratio_bounds_the_search_and_keeps_dominant_models():
    """``min_inlier_ratio`` (COLMAP's): the stop counts the best model's inliers as at least this
    share of the rows, so a problem draws at most the hypotheses that find a model of that ratio
    with ``confidence``. 0 is the default (the same result); a model with more inliers than the
    floor is found as before; a per-problem tensor applies per problem."""
    import math

    src, dst, _, _ = make_problems(3, 300, outliers=0.85, seed=11)  # 15 % inliers: the search runs long
    s, d = src.float(), dst.float()
    base = dg.fit_homographies(s, d, method="ransac", seed=0)
    same = dg.fit_homographies(s, d, method="ransac", seed=0, min_inlier_ratio=0.0)
    assert torch.equal(base.inliers, same.inliers) and torch.equal(base.num_iterations, same.num_iterations)
    assert (base.num_iterations > 500).all()
    bound = math.ceil(math.log(1 - 0.999) / math.log(1 - 0.5**4))  # hypotheses for a ratio of 0.5
    capped = dg.fit_homographies(s, d, method="ransac", seed=0, min_inlier_ratio=0.5)
    assert (capped.num_iterations <= bound).all() and (capped.num_iterations < base.num_iterations).all()
    per = dg.fit_homographies(s, d, method="ransac", seed=0, min_inlier_ratio=torch.tensor([0.0, 0.5, 0.0]))
    assert torch.equal(per.num_iterations[[0, 2]], base.num_iterations[[0, 2]]) and per.num_iterations[1] <= bound
    assert torch.equal(per.inliers[[0, 2]], base.inliers[[0, 2]])
    # a tensor is clamped to [0, 1] on the device (NaN counts as 0): no host sync to check it
    odd = dg.fit_homographies(s, d, method="ransac", seed=0, min_inlier_ratio=torch.tensor([float("nan"), 7.0, -1.0]))
    assert odd.num_iterations[0] == base.num_iterations[0] and odd.num_iterations[1] == 1
    assert odd.num_iterations[2] == base.num_iterations[2]
    # a dominant model (60 % inliers) is found with the floor as without it
    src, dst, _, _ = make_problems(4, 300, outliers=0.4, seed=12)
    for method in ("ransac", "magsac++"):
        a = dg.fit_homographies(src.float(), dst.float(), method=method, seed=0)
        b = dg.fit_homographies(src.float(), dst.float(), method=method, seed=0, min_inlier_ratio=0.3)
        assert torch.equal(a.inliers, b.inliers)


@pytest.mark.parametrize("value", [-0.1, 1.5, float("nan"), True, "0.5", torch.zeros(2), torch.zeros(3, 1)])
def test_min_inlier_ratio_bad_values_name_it(value):
    src, dst, _, _ = make_problems(3, 50, seed=1)
    with pytest.raises(dg.InvalidInputError, match="min_inlier_ratio"):
        dg.fit_homographies(src.float(), dst.float(), min_inlier_ratio=value)


@pytest.mark.parametrize("method", ("ransac", "magsac++"))
def test_refinement_steps_gathered_or_gated_give_the_same_fit(method, monkeypatch):
    """A refinement step that only some problems take runs on them gathered or, when they are
    most of the batch, on every problem with the others' updates dropped: the same fits, bit
    for bit (the test sees steps that some but not all problems take)."""
    from depthguided_torch.core import homography_refinement

    src, dst, _, _ = make_problems(48, 200, outliers=0.5, noise=2.0, seed=17)
    s, d = src.float(), dst.float()
    partial = []
    view = homography_refinement._LiveView

    class Spy(view):
        def __init__(self, system, live):
            super().__init__(system, live)
            if live is not None and 0 < live.numel() < system.mask.shape[0]:
                partial.append(live.numel())

    monkeypatch.setattr(homography_refinement, "_LiveView", Spy)
    fits = []
    for share in (0.0, 2.0):  # never gather, always gather
        monkeypatch.setattr(homography_refinement, "_GATHER_BELOW", share)
        fits.append(dg.fit_homographies(s, d, method=method, seed=2))
    assert partial
    for name in ("H", "inliers", "weights", "num_inliers", "success", "num_iterations"):
        assert torch.equal(getattr(fits[0], name), getattr(fits[1], name)), name


def test_checkpoint_stop_keeps_the_best_of_the_hypotheses_drawn():
    """A problem stopped at a checkpoint (its bound lowered by the re-fitted best's inlier count)
    ends with the best of the hypotheses it drew: the same fit as a search limited to them;
    without the checkpoints it would have drawn more."""
    from depthguided_torch.core import homography_search

    src, dst, truth, _ = make_problems(24, 200, outliers=0.45, noise=1.0, seed=41)
    s, d = src.float(), dst.float()
    for method in ("ransac", "magsac++"):
        fit = dg.fit_homographies(s, d, method=method, seed=1)
        at_checkpoint = fit.num_iterations == homography_search._FIRST_CHUNK
        limited = dg.fit_homographies(s, d, method=method, seed=1, max_iters=homography_search._FIRST_CHUNK)
        assert at_checkpoint.any()
        for name in ("H", "inliers", "weights"):
            assert torch.equal(getattr(fit, name)[at_checkpoint], getattr(limited, name)[at_checkpoint]), name
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(homography_search, "_checkpoints", lambda method, max_iters: frozenset())
            without = dg.fit_homographies(s, d, method=method, seed=1)
        assert (without.num_iterations[at_checkpoint] >= fit.num_iterations[at_checkpoint]).all()
        assert (without.num_iterations > fit.num_iterations).any()
        assert without.num_iterations.sum() > fit.num_iterations.sum()
        r, p = recall_precision(fit.inliers, truth)
        rw, pw = recall_precision(without.inliers, truth)
        assert r >= rw - 0.005 and p >= pw - 0.005, (r, p, rw, pw)


def test_smallest_eigenvector_matches_eigh():
    """The DLT's inverse iteration from a nearby start gives eigh's eigenvector of the smallest
    eigenvalue (up to sign), also for an exactly singular normal matrix."""
    from depthguided_torch.core.homography_refinement import (
        _smallest_eigenvector,
        _with_shift,
    )

    g = torch.Generator().manual_seed(3)
    A = torch.randn(32, 9, 40, generator=g, dtype=torch.float64)
    v = torch.randn(32, 9, 1, generator=g, dtype=torch.float64)
    v = v / v.norm(dim=1, keepdim=True)
    A = A - v @ (v.transpose(1, 2) @ A)  # v spans the null space
    noisy = A + 1e-3 * torch.randn(A.shape, generator=g, dtype=torch.float64)
    for M in (A @ A.transpose(1, 2), noisy @ noisy.transpose(1, 2)):
        start = v[..., 0] + 0.05 * torch.randn(32, 9, generator=g, dtype=torch.float64)
        got = _smallest_eigenvector(_with_shift(M), start)
        ref = torch.linalg.eigh(M).eigenvectors[..., 0]
        ref = ref * torch.sign((ref * got).sum(-1, keepdim=True))
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, ref, rtol=0, atol=1e-9)


def test_system_dlt_matches_eigh_of_the_normal_matrix():
    """The refinement's DLT (normal matrix from the distinct entries of q q^T, the inverse
    iteration's shift folded into its map) gives the eigenvector of the smallest eigenvalue of
    the plain DLT normal matrix ``sum_k w_k (a_k a_k^T + b_k b_k^T)`` (eigh), padding excluded."""
    from depthguided_torch.core.homography_refinement import DLTSystem

    src, dst, _, _ = make_problems(16, 120, outliers=0.0, noise=1.0, seed=21)
    mask = torch.rand(16, 120, generator=torch.Generator().manual_seed(2)) < 0.7
    w = torch.rand(16, 120, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * mask
    system = DLTSystem(src, dst, mask)
    q = torch.cat([system.s, torch.ones_like(system.s[..., :1])], -1)  # (P, K, 3)
    zero = torch.zeros_like(q)
    a = torch.cat([-q, zero, system.d[..., :1] * q], -1)
    b = torch.cat([zero, -q, system.d[..., 1:] * q], -1)
    M = (a.transpose(1, 2) * w[:, None]) @ a + (b.transpose(1, 2) * w[:, None]) @ b
    ref = torch.linalg.eigh(M).eigenvectors[..., 0]
    start = system.minimal(torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :4], mask.sum(-1) >= 4)[0]
    Hn, ok = system.dlt(w, start)
    got = Hn.reshape(16, 9)
    assert ok.all()
    torch.testing.assert_close(got, ref * torch.sign((ref * got).sum(-1, keepdim=True)), rtol=0, atol=1e-9)


def test_magsac_terms_equal_loss_and_weight():
    """The refinement's one-pass MAGSAC++ terms: magsac_weight's weights exactly, magsac_loss's
    summed loss up to rounding, padding excluded."""
    from depthguided_torch.core.homography_refinement import DLTSystem, _magsac_terms
    from depthguided_torch.core.magsac import magsac_loss, magsac_weight

    g = torch.Generator().manual_seed(4)
    src = torch.rand(3, 50, 2, generator=g, dtype=torch.float64) * 100
    mask = torch.rand(3, 50, generator=g) < 0.8
    system = DLTSystem(src, src, mask)
    err2 = torch.rand(3, 50, generator=g, dtype=torch.float64) * 300  # beyond 3.64 * 3 px too
    sigma = torch.full((3, 1), 3.0, dtype=torch.float64)
    loss, weight = _magsac_terms(system, err2, sigma)
    assert torch.equal(weight, magsac_weight(err2, sigma) * mask)
    expected = torch.where(mask, magsac_loss(err2, sigma), 0.0).sum(-1)
    torch.testing.assert_close(loss, expected, rtol=1e-12, atol=0)


@pytest.mark.parametrize("method", ["ransac", "magsac++"])
def test_score_tiers_do_not_change_results(method, monkeypatch):
    """Scoring a slice's problems in two tiers (by how many hypotheses each kept) gives the
    same fits as padding every problem to the largest count."""
    from depthguided_torch.core import homography_search

    src, dst, mask = _mixed_problems()
    monkeypatch.setattr(homography_search, "_GROUP_OVERHEAD", 0)  # split wherever it saves anything
    tiers = dg.fit_homographies(src, dst, mask, method=method, seed=5)
    monkeypatch.setattr(homography_search, "_GROUP_OVERHEAD", 2**62)  # never split
    one = dg.fit_homographies(src, dst, mask, method=method, seed=5)
    for name in ("H", "inliers", "weights", "num_iterations"):
        assert torch.equal(getattr(tiers, name), getattr(one, name)), name
