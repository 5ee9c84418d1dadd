"""The speed-ups of issue 13 compute the same numbers as the straightforward forms they replace:
the 8-point sampler's skip of taken rows, the tie order of the kNN selection, the kNN's
axis-by-axis distances, the local fits' medians and merged normal equations, and the
cache-sized slices of the fundamental-matrix scoring and of the local fits."""

import pytest
import torch

from depthguided_torch.core import consistency, epipolar
from depthguided_torch.core.consistency import (
    _affine_fit,
    _lower_median,
    kept_median,
    local_affine_residuals,
)
from depthguided_torch.core.neighbours import _BIG, _select_k, _sq_dist, _sq_dist_rows
from depthguided_torch.core.sampling import (
    _M32,
    _hash32,
    _hash32_int,
    _sampler_constants,
    sample_indices,
)


def reference_samples(seed, n, first, count, m, salt):
    """The sampler as a plain skip loop: pick k is the r_k-th row not taken yet."""
    base = _hash32(_hash32(torch.full_like(n, seed & _M32) ^ salt) ^ (n & _M32))
    hg, salts, ks = _sampler_constants(first, count, m, n.device)
    draws = _hash32(_hash32(base[:, None] ^ hg[None, :])[..., None] ^ salts)
    r = (draws * (n[:, None, None] - ks)) >> 32
    out = torch.empty_like(r)
    for p in range(r.shape[0]):
        for c in range(r.shape[1]):
            taken = []
            for j in range(m):
                x = int(r[p, c, j])
                for t in sorted(taken):
                    x += x >= t
                taken.append(x)
                out[p, c, j] = x
    return out


def test_eight_point_sampler_equals_the_skip_loop():
    n = torch.tensor([8, 9, 13, 100, 4097])
    got = sample_indices(5, n, 64, 40, m=8, salt=0x68E31DA4)
    assert torch.equal(got, reference_samples(5, n, 64, 40, 8, 0x68E31DA4))
    assert all(len(set(row)) == 8 for row in got.reshape(-1, 8).tolist())
    assert bool((got < n[:, None, None]).all())


def test_hash_equals_exact_integer_arithmetic():
    """The tensor hash (int64 products that wrap) equals the hash in exact integers."""
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.randint(0, 2**32, (2000,), generator=g), torch.tensor([0, 1, 2**31, 2**32 - 1, 2**32 - 2])])
    assert _hash32(x).tolist() == [_hash32_int(v) for v in x.tolist()]
    assert _hash32(x[:, None] ^ 0x85EBCA6B).flatten().tolist() == [_hash32_int(v ^ 0x85EBCA6B) for v in x.tolist()]


def test_select_k_orders_ties_by_index():
    g = torch.Generator().manual_seed(0)
    Q, M, k = 300, 40, 12
    d2 = torch.randint(0, 6, (Q, M), generator=g).double()  # many ties
    d2[:, -5:] = float("inf")
    cand = torch.stack([torch.randperm(200, generator=g)[:M] for _ in range(Q)])
    cand[:10, -5:] = _BIG
    idx, val = _select_k(d2, cand, k)
    # the definition: lexicographic (distance, index)
    by_idx = torch.argsort(cand, dim=1)
    ref = torch.sort(d2.gather(1, by_idx), dim=1, stable=True)
    assert torch.equal(val, ref.values[:, :k])
    assert torch.equal(idx, cand.gather(1, by_idx).gather(1, ref.indices[:, :k]))


def _scene(B=3, N=600, seed=0, outliers=0.3):
    g = torch.Generator().manual_seed(seed)
    k0 = torch.rand(B, N, 2, generator=g, dtype=torch.float64) * 600
    d = torch.rand(B, N, 1, generator=g, dtype=torch.float64) * 50
    k1 = k0 * 1.02 + 5.0 + 30.0 / (d + 10) + torch.randn(B, N, 2, generator=g, dtype=torch.float64)
    wrong = torch.rand(B, N, generator=g) < outliers
    k1 = torch.where(wrong[..., None], torch.rand(B, N, 2, generator=g, dtype=torch.float64) * 600, k1)
    mask = torch.rand(B, N, generator=g) < 0.9
    return k0, k1, d, mask


def test_sliced_local_fits_equal_one_pass(monkeypatch):
    k0, k1, d, mask = _scene()
    feats = torch.cat([k0, 5 * d], -1)
    whole = local_affine_residuals(k0, k1, mask, feats, k=12, regress_on=torch.cat([k0, d], -1), queries=mask, compare_plain=True)
    monkeypatch.setattr(consistency, "_LOCAL_ELEMENTS", 12 * 37)  # many slices, the last one partial
    sliced = local_affine_residuals(k0, k1, mask, feats, k=12, regress_on=torch.cat([k0, d], -1), queries=mask, compare_plain=True)
    for a, b in zip(whole, sliced):
        assert torch.equal(a, b)


