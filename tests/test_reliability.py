"""Reliability (issue 7): bad inputs, degenerate geometry, determinism and scale smoke tests.

Every test here backs one or more rows of the table in ``docs/reliability.md``. Tests named
``test_bug_*`` pin down defects found while writing this file (a non-typed error escaping, or a
silently wrong answer); they fail until the library fix proposed in the report is applied.
Rows already covered by other test files (test_robust.py, test_filter.py, test_cli.py,
test_depth_io.py, test_depth_sources.py) are referenced from the table, not repeated here.
"""

from __future__ import annotations

import functools
import types

import numpy as np
import pytest
import torch
from homography_cases import make_problems
from scenes import two_plane_scene

import depthguided_torch as dg
from depthguided_torch.cli import main
from depthguided_torch.core import filter as filter_mod
from depthguided_torch.core.geometry import project
from depthguided_torch.depth.files import DepthFileError, load_depth, save_depth

METHODS = list(dg.METHODS)
IIE = dg.InvalidInputError


# ----------------------------------------------------------------------------- helpers
def check_fit(fit, P, K, mask=None, max_iters=None):
    """The structural contract of a HomographyFit for P problems of K rows."""
    mask = torch.ones(P, K, dtype=torch.bool) if mask is None else mask
    assert fit.H.shape == (P, 3, 3) and bool(torch.isfinite(fit.H).all())
    assert fit.inliers.shape == (P, K) and fit.inliers.dtype == torch.bool
    assert fit.weights.shape == (P, K) and bool(torch.isfinite(fit.weights).all())
    assert bool(((fit.weights >= 0) & (fit.weights <= 1)).all())
    assert not bool((fit.inliers & ~mask).any()), "inlier on padding"
    assert not bool((fit.weights[~mask] != 0).any()), "weight on padding"
    assert fit.success.shape == (P,) and fit.num_inliers.shape == (P,)
    assert torch.equal(fit.num_inliers, fit.inliers.sum(-1))
    assert not bool(fit.inliers[~fit.success].any())
    assert torch.equal(fit.H[~fit.success], torch.eye(3, dtype=fit.H.dtype).expand(int((~fit.success).sum()), 3, 3))
    assert not bool(fit.success[mask.sum(-1) < 4].any()), "success with fewer than 4 real rows"
    if max_iters is not None:
        assert bool((fit.num_iterations <= max_iters).all())


def check_filter(out, B, N, mask=None, unbatched=False):
    """The structural contract of a FilterResult."""
    lead = (N,) if unbatched else (B, N)
    mask = torch.ones(lead, dtype=torch.bool) if mask is None else mask
    for t in (out.inliers, out.inliers0, out.inliers1):
        assert t.shape == lead and t.dtype == torch.bool
        assert not bool((t & ~mask).any())
    assert torch.equal(out.inliers, out.inliers0 & out.inliers1)
    w = out.weights.detach()
    assert w.shape == lead and bool(torch.isfinite(w).all()) and bool(((w >= 0) & (w <= 1)).all())
    assert not bool((w[~mask] != 0).any())
    nc = out.num_clusters.reshape(-1, 2)
    for i, labels in enumerate((out.labels0, out.labels1)):
        lab = labels.reshape(B, N)
        m = mask.reshape(B, N)
        assert labels.shape == lead
        assert bool((lab[~m] == -1).all()) and bool((lab[m] >= 0).all())
        assert bool((lab < nc[:, i : i + 1]).all())
    P = out.cluster_ids.shape[0]
    assert out.homographies.shape == (P, 3, 3) and bool(torch.isfinite(out.homographies).all())
    assert out.cluster_success.shape == (P,)


def typed_or_result(fn):
    """Run ``fn``: a typed InvalidInputError is fine (returns None); anything else propagates."""
    try:
        return fn()
    except IIE:
        return None


# =============================================================================== fit_homographies
SRC = torch.rand(2, 30, 2, generator=torch.Generator().manual_seed(0)) * 500
DST = SRC * 1.01 + 3.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"threshold": float("nan")}, "threshold"),
        ({"threshold": float("inf")}, "threshold"),
        ({"threshold": True}, "threshold"),
        ({"threshold": "3"}, "threshold"),
        ({"threshold": torch.tensor(3.0)}, "threshold"),
        ({"confidence": 0.0}, "confidence"),
        ({"confidence": float("nan")}, "confidence"),
        ({"confidence": True}, "confidence"),
        ({"max_iters": 10.0}, "max_iters"),
        ({"max_iters": True}, "max_iters"),
        ({"max_iters": -1}, "max_iters"),
        ({"chunk_budget": 0}, "chunk_budget"),
        ({"chunk_budget": 1e6}, "chunk_budget"),
        ({"chunk_budget": -5}, "chunk_budget"),
        ({"seed": "0"}, "seed"),
        ({"seed": True}, "seed"),
        ({"method": None}, "method"),
        ({"method": "RANSAC"}, "method"),
    ],
)
def test_fit_bad_options(kwargs, match):
    with pytest.raises(IIE, match=match):
        dg.fit_homographies(SRC, DST, **kwargs)


@pytest.mark.parametrize(
    "src, dst, mask, match",
    [
        (SRC.to(torch.complex64), DST.to(torch.complex64), None, "floating-point"),
        (SRC > 0, DST > 0, None, "floating-point"),
        (SRC[0, :, 0], DST[0, :, 0], None, r"shape \(P, K, 2\)"),
        (SRC[None], DST[None], None, r"shape \(P, K, 2\)"),
        (SRC.numpy(), DST, None, "torch.Tensor"),
        (SRC, DST, [[True] * 30] * 2, "mask must be a bool tensor"),
        (SRC, DST, torch.ones(2, 30, dtype=torch.uint8), "mask must be a bool tensor"),
        (SRC, DST, torch.ones(30, dtype=torch.bool), "mask must be a bool tensor"),
    ],
)
def test_fit_bad_tensors(src, dst, mask, match):
    with pytest.raises(IIE, match=match):
        dg.fit_homographies(src, dst, mask)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("which", ["src", "dst"])
@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
def test_fit_nonfinite_real_row_is_typed_error_padding_is_ignored(value, which, dtype):
    src, dst = SRC.to(dtype).clone(), DST.to(dtype).clone()
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[1, -5:] = False
    bad = src if which == "src" else dst
    bad[1, -1, 1] = value  # padding: ignored
    fit = dg.fit_homographies(src, dst, mask, seed=0)
    check_fit(fit, 2, 30, mask)
    assert fit.success.all()
    bad[0, 7, 0] = value  # a real row
    with pytest.raises(IIE, match="finite"):
        dg.fit_homographies(src, dst, mask, seed=0)


def test_fit_float16_overflowing_coordinates_are_typed_error():
    """Finite float32 coordinates above 65504 become inf in float16: the caller's cast, reported as such."""
    with pytest.raises(IIE, match="finite"):
        dg.fit_homographies((SRC * 200).half(), (DST * 200).half())


@pytest.mark.parametrize("method", METHODS)
def test_fit_empty_and_too_small_problems_are_defined(method):
    for P, K in ((0, 0), (0, 7), (3, 0), (3, 1), (3, 3)):
        fit = dg.fit_homographies(torch.zeros(P, K, 2), torch.zeros(P, K, 2), method=method, seed=0)
        check_fit(fit, P, K)
        assert not fit.success.any()
    mask = torch.zeros(2, 30, dtype=torch.bool)
    mask[0, :3] = True  # 3 real rows; problem 1 is all padding
    fit = dg.fit_homographies(SRC, DST, mask, method=method, seed=0)
    check_fit(fit, 2, 30, mask)
    assert not fit.success.any() and (fit.weights == 0).all()


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scale", [1e-6, 1e-3, 1.0, 1e3, 1e5, 1e7])
def test_fit_scale_range_1e_minus6_to_1e7(method, dtype, scale):
    """Noise-free problems with coordinate extents from 1e-6 to 1e7 px: every row is an inlier at 3 px."""
    src, dst, _, _ = make_problems(2, 40, outliers=0.0, noise=0.0, seed=3)
    src, dst = (src / 800 * scale).to(dtype), (dst / 800 * scale).to(dtype)
    fit = dg.fit_homographies(src, dst, method=method, seed=0)
    check_fit(fit, 2, 40)
    assert fit.success.all()
    assert fit.inliers.float().mean() >= (0.95 if method == "lmeds" else 1.0)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("offset", [2e4, 1e5])
def test_fit_far_from_origin_float32(method, offset):
    """An 800x600 px window placed far from the origin (the corner of a 20000x20000 image, or a mosaic)."""
    src, dst, truth, _ = make_problems(4, 300, outliers=0.3, noise=0.5, seed=4)
    fit = dg.fit_homographies((src + offset).float(), (dst + offset).float(), method=method, seed=0)
    check_fit(fit, 4, 300)
    assert fit.success.all()
    assert (fit.inliers & truth).sum() / truth.sum() > 0.97


@pytest.mark.parametrize("method", ["ransac", "magsac++"])
def test_bug_fit_float32_one_million_px_from_origin(method):
    """BUG robust.py (refinement/final scoring): float32 problems 1e6 px from the origin (0.06 px
    resolution, 0.5 px noise, 3 px threshold) fail (success False, recall ~0.3) although the search in
    normalised coordinates found the model: H in pixel units is kept and evaluated in float32. The
    same problems in float64 are solved exactly."""
    src, dst, truth, _ = make_problems(8, 300, outliers=0.3, noise=0.5, seed=4)
    fit = dg.fit_homographies((src + 1e6).float(), (dst + 1e6).float(), method=method, seed=0)
    check_fit(fit, 8, 300)
    assert fit.success.all()
    assert (fit.inliers & truth).sum() / truth.sum() > 0.97


@pytest.mark.parametrize("method", METHODS)
def test_fit_duplicates_and_clustered_rows(method):
    """Half the rows are copies of one correspondence, the rest a tight 1 px blob plus a spread."""
    g = torch.Generator().manual_seed(5)
    src = torch.cat([torch.full((50, 2), 100.0), torch.rand(30, 2, generator=g) + 300, torch.rand(20, 2, generator=g) * 600])[None]
    H = torch.tensor([[1.0, 0.05, 4.0], [-0.02, 0.98, -7.0], [1e-5, 0.0, 1.0]])
    dst = project(H[None], src)
    fit = dg.fit_homographies(src, dst, method=method, seed=0)
    check_fit(fit, 1, 100)
    assert fit.success.all() and fit.inliers.float().mean() > 0.95


def test_bug_fit_huge_threshold_is_not_an_untyped_error():
    """BUG robust.py:418/487: ``float(threshold) ** 2`` overflows (OverflowError for 1e200, RuntimeError
    'value cannot be converted to type float' for 1e30 in float32). A finite threshold must either be
    refused with InvalidInputError or mean 'everything is an inlier'."""
    for method in METHODS:
        for thr in (1e30, 1e200):
            fit = typed_or_result(lambda method=method, thr=thr: dg.fit_homographies(SRC, DST, method=method, threshold=thr, seed=0))
            if fit is not None:
                check_fit(fit, 2, 30)
                assert fit.inliers.all(), (method, thr)


def test_bug_fit_huge_max_iters_is_not_an_untyped_error():
    """BUG robust.py:384: ``min(max_iters, tensor)`` raises OverflowError for max_iters >= 2**63."""
    fit = typed_or_result(lambda: dg.fit_homographies(SRC, DST, max_iters=2**70, seed=0))
    if fit is not None:
        check_fit(fit, 2, 30)


@pytest.mark.parametrize("dtype, scale", [(torch.float32, 1e20), (torch.float32, 1e30), (torch.float64, 1e160)])
def test_bug_magsac_extreme_scale_is_not_an_index_error(dtype, scale):
    """BUG robust.py:255-257 (_score_chunk): when ``threshold / extent`` underflows (sigma_n^2 -> 0),
    the look-up position is ``0 * inf = nan`` and ``torch.take`` raises IndexError."""
    fit = typed_or_result(lambda: dg.fit_homographies((SRC * scale).to(dtype), (DST * scale).to(dtype), method="magsac++", seed=0))
    if fit is not None:
        check_fit(fit, 2, 30)


@pytest.mark.parametrize("method", ["ransac", "lmeds"])
def test_bug_float64_coordinates_beyond_1e152_are_not_a_linalg_error(method):
    """BUG geometry.py:weighted_dlt: squared coordinates overflow float64, ``0 * inf`` puts NaN in the
    normal matrix and ``torch.linalg.eigh`` raises torch._C._LinAlgError (a RuntimeError)."""
    fit = typed_or_result(lambda: dg.fit_homographies(SRC.double() * 1e160, DST.double() * 1e160, method=method, seed=0))
    if fit is not None:
        check_fit(fit, 2, 30)


# =============================================================================== determinism: engine
@pytest.mark.parametrize("method", METHODS)
def test_fit_masks_independent_of_batch_composition_and_chunk_budget(method):
    g = torch.Generator().manual_seed(6)
    sizes = [9, 40, 150, 8, 64]
    src, dst, _, _ = make_problems(len(sizes), 150, seed=7)
    src, dst = src.float(), dst.float()
    mask = torch.arange(150)[None] < torch.tensor(sizes)[:, None]
    ref = dg.fit_homographies(src, dst, mask, method=method, seed=3)
    check_fit(ref, len(sizes), 150, mask)
    again = dg.fit_homographies(src, dst, mask, method=method, seed=3)
    assert torch.equal(ref.inliers, again.inliers) and torch.equal(ref.H, again.H)
    others, odst, _, _ = make_problems(3, 200, seed=8)
    for budget in (20_000, 2**30):
        fit = dg.fit_homographies(src, dst, mask, method=method, seed=3, chunk_budget=budget)
        assert torch.equal(ref.inliers, fit.inliers), budget
        assert torch.equal(ref.num_iterations, fit.num_iterations), budget
    for p, n in enumerate(sizes):
        # alone, trimmed to its own rows
        alone = dg.fit_homographies(src[p : p + 1, :n], dst[p : p + 1, :n], method=method, seed=3)
        assert torch.equal(alone.inliers[0], ref.inliers[p, :n]), p
        # among other problems, last, 250 wide, its rows (in their order) scattered among padding
        slots = torch.sort(torch.randperm(250, generator=g)[:n]).values
        s, d = torch.zeros(4, 250, 2), torch.zeros(4, 250, 2)
        m = torch.zeros(4, 250, dtype=torch.bool)
        s[:3, :200], d[:3, :200], m[:3, :200] = others.float(), odst.float(), True
        s[3, slots], d[3, slots], m[3, slots] = src[p, :n], dst[p, :n], True
        s[3, ~m[3]] = float("nan")  # padding values are ignored
        mixed = dg.fit_homographies(s, d, m, method=method, seed=3, chunk_budget=2**18)
        assert torch.equal(mixed.inliers[3, slots], ref.inliers[p, :n]), p


def test_bug_lmeds_small_problems_depend_on_padding_width():
    """BUG robust.py:_score_chunk (lmeds): for 5 <= n <= 7 rows the median index n // 2 <= 3 falls on one
    of the 4 residuals the minimal sample fits exactly, so every hypothesis scores ~0 and the winner is
    chosen by float rounding noise, which changes with the padding width. The same problem alone
    (K = n) and padded in a batch (K = 200) then gets different masks."""
    src, dst, _, _ = make_problems(16, 200, seed=7)
    src, dst = src.float(), dst.float()
    for n in (5, 6, 7):
        mask = torch.zeros(16, 200, dtype=torch.bool)
        mask[:, :n] = True
        mask[0] = True
        batch = dg.fit_homographies(src, dst, mask, method="lmeds", seed=3)
        for p in range(1, 16):
            alone = dg.fit_homographies(src[p : p + 1, :n], dst[p : p + 1, :n], method="lmeds", seed=3)
            assert torch.equal(alone.inliers[0], batch.inliers[p, :n]), (n, p)