def test_compare_plain_equals_a_plain_fit_on_the_same_neighbours():
    """``compare_plain=True`` gives exactly the ``err`` of a separate plain affine fit on the
    same neighbourhoods, and leaves the depth model's fields as without it."""
    k0, k1, d, mask = _scene(seed=1)
    feats = torch.cat([k0, 5 * d], -1)
    xyd = torch.cat([k0, d], -1)
    both = local_affine_residuals(k0, k1, mask, feats, k=12, regress_on=xyd, queries=mask, compare_plain=True)
    alone = local_affine_residuals(k0, k1, mask, feats, k=12, regress_on=xyd, queries=mask)
    plain = local_affine_residuals(k0, k1, mask, feats, neighbours=both.neighbours, queries=mask)
    assert alone.plain_err is None
    assert torch.equal(both.plain_err, plain.err)
    assert not torch.equal(both.plain_err[mask], both.err[mask])  # the depth term changes the fit
    for name in ("err", "spread", "enough", "radius", "neighbours", "err_sq"):
        assert torch.equal(getattr(both, name), getattr(alone, name)), name


def test_compare_plain_on_a_subset_of_the_queries(monkeypatch):
    """A ``(B, N)`` ``compare_plain`` fits the plain model on those queries only: their
    ``plain_err`` equals the full comparison's (also across slices), ``inf`` elsewhere, and the
    depth model's fields stay as without it."""
    k0, k1, d, mask = _scene(seed=2)
    feats, xyd = torch.cat([k0, 5 * d], -1), torch.cat([k0, d], -1)
    some = mask & (torch.arange(mask.shape[1]) % 3 == 1)
    some[1] = False  # a problem with none compared
    monkeypatch.setattr(consistency, "_LOCAL_ELEMENTS", 12 * 37)
    full = local_affine_residuals(k0, k1, mask, feats, k=12, regress_on=xyd, queries=mask, compare_plain=True)
    part = local_affine_residuals(k0, k1, mask, feats, k=12, regress_on=xyd, queries=mask, compare_plain=some)
    assert torch.equal(part.plain_err[some], full.plain_err[some])
    assert torch.isinf(part.plain_err[~some]).all() and torch.isfinite(part.plain_err[some]).all()
    for name in ("err", "spread", "enough", "radius", "neighbours", "err_sq"):
        assert torch.equal(getattr(part, name), getattr(full, name)), name
    nothing = local_affine_residuals(k0, k1, mask, feats, k=12, regress_on=xyd, queries=mask, compare_plain=torch.zeros_like(mask))
    assert nothing.plain_err.shape == mask.shape and torch.isinf(nothing.plain_err).all()


def test_evenly_spaced_sample_keeps_small_rows_whole():
    from depthguided_torch.core.epipolar_local import _evenly_spaced

    where = torch.zeros(3, 50, dtype=torch.bool)
    where[0, ::2] = True  # 25
    where[1, :] = True  # 50
    got = _evenly_spaced(where, 25)
    assert torch.equal(got[0], where[0]) and not got[2].any()
    assert got[1].sum() == 25 and torch.equal(got[1].nonzero().flatten(), torch.arange(0, 50, 2))
    assert (got <= where).all() and (_evenly_spaced(where, 7).sum(-1) <= 7).all()


@pytest.mark.parametrize("N", [400, 1200])  # 1200: preemptive scoring, several problems a slice by default
def test_sliced_fundamental_scoring_equals_one_pass(monkeypatch, N):
    assert epipolar._scored_per_problem(64, N, 64) == (64 * N if N <= 512 else 64 * 256 + 4 * N)
    k0, k1, _, mask = _scene(B=5, N=N, seed=1)
    whole = epipolar.fit_fundamentals(k0.float(), k1.float(), mask, threshold=1.5, seed=3)
    monkeypatch.setattr(epipolar, "SCORE_ELEMENTS", 1)  # one problem per slice
    sliced = epipolar.fit_fundamentals(k0.float(), k1.float(), mask, threshold=1.5, seed=3)
    assert bool(whole.success.any())
    for a, b in ((whole.F, sliced.F), (whole.inliers, sliced.inliers), (whole.success, sliced.success)):
        assert torch.equal(a, b)