_PADDING_CASES = [  # found by tests/test_properties.py::test_fit_homographies_batch_and_budget_invariance
    {"P": 1, "K": 8, "kind": "collinear", "outliers": 0.0, "log_scale": 0.0, "offset": 1e3, "dtype": torch.float32,
     "density": 0.7, "threshold": 1e4, "max_iters": 1, "extra_pad": 0},
    {"P": 1, "K": 8, "kind": "collinear", "outliers": 0.0, "log_scale": 0.0, "offset": 1e3, "dtype": torch.float32,
     "density": 0.7, "threshold": 1e-3, "max_iters": 7, "extra_pad": 0},
    {"P": 1, "K": 34, "kind": "uniform", "outliers": 0.7, "log_scale": -5.0, "offset": 1e3, "dtype": torch.float64,
     "density": None, "threshold": 1e-3, "max_iters": 7, "extra_pad": 2},
]


@pytest.mark.parametrize("case", _PADDING_CASES)
def test_bug_fit_masks_depend_on_padding_layout(case):
    """BUG geometry.py:normalization_transform (and the MAGSAC++ loss sums in robust.py): ``torch.sum``
    over padded rows rounds differently when zeros are interleaved or appended (vectorised blocks),
    so the Hartley transform -- and every near-tie decision after it (a nearly collinear sample, a
    residual at the threshold) -- depends on the padding layout, i.e. on the rest of the batch."""
    from test_properties import make_fit_inputs

    c = dict(seed=0, how="homography", noise=0.0, n_bad=0, method="ransac", confidence=0.5, **case)
    src, dst, mask = make_fit_inputs(c)
    mask = torch.ones(src.shape[:2], dtype=torch.bool) if mask is None else mask
    kw = {"method": "ransac", "threshold": c["threshold"], "max_iters": c["max_iters"], "confidence": 0.5, "seed": 7}
    batch = dg.fit_homographies(src, dst, mask, chunk_budget=1, **kw)
    rows = mask[0]
    n, pad = int(rows.sum()), c["extra_pad"]
    s = torch.cat([src[0, rows], torch.zeros(pad, 2, dtype=src.dtype)])[None]
    d = torch.cat([dst[0, rows], torch.zeros(pad, 2, dtype=dst.dtype)])[None]
    alone = dg.fit_homographies(s, d, (torch.arange(n + pad) < n)[None], chunk_budget=64, **kw)
    assert torch.equal(alone.inliers[0, :n], batch.inliers[0, rows])
    assert torch.equal(alone.num_iterations, batch.num_iterations)


# =============================================================================== filter: bad inputs
@pytest.fixture(scope="module")
def scene():
    return two_plane_scene(seed=0, n_inliers=600)


K0 = torch.rand(80, 2, generator=torch.Generator().manual_seed(1)) * 98
K1 = K0 * 0.99 + 0.5
MAP = torch.rand(100, 100, generator=torch.Generator().manual_seed(2)) + 0.5


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((K0.numpy(), K1), {}, r"kpts0 must be a tensor of shape"),
        ((K0.long(), K1.long()), {}, "floating-point"),
        ((K0.to(torch.complex64), K1.to(torch.complex64)), {}, "floating-point"),
        ((K0[:, 0], K1[:, 0]), {}, r"kpts0 must be a tensor of shape"),
        ((K0[None, None], K1[None, None]), {}, r"kpts0 must be a tensor of shape"),
        ((K0, K1[:, :1]), {}, r"kpts1 must be a tensor of shape"),
        ((K0, K1), {"mask": torch.ones(80)}, "mask must be a bool tensor"),
        ((K0, K1), {"mask": torch.ones(1, 1, 80, dtype=torch.bool)}, "mask must be a bool tensor"),
        ((K0, K1), {"mask": [True] * 80}, "mask must be a bool tensor"),
        ((K0, K1, MAP.numpy(), MAP), {}, "depth0 must be a torch.Tensor"),
        ((K0, K1, MAP[None, None, None], MAP), {}, "depth0 must have shape"),
        ((K0, K1, MAP[None].expand(2, -1, -1)[None], MAP), {}, "depth0 must have shape"),
        ((K0, K1, MAP[:0], MAP), {}, "depth0 must not be empty"),
        ((K0, K1, MAP > 1, MAP), {}, "depth0 must be a real-valued tensor"),
        ((K0, K1, MAP.to(torch.complex64), MAP), {}, "depth0 must be a real-valued tensor"),
        ((K0, K1, MAP, MAP[:50]), {}, r"kpts1 extends beyond depth1 \(100x50\)"),
        ((K0, K1), {"point_depth0": K0[:, 0].numpy(), "point_depth1": K0[:, 0]}, "point_depth0 must be a tensor"),
        ((K0, K1), {"point_depth0": K0[:, :1], "point_depth1": K0[:, 0]}, "point_depth0 must have shape"),
        ((K0, K1), {"point_depth0": K0[:, 0]}, "both images"),
        ((K0, K1, MAP), {}, "both images"),
        ((K0, K1, MAP, MAP), {"point_depth0": K0[:, 0], "point_depth1": K0[:, 0]}, "not both"),
    ],
)
def test_filter_bad_inputs(args, kwargs, match):
    with pytest.raises(IIE, match=match):
        dg.depth_guided_filter(*args, **kwargs)
    with pytest.raises(IIE, match=match):
        dg.DepthGuidedFilter()(*args, **kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"confidence": 1.0}, "confidence"),
        ({"confidence": 0}, "confidence"),
        ({"max_iters": 0}, "max_iters"),
        ({"max_iters": 2.5}, "max_iters"),
        ({"plane_iters": 0}, "plane_iters"),
        ({"plane_iters": 2.5}, "plane_iters"),
        ({"plane_share": -0.1}, "plane_share"),
        ({"plane_share": 1.5}, "plane_share"),
        ({"plane_share": None}, "plane_share"),
        ({"min_cluster_size": 0}, "min_cluster_size"),
        ({"min_samples": 1.5}, "min_samples"),
        ({"eps": float("nan")}, "eps"),
        ({"depth_range": float("inf")}, "depth_range"),
        ({"threshold": float("nan")}, "threshold"),
        ({"seed": 1.0}, "seed"),
        ({"seed": "x"}, "seed"),
        ({"local": 1}, "local"),
        ({"method": None}, "method"),
    ],
)
def test_filter_more_bad_options(kwargs, match):
    with pytest.raises(IIE, match=match):
        dg.DepthGuidedFilter(**kwargs)
    with pytest.raises(IIE, match=match):
        dg.depth_guided_filter(K0, K1, **kwargs)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_filter_nonfinite_keypoints_real_rows_vs_padding(value):
    k0 = K0.clone()[None].repeat(2, 1, 1)
    k1 = K1.clone()[None].repeat(2, 1, 1)
    mask = torch.ones(2, 80, dtype=torch.bool)
    mask[1, 60:] = False
    k0[1, 70] = value
    k1[1, 75, 1] = value
    for depth in ({}, {"depth0": MAP[None].repeat(2, 1, 1), "depth1": MAP[None].repeat(2, 1, 1)},
                  {"point_depth0": K0[:, 0][None].repeat(2, 1), "point_depth1": K0[:, 1][None].repeat(2, 1)}):
        out = dg.depth_guided_filter(k0, k1, mask=mask, seed=0, **depth)
        check_filter(out, 2, 80, mask)
    k0[0, 3] = value
    with pytest.raises(IIE, match="finite"):
        dg.depth_guided_filter(k0, k1, mask=mask, seed=0)



@pytest.mark.parametrize("value", [float("nan"), float("inf"), 1e6])
def test_epipolar_local_ignores_padding_values(value):
    """Padding values never enter ``epipolar_local``: NaN / inf / a far point on padding give the
    result of zero padding (before session 29 a NaN there, with depth, reached the plane
    completion's 8-point normal matrix: ``0 * NaN`` and a ``LinAlgError`` from ``eigh``)."""
    scene = two_plane_scene(n_inliers=150, seed=2)
    n = len(scene["kpts0"])
    k0, k1 = torch.zeros(2, n + 20, 2), torch.zeros(2, n + 20, 2)
    k0[:, :n], k1[:, :n] = scene["kpts0"], scene["kpts1"]
    mask = torch.zeros(2, n + 20, dtype=torch.bool)
    mask[:, :n] = True
    mask[1, n - 30:] = False  # pair 1 has fewer matches
    depth = torch.rand(2, n + 20, generator=torch.Generator().manual_seed(0)) * 10 + 1
    for kw in ({}, {"point_depth0": depth, "point_depth1": depth + 0.5}):
        ref = dg.depth_guided_filter(k0, k1, mask=mask, strategy="epipolar_local", seed=0, **kw)
        b0, b1 = k0.clone(), k1.clone()
        b0[~mask] = value
        b1[1, n - 5] = value
        out = dg.depth_guided_filter(b0, b1, mask=mask, strategy="epipolar_local", seed=0, **kw)
        assert torch.equal(out.inliers, ref.inliers) and torch.equal(out.weights, ref.weights)
        assert (out.inliers[0, :n] & scene["truth"]).sum() >= 0.9 * scene["truth"].sum() and not (out.inliers & ~mask).any()

def test_filter_nonfinite_depth_values_are_invalid_depth_not_errors():
    d = MAP.clone()
    d[:, :30] = float("nan")
    d[:10] = float("inf")
    d[50:60] = -1.0
    d[60:70] = 0.0
    out = dg.depth_guided_filter(K0, K1, d, d, seed=0)
    check_filter(out, 1, 80, unbatched=True)
    pd = K0[:, 0].clone()
    pd[::3] = float("nan")
    pd[1::3] = float("inf")
    out = dg.depth_guided_filter(K0, K1, point_depth0=pd, point_depth1=pd, seed=0)
    check_filter(out, 1, 80, unbatched=True)


def test_bug_filter_complex_point_depth_is_refused():
    """BUG filter.py:_point_depth: a complex point_depth is silently cast to real (imaginary part dropped,
    only a UserWarning), while a complex depth map is refused; it should be an InvalidInputError."""
    pd = torch.ones(80, dtype=torch.complex64)
    with pytest.raises(IIE, match="point_depth0"):
        dg.depth_guided_filter(K0, K1, point_depth0=pd, point_depth1=K0[:, 0])


def test_bug_filter_extreme_finite_point_depth_is_not_an_untyped_error():
    """BUG lifting.py:normalize_depth: ``values - lo`` overflows for finite depths of +-3e38, the
    normalised depth is NaN and scikit-learn's DBSCAN raises ValueError('Input X contains NaN')."""
    pd = torch.tensor([-3.0e38, 3.0e38]).repeat(40)
    out = typed_or_result(lambda: dg.depth_guided_filter(K0, K1, point_depth0=pd, point_depth1=pd, seed=0))
    if out is not None:
        check_filter(out, 1, 80, unbatched=True)


def test_bug_filter_float16_keypoints_with_large_depth_range():
    """BUG lifting.py:lift_points casts the normalised depth to the keypoints' dtype: float16 keypoints
    with depth_range >= 65504 give inf and DBSCAN raises ValueError('Input X contains infinity')."""
    out = typed_or_result(lambda: dg.depth_guided_filter(K0.half(), K1.half(), point_depth0=K0[:, 0], point_depth1=K0[:, 1],
                                                         depth_range=1e5, seed=0))
    if out is not None:
        check_filter(out, 1, 80, unbatched=True)


def test_bug_filter_depth_range_beyond_float32_is_not_an_untyped_error():
    """BUG lifting.py:normalize_depth ``out.clamp(0.0, depth_range)``: a depth_range above the float32
    maximum raises RuntimeError('value cannot be converted to type float without overflow')."""
    out = typed_or_result(lambda: dg.depth_guided_filter(K0, K1, MAP, MAP, depth_range=1e39, seed=0))
    if out is not None:
        check_filter(out, 1, 80, unbatched=True)


def test_bug_filter_huge_threshold_and_max_iters_are_not_untyped_errors():
    """The engine's threshold / max_iters overflows (see test_bug_fit_huge_*) reach the filter too."""
    for kw in ({"threshold": 1e30}, {"max_iters": 2**70}):
        out = typed_or_result(lambda kw=kw: dg.depth_guided_filter(K0, K1, seed=0, **kw))
        if out is not None:
            check_filter(out, 1, 80, unbatched=True)


# =============================================================================== filter: empty + degenerate
def test_filter_empty_results():
    for k, kw in (
        (torch.zeros(0, 2), {}),
        (torch.zeros(0, 5, 2), {}),
        (torch.zeros(3, 0, 2), {"local": False}),
        (torch.zeros(0, 2), {"depth0": MAP, "depth1": MAP}),
        (torch.zeros(0, 2), {"point_depth0": torch.zeros(0), "point_depth1": torch.zeros(0)}),
        (torch.zeros(0, 5, 2), {"point_depth0": torch.zeros(0, 5), "point_depth1": torch.zeros(0, 5)}),
    ):
        out = dg.depth_guided_filter(k, k, seed=0, **kw)
        B, N = (1, k.shape[0]) if k.ndim == 2 else k.shape[:2]
        check_filter(out, B, N, unbatched=k.ndim == 2)
        assert not out.inliers.any() and out.homographies.shape[0] == out.cluster_ids.shape[0]
    mask = torch.zeros(2, 80, dtype=torch.bool)
    for kw in ({}, {"depth0": MAP[None].repeat(2, 1, 1), "depth1": MAP[None].repeat(2, 1, 1)}):
        out = dg.depth_guided_filter(K0[None].repeat(2, 1, 1), K1[None].repeat(2, 1, 1), mask=mask, seed=0, **kw)
        check_filter(out, 2, 80, mask)
        assert not out.inliers.any() and (out.num_clusters == 0).all()
    out = dg.depth_guided_filter(K0, K1, min_cluster_size=1000, seed=0)
    check_filter(out, 1, 80, unbatched=True)
    assert not out.inliers.any() and out.cluster_ids.shape[0] == 0


def test_filter_all_matches_identical():
    k = torch.full((50, 2), 7.0)
    out = dg.depth_guided_filter(k, k + 1, seed=0)
    check_filter(out, 1, 50, unbatched=True)
    assert not out.inliers.any() and (out.labels0 == 0).all() and not out.cluster_success.any()


def test_filter_all_collinear():
    t = torch.linspace(0, 600, 100)
    k = torch.stack([t, 0.5 * t + 3], -1)
    for kw in ({}, {"local": False}, {"point_depth0": t, "point_depth1": t}):
        out = dg.depth_guided_filter(k, k + 2, seed=0, **kw)
        check_filter(out, 1, 100, unbatched=True)
        assert not out.inliers.any() and not out.cluster_success.any()


def test_filter_fewer_than_4_in_every_cluster():
    g = torch.Generator().manual_seed(3)
    centres = torch.rand(20, 2, generator=g) * 2000
    k = (centres[:, None] + torch.tensor([[0.0, 0], [2, 0], [0, 2]])).reshape(-1, 2)
    out = dg.depth_guided_filter(k, k + 1, min_samples=3, eps=5.0, seed=0)
    check_filter(out, 1, 60, unbatched=True)
    assert (out.num_clusters == 20).all() and out.cluster_ids.shape[0] == 0 and not out.inliers.any()
    three = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    for kw in ({}, {"local": False}, {"point_depth0": torch.ones(3), "point_depth1": torch.ones(3)}):
        out = dg.depth_guided_filter(three, three + 1, seed=0, **kw)
        check_filter(out, 1, 3, unbatched=True)
        assert not out.inliers.any()



def check_epipolar_local(out, lead, mask=None):
    """The structural contract of an ``epipolar_local`` FilterResult (no clusters)."""
    mask = torch.ones(lead, dtype=torch.bool) if mask is None else mask
    assert out.inliers.shape == lead and out.inliers.dtype == torch.bool and not bool((out.inliers & ~mask).any())
    w = out.weights.detach()
    assert w.shape == lead and bool(torch.isfinite(w).all()) and bool(((w >= 0) & (w <= 1)).all())
    assert not bool((w[~mask] != 0).any())
    B = 1 if len(lead) == 1 else lead[0]
    assert out.fundamental.shape[-2:] == (3, 3) and out.fundamental.reshape(-1, 3, 3).shape[0] == B
    assert out.homography.shape == out.fundamental.shape and out.homographies.shape == (0, 3, 3)