def test_planar_minimal_solver_equals_solve_minimal():
    """The search's planar minimal solver gives solve_minimal's H and good, bit for bit."""
    from depthguided_torch.core.geometry import solve_minimal, solve_minimal_planar

    g = torch.Generator().manual_seed(0)
    for dtype in (torch.float32, torch.float64):
        s = torch.randn(16, 300, 4, 2, generator=g, dtype=dtype) * 2
        d = s * 1.5 + torch.randn(16, 300, 4, 2, generator=g, dtype=dtype) * 0.5
        s[0, 0, 2] = s[0, 0, 1]  # degenerate: two equal points
        d[1, 0, 3] = (d[1, 0, 0] + d[1, 0, 1]) / 2  # collinear
        H, good = solve_minimal(s, d)
        Hp, goodp = solve_minimal_planar(torch.stack([s, d]).movedim((1, 2), (-2, -1)).contiguous())
        assert torch.equal(H, Hp) and torch.equal(good, goodp)
        assert not good[0, 0] and not good[1, 0] and good.float().mean() > 0.3


def test_sq_dist_rows_equals_sq_dist_of_gathered_rows():
    g = torch.Generator().manual_seed(3)
    for D in (2, 3):
        points = torch.rand(3, 50, D, generator=g, dtype=torch.float64) * 1000
        qb = torch.randint(0, 3, (40,), generator=g)
        qi = torch.randint(0, 50, (40,), generator=g)
        rows = torch.randint(0, 50, (40, 7), generator=g)
        ref = _sq_dist(points[qb, qi][:, None, :], points[qb[:, None], rows])
        assert torch.equal(_sq_dist_rows(points, qb, qi, rows), ref)


def test_lower_median_equals_median():
    g = torch.Generator().manual_seed(4)
    for k in (1, 2, 5, 12):
        v = torch.rand(200, k, generator=g, dtype=torch.float64).round(decimals=1)  # ties
        v[torch.rand(200, k, generator=g) < 0.3] = float("inf")
        v[:3, 0] = float("nan")
        ref = v.median(-1).values
        out = _lower_median(v)
        assert torch.equal(torch.isnan(out), torch.isnan(ref))
        assert torch.equal(out[~torch.isnan(ref)], ref[~torch.isnan(ref)])


def test_merged_normal_equations_equal_the_two_products():
    """One product ``A^T W [A | y]`` gives the same fit as ``A^T W A`` and ``A^T W y`` apart."""
    g = torch.Generator().manual_seed(5)
    x = torch.randn(300, 12, 3, generator=g, dtype=torch.float64) * 20
    y = torch.randn(300, 12, 2, generator=g, dtype=torch.float64) * 20
    w = (torch.rand(300, 12, generator=g) > 0.2).double()
    A = torch.cat([x, torch.ones_like(x[..., :1])], -1)
    Aw = (A * w[..., None]).transpose(-1, -2)
    M = Aw @ A + torch.diag(torch.tensor([1.0, 1.0, 1.0, 1e-9], dtype=torch.float64))
    assert torch.equal(_affine_fit(A, torch.cat([A, y], -1), w), torch.linalg.solve(M, Aw @ y))


def test_kept_median_equals_nanmedian():
    g = torch.Generator().manual_seed(6)
    res = torch.rand(300, 12, generator=g, dtype=torch.float64).round(decimals=1)  # ties
    res[:5] = float("inf")  # kept infinite residuals (nan_to_num makes them finite, as before)
    w = (torch.rand(300, 12, generator=g) > 0.5).double()
    w[5:10] = 0.0  # nothing kept: 0
    ref = torch.nan_to_num(torch.where(w > 0, res, torch.full_like(res, float("nan"))).nanmedian(-1).values, 0.0)
    assert torch.equal(kept_median(res, w), ref)


def test_fundamental_fit_of_a_problem_does_not_depend_on_its_batch():
    """A problem of 300 rows (scored on every row) batched with one of 590 (prescored) gets the
    result it gets alone: in their block, 590 wide, the small one is prescored on all its rows
    (with 256 of them, as before, this scene's 300-row problem got another F)."""
    assert [(ids.tolist(), w, mixed) for ids, w, mixed in epipolar._plan_blocks(torch.tensor([300, 590, 1100]))] == [([0, 1], 590, True), ([2], 1100, False)]
    k0, k1, _, _ = _scene(B=2, N=590, seed=23, outliers=0.8)
    mask = torch.ones(2, 590, dtype=torch.bool)
    mask[0, 300:] = False
    both = epipolar.fit_fundamentals(k0.float(), k1.float(), mask, threshold=1.5, seed=2)
    for p, n in ((0, 300), (1, 590)):
        alone = epipolar.fit_fundamentals(k0[p:p + 1, :n].float(), k1[p:p + 1, :n].float(), threshold=1.5, seed=2)
        assert torch.equal(alone.F[0], both.F[p]) and torch.equal(alone.inliers[0], both.inliers[p, :n])
        assert torch.equal(alone.success[0], both.success[p])