def test_epipolar_local_empty_results():
    """B = 0 and N = 0, in 2D and with depth (B = 0 in 2D once failed in the kNN read-back:
    ``reshape(B, -1)`` of an empty tensor)."""
    for B, N in ((0, 10), (0, 0), (2, 0)):
        k = torch.zeros(B, N, 2)
        for kw in ({}, {"point_depth0": torch.ones(B, N), "point_depth1": torch.ones(B, N)}):
            out = dg.depth_guided_filter(k, k, strategy="epipolar_local", seed=0, **kw)
            check_epipolar_local(out, (B, N))
            assert not out.inliers.any()


def _degenerate_pairs(n=200, seed=0):
    """Matches that every fundamental matrix with a suitable epipole or epipolar line explains:
    ``{name: (kpts0, kpts1)}`` with keypoints spread over 600x600 px in the other image."""
    g = torch.Generator().manual_seed(seed)
    spread = torch.rand(n, 2, generator=g) * 600
    jitter = lambda: torch.randn(n, 2, generator=g) * 0.3
    line = torch.stack([torch.rand(n, generator=g) * 600, torch.full((n,), 250.0)], -1)
    return {
        "collapsed onto one point in image 1": (spread, torch.full((n, 2), 300.0) + jitter()),
        "collapsed onto one point in image 0": (torch.full((n, 2), 120.0) + jitter(), spread),
        "along one line in image 1": (spread, line + jitter()),
        "along one line in image 0": (line + jitter(), spread),
        "every match the same": (torch.full((n, 2), 7.0), torch.full((n, 2), 8.0)),
        "a line in both images": (line, line * 0.9 + 20.0),
    }


@pytest.mark.parametrize("with_depth", [False, True])
@pytest.mark.parametrize("name", list(_degenerate_pairs()))
def test_epipolar_local_keeps_nothing_of_a_degenerate_pair(name, with_depth):
    """A kept set within a line or on one point of either image determines no model (an F whose
    epipole or epipolar line it is explains every match: the gate and the local check keep them
    all; OpenCV's F-MAGSAC++ keeps 198-200 of these 200): nothing is kept, weights are 0, the
    models NaN."""
    k0, k1 = _degenerate_pairs()[name]
    g = torch.Generator().manual_seed(1)
    kw = {"point_depth0": torch.rand(len(k0), generator=g) * 10 + 1, "point_depth1": torch.rand(len(k0), generator=g) * 10 + 1} if with_depth else {}
    for method in ("magsac++", "ransac"):
        out = dg.depth_guided_filter(k0, k1, strategy="epipolar_local", method=method, seed=0, **kw)
        check_epipolar_local(out, (len(k0),))
        assert not out.inliers.any() and not (out.weights > 0).any()
        assert torch.isnan(out.fundamental).all() and torch.isnan(out.homography).all()


def test_epipolar_local_degenerate_pair_beside_a_good_one():
    """The degenerate pair's verdict is its own: the good pair of the batch keeps what it keeps alone."""
    scene = two_plane_scene(n_inliers=200, seed=3)
    good0, good1 = scene["kpts0"], scene["kpts1"]
    bad0, bad1 = _degenerate_pairs(n=len(good0))["collapsed onto one point in image 1"]
    alone = dg.depth_guided_filter(good0, good1, strategy="epipolar_local", seed=0)
    both = dg.depth_guided_filter(torch.stack([good0, bad0]), torch.stack([good1, bad1]), strategy="epipolar_local", seed=0)
    assert torch.equal(both.inliers[0], alone.inliers) and torch.equal(both.weights[0], alone.weights)
    assert (alone.inliers & scene["truth"]).sum() >= 0.9 * scene["truth"].sum() and not both.inliers[1].any()
    assert torch.isfinite(both.fundamental[0]).all() and torch.isnan(both.fundamental[1]).all()


def test_narrowest_spread():
    from depthguided_torch.core.degeneracy import narrowest_spread, within_a_line

    g = torch.Generator().manual_seed(0)
    t = torch.rand(4000, generator=g) * 500
    across = torch.randn(4000, generator=g, dtype=torch.float64) * 2.0
    direction, normal = torch.tensor([0.6, 0.8]), torch.tensor([-0.8, 0.6])
    band = (t[:, None] * direction + across[:, None].float() * normal + 1e4)[None]  # 1e4 px from the origin
    rows = torch.ones(1, 4000, dtype=torch.bool)
    assert abs(float(narrowest_spread(band, rows)) - float(across.std(unbiased=False))) < 1e-3
    # padding rows are ignored, whatever their values; fewer than two rows spread 0
    padded = torch.cat([band, torch.full((1, 50, 2), 1e6)], 1)
    assert torch.allclose(narrowest_spread(padded, torch.cat([rows, torch.zeros(1, 50, dtype=torch.bool)], 1)), narrowest_spread(band, rows))
    one = torch.zeros(1, 4000, dtype=torch.bool)
    one[0, 7] = True
    assert float(narrowest_spread(band, one)) == 0.0
    square = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]]])
    assert abs(float(narrowest_spread(square, torch.ones(1, 4, dtype=torch.bool))) - 5.0) < 1e-9
    # either image decides: the band in image 0 against a width just below and just above its spread
    width = float(narrowest_spread(band, rows)) + torch.tensor([-0.05, 0.05], dtype=torch.float64)
    assert within_a_line(band.repeat(2, 1, 1), square.repeat(2, 1000, 1), rows.repeat(2, 1), width).tolist() == [False, True]
    assert within_a_line(square.repeat(2, 1000, 1), band.repeat(2, 1, 1), rows.repeat(2, 1), width).tolist() == [False, True]


def _grid_with_outliers(seed=4):
    xs, ys = torch.meshgrid(torch.arange(0, 200, 5.0), torch.arange(0, 200, 5.0), indexing="xy")
    k0 = torch.stack([xs.flatten(), ys.flatten()], -1)
    k1 = k0 * 1.01 + torch.tensor([3.0, -2.0])
    g = torch.Generator().manual_seed(seed)
    rows = torch.randperm(len(k0), generator=g)[:300]
    k1[rows] = k1[rows[torch.randperm(300, generator=g)]]  # outliers that stay inside the blob
    return k0, k1


@pytest.mark.parametrize("method", METHODS)
def test_filter_one_giant_cluster_equals_the_global_fit(method):
    k0, k1 = _grid_with_outliers()
    out = dg.depth_guided_filter(k0, k1, method=method, seed=0)
    ref = dg.depth_guided_filter(k0, k1, method=method, seed=0, local=False)
    check_filter(out, 1, len(k0), unbatched=True)
    assert (out.num_clusters == 1).all() and (out.labels0 == 0).all() and (out.labels1 == 0).all()
    assert torch.equal(out.inliers, ref.inliers) and out.inliers.sum() > 1200


def test_filter_every_point_dbscan_noise_equals_the_global_fit():
    g = torch.Generator().manual_seed(5)
    k0 = torch.rand(60, 2, generator=g) * 5000
    k1 = k0 + 4.0
    k1[::5] += 100.0
    out = dg.depth_guided_filter(k0, k1, seed=0)
    ref = dg.depth_guided_filter(k0, k1, seed=0, local=False)
    check_filter(out, 1, 60, unbatched=True)
    assert (out.num_clusters == 1).all() and (out.labels0 == 0).all()
    assert torch.equal(out.inliers, ref.inliers) and out.inliers.sum() == 48


@pytest.fixture(scope="module")
def small_scene():
    g = torch.Generator().manual_seed(6)
    k0 = torch.rand(300, 2, generator=g) * 99
    k1 = k0 * 0.98 + 1
    k1[::4] = torch.rand(75, 2, generator=g) * 99
    return k0, k1


@pytest.mark.parametrize("fill", [float("nan"), 0.0, -1.0, float("inf")])
def test_filter_depth_all_invalid_equals_the_global_fit(small_scene, fill):
    k0, k1 = small_scene
    d = torch.full((100, 100), fill)
    out = dg.depth_guided_filter(k0, k1, d, d, seed=0)
    ref = dg.depth_guided_filter(k0, k1, seed=0, local=False)
    check_filter(out, 1, 300, unbatched=True)
    assert out.depth_used and (out.num_clusters == 1).all() and (out.labels0 == 0).all()
    assert torch.equal(out.inliers, ref.inliers)
    pd = torch.full((300,), fill if fill != 0.0 and fill != -1.0 else float("nan"))
    out = dg.depth_guided_filter(k0, k1, point_depth0=pd, point_depth1=pd, seed=0)
    assert torch.equal(out.inliers, ref.inliers)


def test_filter_constant_depth_equals_2d_clustering(small_scene):
    k0, k1 = small_scene
    ref = dg.depth_guided_filter(k0, k1, seed=0)
    for kw in ({"depth0": torch.full((100, 100), 5.0), "depth1": torch.full((100, 100), 5.0)},
               {"point_depth0": torch.full((300,), -2.0), "point_depth1": torch.full((300,), 7.0)}):
        out = dg.depth_guided_filter(k0, k1, seed=0, **kw)
        assert out.depth_used and not ref.depth_used
        assert torch.equal(out.labels0, ref.labels0) and torch.equal(out.inliers, ref.inliers)


def test_filter_1x1_depth_maps():
    g = torch.Generator().manual_seed(7)
    k = torch.rand(40, 2, generator=g) - 0.5  # the whole 1x1 image: [-0.5, 0.5]^2
    k1 = k * 0.9 + 0.01
    one = torch.ones(1, 1)
    out = dg.depth_guided_filter(k, k1, one, one, seed=0)
    ref = dg.depth_guided_filter(k, k1, seed=0)
    check_filter(out, 1, 40, unbatched=True)
    assert torch.equal(out.inliers, ref.inliers) and out.inliers.all()
    with pytest.raises(IIE, match=r"extends beyond depth0 \(1x1\)"):
        dg.depth_guided_filter(k + 1.0, k1, one, one)
    out = dg.depth_guided_filter(k, k1, torch.full((1, 1), float("nan")), one, seed=0)
    check_filter(out, 1, 40, unbatched=True)
    vals, valid = dg.sample_depth(torch.full((1, 1, 1), 3.0), torch.tensor([[[-0.5, -0.5], [0.5, 0.5], [0.0, 0.0], [0.6, 0.0]]]))
    assert vals[0, :3].tolist() == [3.0, 3.0, 3.0] and valid[0].tolist() == [True, True, True, False]


@pytest.mark.parametrize("transpose", [False, True])
def test_filter_thin_20000_pixel_maps(transpose):
    """A 1x20000 (or 20000x1) map: indices and coordinates up to 2e4 without a 20000x20000 map."""
    W = 20000
    g = torch.Generator().manual_seed(8)
    ramp = torch.linspace(1.0, 50.0, W)[None]
    k = torch.stack([torch.rand(600, generator=g) * (W - 1), torch.rand(600, generator=g) - 0.5], -1)
    if transpose:
        ramp, k = ramp.T.contiguous(), k.flip(-1)
    k1 = k * 0.999 + 3.0 * torch.tensor([0.0, 1.0] if transpose else [1.0, 0.0])
    vals, valid = dg.sample_depth(ramp[None], k[None])
    along = k[:, 1 if transpose else 0].clamp(0, W - 1)
    assert valid.all() and (vals[0] - (1 + 49 * along / (W - 1))).abs().max() < 1e-3
    out = dg.depth_guided_filter(k, k1, ramp, ramp, seed=0)
    check_filter(out, 1, 600, unbatched=True)
    assert out.depth_used and out.inliers.all()
    with pytest.raises(IIE, match="extends beyond depth1"):
        dg.depth_guided_filter(k, k.flip(-1), ramp, ramp)


def test_filter_coordinates_of_a_20000x20000_image():
    """The declared 20000x20000 case through coordinates: point depth instead of a 1.6 GB map."""
    g = torch.Generator().manual_seed(9)
    k0 = torch.rand(3000, 2, generator=g) * 19999
    k1 = k0 * 1.001 + 5.0
    k1[::3] = torch.rand(1000, 2, generator=g) * 19999
    z = (k0[:, 0] > 10000).float() * 10 + 5
    for dtype in (torch.float32, torch.float64):
        out = dg.depth_guided_filter(k0.to(dtype), k1.to(dtype), point_depth0=z, point_depth1=z, seed=0)
        check_filter(out, 1, 3000, unbatched=True)
        assert out.inliers[1::3].all() or out.inliers[1::3].float().mean() > 0.99
        assert not out.inliers[::3].any()
    # float16 holds only multiples of 16 px at 2e4: results are defined but the 3 px test rejects many
    out = dg.depth_guided_filter(k0.half(), k1.half(), point_depth0=z, point_depth1=z, seed=0)
    check_filter(out, 1, 3000, unbatched=True)


# =============================================================================== filter: determinism
def _clamped(s):
    """two_plane_scene's noisy image-1 keypoints may leave the 640x480 map by a fraction of a pixel."""
    s = dict(s)
    s["kpts1"] = s["kpts1"].clamp(torch.zeros(2), torch.tensor([639.0, 479.0]))
    return s


def _padded_batch(scenes):
    N = max(len(s["kpts0"]) for s in scenes)
    B = len(scenes)
    k0, k1, mask = torch.zeros(B, N, 2), torch.zeros(B, N, 2), torch.zeros(B, N, dtype=torch.bool)
    for b, s in enumerate(scenes):
        n = len(s["kpts0"])
        k0[b, :n], k1[b, :n], mask[b, :n] = s["kpts0"], s["kpts1"], True
    d0 = torch.stack([s["depth0"] for s in scenes])
    d1 = torch.stack([s["depth1"] for s in scenes])
    return k0, k1, d0, d1, mask


@pytest.fixture(scope="module")
def three_scenes():
    return [_clamped(two_plane_scene(seed=s, n_inliers=n)) for s, n in ((11, 160), (12, 110), (13, 200))]


@pytest.mark.parametrize("method", METHODS)
def test_filter_masks_independent_of_batch_composition(three_scenes, method):
    flt = dg.DepthGuidedFilter(method=method, seed=4)
    singles = [flt(s["kpts0"], s["kpts1"], s["depth0"], s["depth1"]) for s in three_scenes]
    again = flt(three_scenes[0]["kpts0"], three_scenes[0]["kpts1"], three_scenes[0]["depth0"], three_scenes[0]["depth1"])
    assert torch.equal(again.inliers, singles[0].inliers) and torch.equal(again.weights, singles[0].weights)
    for order in ((2, 0, 1), (1, 2)):
        batch = [three_scenes[i] for i in order]
        k0, k1, d0, d1, mask = _padded_batch(batch)
        out = flt(k0, k1, d0, d1, mask=mask)
        check_filter(out, len(order), k0.shape[1], mask)
        for b, i in enumerate(order):
            n = len(three_scenes[i]["kpts0"])
            assert torch.equal(out.inliers[b, :n], singles[i].inliers), (order, i)
            assert torch.equal(out.labels0[b, :n], singles[i].labels0), (order, i)


def test_filter_masks_independent_of_engine_chunk_budget(three_scenes, monkeypatch):
    """The filter's masks do not depend on the engine's chunk_budget: through the option when the
    filter has one (proposed), else injected into its fit_homographies."""
    k0, k1, d0, d1, mask = _padded_batch(three_scenes)
    ref = dg.DepthGuidedFilter(method="magsac++", seed=2)(k0, k1, d0, d1, mask=mask)
    real = filter_mod.fit_homographies
    for budget in (20_000, 2**30):
        if "chunk_budget" in dg.default_conf:
            out = dg.DepthGuidedFilter(method="magsac++", seed=2, chunk_budget=budget)(k0, k1, d0, d1, mask=mask)
        else:
            monkeypatch.setattr(filter_mod, "fit_homographies", functools.partial(real, chunk_budget=budget))
            out = dg.DepthGuidedFilter(method="magsac++", seed=2)(k0, k1, d0, d1, mask=mask)
        assert torch.equal(out.inliers, ref.inliers), budget


# =============================================================================== sample_depth / normalize_depth
def test_sample_depth_valid_inputs_and_edges():
    d = torch.tensor([[[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0], [9.0, 10.0, 11.0, float("nan")]]])
    k = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [-0.5, -0.5], [3.5, 0.0], [0.0, 2.5],  # valid
                       [2.0, 2.0], [3.0, 1.5], [-0.6, 0.0], [4.6, 0.0], [float("nan"), 0.0], [1e30, 1e30], [-float("inf"), 1.0]]])
    vals, valid = dg.sample_depth(d, k)
    assert vals.shape == (1, 12) and valid.dtype == torch.bool
    assert vals[0, :5].tolist() == [1.0, 1.5, 1.0, 4.0, 9.0]
    # (2, 2) and (3, 1.5) touch the NaN pixel (even with weight 0): invalid, never blended
    assert valid[0].tolist() == [True] * 5 + [False] * 7
    assert (vals[~valid] == 0).all()


@pytest.mark.parametrize(
    "depth, kpts",
    [
        (torch.ones(10, 12), torch.rand(5, 2)),  # (H, W) map, (N, 2) keypoints
        (torch.ones(2, 1, 2, 10, 12), torch.rand(2, 5, 2)),
        (torch.ones(2, 10, 12).numpy(), torch.rand(2, 5, 2)),
        (torch.ones(2, 0, 0), torch.rand(2, 5, 2)),
        (torch.ones(2, 10, 12), torch.rand(1, 5, 2)),  # batch mismatch: silently used map 0 only
        (torch.ones(2, 10, 12), torch.rand(2, 5, 3)),  # (B, N, 3): silently used the first 2 columns
    ],
)
def test_bug_sample_depth_validates_its_inputs(depth, kpts):
    """BUG lifting.py:sample_depth (public, in __all__): no validation; wrong shapes give ValueError /
    TypeError / RuntimeError from inside, or a silently wrong answer, instead of InvalidInputError."""
    with pytest.raises(IIE):
        dg.sample_depth(depth, kpts)


def test_bug_sample_depth_map_shapes_of_the_filter():
    """A (B, 1, H, W) map (the filter's own input shape) raises ValueError('too many values to unpack');
    it should be accepted (as the filter accepts it) or refused with InvalidInputError."""
    d = torch.rand(2, 10, 12) + 1
    k = torch.rand(2, 5, 2) * 9
    res = typed_or_result(lambda: dg.sample_depth(d[:, None], k))
    if res is not None:
        ref = dg.sample_depth(d, k)
        assert torch.equal(res[0], ref[0]) and torch.equal(res[1], ref[1])


def test_bug_sample_depth_integer_maps_interpolate():
    """BUG lifting.py:sample_depth: for an integer map the bilinear weights are cast to the map's dtype
    (0 or 1), so the value between 10 and 20 is 0, with valid=True."""
    vals, valid = dg.sample_depth(torch.tensor([[[10, 20]]]), torch.tensor([[[0.5, 0.0]]]))
    assert valid.all() and float(vals[0, 0]) == pytest.approx(15.0)


def test_normalize_depth_defined_cases():
    v = torch.tensor([[1.0, 3.0, 5.0, 7.0], [2.0, 2.0, 2.0, 2.0]])
    valid = torch.tensor([[True, True, True, False], [True, True, False, False]])
    out = dg.normalize_depth(v, valid, 100.0)
    assert out[0].tolist() == [0.0, 50.0, 100.0, 0.0] and out[1].tolist() == [0.0, 0.0, 0.0, 0.0]
    out = dg.normalize_depth(v, torch.zeros_like(valid), 100.0)
    assert (out == 0).all()
    assert dg.normalize_depth(torch.zeros(3, 0), torch.zeros(3, 0, dtype=torch.bool)).shape == (3, 0)


@pytest.mark.parametrize(
    "args",
    [
        (torch.rand(5), torch.ones(5, dtype=torch.bool)),
        (torch.rand(2, 5), torch.ones(2, 5)),
        (torch.rand(2, 5), torch.ones(2, 4, dtype=torch.bool)),
        (torch.rand(2, 5), torch.ones(2, 5, dtype=torch.bool), "100"),
        (torch.rand(2, 5), torch.ones(2, 5, dtype=torch.bool), -3.0),
        (torch.rand(2, 5), torch.ones(2, 5, dtype=torch.bool), 100.0, torch.zeros(3), torch.ones(3)),
        (np.ones((2, 5)), np.ones((2, 5), bool)),
    ],
)
def test_bug_normalize_depth_validates_its_inputs(args):
    """BUG lifting.py:normalize_depth (public): no validation (IndexError / RuntimeError / TypeError
    from inside; a negative depth_range is accepted and returns all zeros)."""
    with pytest.raises(IIE):
        dg.normalize_depth(*args)


def test_bug_normalize_depth_extreme_finite_values_give_finite_output():
    out = dg.normalize_depth(torch.tensor([[-3.0e38, 0.0, 3.0e38]]), torch.ones(1, 3, dtype=torch.bool))
    assert torch.isfinite(out).all(), out


# =============================================================================== depth files
def test_depth_files_degenerate_maps_round_trip(tmp_path):
    for name, arr in (("one.npy", np.ones((1, 1), np.float32)), ("thin.pfm", np.linspace(1, 9, 20000, dtype=np.float32)[None]),
                      ("tall.npz", np.linspace(1, 9, 20000, dtype=np.float32)[:, None]),
                      ("nan.npy", np.full((4, 5), np.nan, np.float32)), ("neg.pfm", -np.ones((3, 3), np.float32))):
        save_depth(tmp_path / name, arr)
        out = load_depth(tmp_path / name)
        expect = np.where(np.isfinite(arr) & (arr > 0), arr, np.nan)
        assert out.shape == arr.shape
        np.testing.assert_array_equal(out.numpy(), expect)


def test_depth_file_wrong_shape_names_the_file(tmp_path):
    np.save(tmp_path / "rgb.npy", np.ones((4, 5, 3), np.float32))
    with pytest.raises(DepthFileError, match=r"rgb\.npy.*\(4, 5, 3\)"):
        load_depth(tmp_path / "rgb.npy")
    np.savez(tmp_path / "empty_map.npz", depth=np.ones((0, 5), np.float32))
    with pytest.raises(DepthFileError, match=r"empty_map\.npz.*\(0, 5\)"):
        load_depth(tmp_path / "empty_map.npz")


# =============================================================================== depth models
def _tiny_onnx(path, shape=(1, 3, 28, 28)):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper

    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, list(shape))
    out = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [shape[0], 1, shape[2], shape[3]])
    node = helper.make_node("ReduceMean", ["image"], ["depth"], axes=[1], keepdims=1)
    model = helper.make_model(helper.make_graph([node], "tiny", [inp], [out]), opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def test_depth_model_foreign_and_truncated_files_name_the_file(tmp_path):
    from depthguided_torch.depth.errors import DepthModelError
    from depthguided_torch.depth.sources import build_depth_estimator

    good = _tiny_onnx(tmp_path / "tiny.onnx")
    est = build_depth_estimator(good, family="midas")
    assert est(torch.rand(3, 20, 30)).shape == (1, 20, 30)
    data = good.read_bytes()
    np.savez(tmp_path / "arrays.npz", a=np.ones(3))
    cases = {
        "half.onnx": data[: len(data) // 2],
        "zip.onnx": (tmp_path / "arrays.npz").read_bytes(),
        "png.onnx": b"\x89PNG\r\n\x1a\n" + bytes(200),
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(DepthModelError, match=name.replace(".", r"\.")) as info:
            build_depth_estimator(tmp_path / name, family="midas")
        assert "truncated or not an ONNX model" in str(info.value), name


def test_torch_depth_bad_module_outputs_are_typed():
    from depthguided_torch.depth.errors import DepthModelError
    from depthguided_torch.depth.sources import TorchDepth

    class Net(torch.nn.Module):
        def __init__(self, fn):
            super().__init__()
            self.fn = fn

        def forward(self, x):
            return self.fn(x)

    im = torch.rand(2, 3, 20, 24)
    for fn, err, match in (
        (lambda x: x[:1, :1], DepthModelError, "for a batch of 2"),
        (lambda x: x, DepthModelError, r"\(2, 3, 20, 24\)"),
        (lambda x: x.sum(), DepthModelError, r"shape \(\)"),
        (lambda x: "depth", IIE, "must return a depth tensor"),
        (lambda x: {}, IIE, "must return a depth tensor"),
    ):
        with pytest.raises(err, match=match):
            TorchDepth(Net(fn))(im)
    out = TorchDepth(Net(lambda x: x[:, :1] * float("nan")))(im)
    assert out.shape == (2, 1, 20, 24) and torch.isnan(out).all()
    with pytest.raises(IIE, match="module must be a torch.nn.Module"):
        TorchDepth(lambda x: x)


def test_bug_torch_depth_empty_prediction_is_typed():
    """BUG depth_sources.py:_as_b1hw accepts a (B, 1, 0, w) prediction; F.interpolate then raises
    RuntimeError('Input and output sizes should be greater than 0')."""
    from depthguided_torch.depth.errors import DepthModelError
    from depthguided_torch.depth.sources import TorchDepth

    class Empty(torch.nn.Module):
        def forward(self, x):
            return x[:, :1, :0]

    with pytest.raises(DepthModelError):
        TorchDepth(Empty())(torch.rand(1, 3, 8, 8))


# =============================================================================== CLI: depthguided filter
@pytest.fixture(scope="module")
def cli_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("rel_cli")
    g = np.random.default_rng(0)
    k0 = g.uniform(0, 98, (200, 2)).astype(np.float32)
    k1 = (k0 * 0.99 + 0.5).astype(np.float32)
    np.savez(d / "m.npz", kpts0=k0, kpts1=k1)
    np.savez(d / "empty.npz", kpts0=np.zeros((0, 2), np.float32), kpts1=np.zeros((0, 2), np.float32))
    np.savez(d / "nan.npz", kpts0=np.full((5, 2), np.nan), kpts1=np.zeros((5, 2)))
    np.savez(d / "big.npz", kpts0=np.full((5, 2), 1e39), kpts1=np.zeros((5, 2)))
    (d / "one.txt").write_text("1 2 3 4\n")
    np.save(d / "d.npy", g.uniform(1, 10, (100, 100)).astype(np.float32))
    np.save(d / "small.npy", np.ones((40, 40), np.float32))
    np.save(d / "stack.npy", np.ones((2, 100, 100), np.float32))
    np.save(d / "allnan.npy", np.full((100, 100), np.nan, np.float32))
    (d / "cut.onnx").write_bytes(b"\x08\x07\x12\x04abcd")
    (d / "outdir").mkdir()
    return d


def _cli(argv, capsys):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.parametrize(
    "args, message",
    [
        (["nan.npz"], "NaN or infinite"),
        (["big.npz"], "NaN or infinite"),
        (["m.npz", "--depth0", "stack.npy", "--depth1", "d.npy"], "stack.npy"),
        (["m.npz", "--depth-model", "cut.onnx", "--image0", "x.png", "--image1", "x.png"], "cut.onnx"),
        (["m.npz", "--depth-model", "cut.onnx"], "--image0 and --image1"),
        (["m.npz", "--depth-model", "none.onnx", "--image0", "x.png", "--image1", "x.png"], "none.onnx"),
        (["m.npz", "--depth-family", "zoe", "--depth-model", "cut.onnx", "--image0", "x", "--image1", "x"], "family"),
        (["m.npz", "--eps", "nan"], "eps"),
        (["m.npz", "--min-samples", "0"], "min_samples"),
        (["m.npz", "--method", "lmeds", "--threshold", "inf"], "threshold"),
    ],
)
def test_cli_filter_errors_exit_2(cli_files, capsys, args, message):
    argv = ["filter"] + [cli_files / a if a.endswith((".npz", ".txt", ".npy", ".onnx")) else a for a in args]
    rc, _, err = _cli(argv + ["--out", cli_files / "x.npz"], capsys)
    assert rc == 2 and message in err and "Traceback" not in err, err


@pytest.mark.parametrize(
    "args, kept",
    [
        (["empty.npz"], 0),
        (["empty.npz", "--depth0", "d.npy", "--depth1", "d.npy"], 0),
        (["one.txt"], 0),
        (["m.npz", "--depth0", "allnan.npy", "--depth1", "allnan.npy"], 200),
        (["m.npz", "--global"], 200),
    ],
)
def test_cli_filter_degenerate_inputs_exit_0(cli_files, capsys, args, kept):
    argv = ["filter"] + [cli_files / a if a.endswith((".npz", ".txt", ".npy")) else a for a in args]
    rc, out, _ = _cli(argv + ["--out", cli_files / "ok.npz", "--json"], capsys)
    assert rc == 0
    import json

    assert json.loads(out)["kept"] == kept


def test_bug_cli_filter_out_is_a_directory_exits_2(cli_files, capsys):
    """BUG cli.py:main catches FileNotFoundError but not other OSErrors: ``--out`` naming a directory
    (IsADirectoryError), an unwritable folder (PermissionError) or a path below a file
    (NotADirectoryError) escape as tracebacks."""
    rc, _, err = _cli(["filter", cli_files / "m.npz", "--out", cli_files / "outdir"], capsys)
    assert rc == 2 and "outdir" in err


def test_bug_cli_filter_depth_file_of_the_wrong_size_names_the_file(cli_files, capsys):
    """BUG cli.py:_cmd_filter: a depth file smaller than the image is reported as 'kpts0 extends beyond
    depth0 (40x40)' without the file's name."""
    rc, _, err = _cli(["filter", cli_files / "m.npz", "--depth0", cli_files / "small.npy", "--depth1", cli_files / "d.npy",
                       "--out", cli_files / "x.npz"], capsys)
    assert rc == 2 and "extends beyond" in err
    assert "small.npy" in err, err


def test_bug_cli_filter_huge_threshold_exits_2_or_0(cli_files, capsys):
    """The engine's threshold overflow (test_bug_fit_huge_threshold...) surfaces as a CLI traceback."""
    rc, _, err = _cli(["filter", cli_files / "m.npz", "--threshold", "1e30", "--out", cli_files / "x.npz"], capsys)
    assert rc in (0, 2) and "Traceback" not in err


# =============================================================================== CLI: depthguided demo
@pytest.fixture
def fast_demo(monkeypatch):
    """Replace the Motorcycle pair (kornia SIFT on two 3 MP images) by the small analytic scene."""
    from depthguided_torch.evaluation import demo as demo_mod

    s = _clamped(two_plane_scene(seed=0, n_inliers=80))

    def fake_pair(num_features=4000, depth="inverse", **_):
        return types.SimpleNamespace(
            kpts0=s["kpts0"].numpy(), kpts1=s["kpts1"].numpy(), truth=s["truth"].numpy(), depth0=s["depth0"].numpy(),
            depth1=s["depth1"].numpy(), image0=np.zeros((480, 640, 3), np.uint8), image1=np.zeros((480, 640, 3), np.uint8),
        )

    monkeypatch.setattr(demo_mod, "motorcycle_pair", fake_pair)


def test_cli_demo_runs_and_bad_threshold_exits_2(fast_demo, tmp_path, capsys):
    rc, out, _ = _cli(["demo", "--out-dir", tmp_path, "--no-figure", "--json"], capsys)
    assert rc == 0 and "rows" in out
    rc, _, err = _cli(["demo", "--out-dir", tmp_path, "--no-figure", "--threshold", "-1"], capsys)
    assert rc == 2 and "threshold" in err


@pytest.mark.parametrize("args", [["--device", "foo"], ["--device", "cuda:99"], ["--out-dir", "FILE"]])
def test_bug_cli_demo_bad_device_or_out_dir_exits_2(fast_demo, tmp_path, capsys, args):
    """BUG cli.py/demo.py: ``--device foo`` (RuntimeError from torch.device), an unavailable CUDA device
    and ``--out-dir`` naming a file (FileExistsError from os.makedirs) escape as tracebacks, and only
    after the (slow) matching step."""
    (tmp_path / "FILE").write_text("x")
    args = [str(tmp_path / "FILE") if a == "FILE" else a for a in args]
    rc, _, err = _cli(["demo", "--no-figure", "--out-dir", tmp_path / "o"] + args, capsys)
    assert rc == 2, err


# =============================================================================== scale smoke tests
def test_scale_100k_matches_in_one_problem_with_a_small_chunk_budget():
    src, dst, truth, _ = make_problems(1, 100_000, outliers=0.2, noise=0.5, seed=10)
    fit = dg.fit_homographies(src.float(), dst.float(), seed=0, chunk_budget=2**20, max_iters=100)
    check_fit(fit, 1, 100_000)
    assert fit.success.all() and (fit.inliers & truth).sum() / truth.sum() > 0.97
