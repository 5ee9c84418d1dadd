"""Property-based tests (hypothesis) of ``fit_homographies`` and ``DepthGuidedFilter`` (issue 7).

Random shapes, masks, duplicated / collinear / clustered / identical / grid points, coordinate
scales from 1e-6 to 1e7 (and offsets up to 1e7), float16 / bfloat16 / float32 / float64, NaN and
inf placed anywhere (real rows or padding), every estimator and option range. The contract:

* the call raises :class:`~depthguided_torch.InvalidInputError` exactly when a real row holds a
  non-finite value (after the caller's dtype cast), and never raises anything else;
* otherwise the masks have the right shape and are False on padding, weights are finite and in
  ``[0, 1]`` (0 on padding), homographies are finite, labels are -1 exactly on padding;
* a problem's (or a pair's) masks do not depend on the other problems (pairs) of the batch, the
  padding width, or ``chunk_budget``.

The examples are drawn deterministically (``derandomize=True``) so CI is reproducible; set
``DG_HYPOTHESIS_EXAMPLES=500`` and ``DG_HYPOTHESIS_RANDOM=1`` to search further locally.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import depthguided_torch as dg

EXAMPLES = int(os.environ.get("DG_HYPOTHESIS_EXAMPLES", "30"))
PROFILE = {
    "deadline": None,
    "derandomize": not os.environ.get("DG_HYPOTHESIS_RANDOM"),
    "database": None,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
    "print_blob": True,
}
DTYPES = [torch.float16, torch.bfloat16, torch.float32, torch.float64]
KINDS = ["uniform", "duplicates", "collinear", "clustered", "identical", "grid"]
BAD = [float("nan"), float("inf"), -float("inf")]


# ----------------------------------------------------------------------------- generators
def points(kind: str, P: int, K: int, g: torch.Generator) -> torch.Tensor:
    """``(P, K, 2)`` float64 points in roughly ``[0, 1]^2`` of the given structure."""
    if kind == "uniform":
        return torch.rand(P, K, 2, generator=g, dtype=torch.float64)
    if kind == "duplicates":
        base = torch.rand(P, max(K // 4, 1), 2, generator=g, dtype=torch.float64)
        pick = torch.randint(0, base.shape[1], (P, K), generator=g)
        return base.gather(1, pick[..., None].expand(-1, -1, 2))
    if kind == "collinear":
        t = torch.rand(P, K, 1, generator=g, dtype=torch.float64)
        direction = torch.randn(P, 1, 2, generator=g, dtype=torch.float64)
        return 0.5 + (t - 0.5) * direction
    if kind == "clustered":
        centres = torch.rand(P, 3, 2, generator=g, dtype=torch.float64)
        pick = torch.randint(0, 3, (P, K), generator=g)
        spread = 1e-3 * torch.randn(P, K, 2, generator=g, dtype=torch.float64)
        return centres.gather(1, pick[..., None].expand(-1, -1, 2)) + spread
    if kind == "identical":
        return torch.rand(P, 1, 2, generator=g, dtype=torch.float64).expand(P, K, 2).clone()
    side = max(math.ceil(math.sqrt(max(K, 1))), 1)  # grid: exact ties everywhere
    ij = torch.stack([torch.arange(K) % side, torch.arange(K) // side], -1).to(torch.float64) / side
    return ij[None].expand(P, K, 2).clone()


def correspondences(src: torch.Tensor, how: str, outliers: float, noise: float, g: torch.Generator) -> torch.Tensor:
    """Image-1 points for ``src`` (unit scale): a homography (+noise, +outliers), random, or identity."""
    P, K, _ = src.shape
    if how == "random":
        return torch.rand(P, K, 2, generator=g, dtype=torch.float64)
    if how == "same":
        return src.clone()
    H = torch.eye(3, dtype=torch.float64).repeat(P, 1, 1)
    H[:, :2, :2] += 0.1 * torch.randn(P, 2, 2, generator=g, dtype=torch.float64)
    H[:, :2, 2] += 0.05 * torch.randn(P, 2, generator=g, dtype=torch.float64)
    H[:, 2, :2] += 0.05 * torch.randn(P, 2, generator=g, dtype=torch.float64)
    x = torch.cat([src, torch.ones_like(src[..., :1])], -1) @ H.transpose(1, 2)
    w = x[..., 2:]
    dst = x[..., :2] / torch.where(w.abs() < 1e-3, torch.full_like(w, 1e-3), w)
    dst = dst + noise * torch.randn(P, K, 2, generator=g, dtype=torch.float64)
    out = torch.rand(P, K, generator=g) < outliers
    return torch.where(out[..., None], torch.rand(P, K, 2, generator=g, dtype=torch.float64), dst)


def inject(t: torch.Tensor, count: int, g: torch.Generator, values) -> torch.Tensor:
    """Put ``count`` values of ``values`` at random positions of ``t`` (any position, padding or not)."""
    if count == 0 or t.numel() == 0:
        return t
    flat = t.reshape(-1).clone()
    pos = torch.randint(0, flat.numel(), (count,), generator=g)
    pick = torch.randint(0, len(values), (count,), generator=g)
    for p, v in zip(pos.tolist(), pick.tolist()):
        flat[p] = values[v]
    return flat.reshape(t.shape)


def random_mask(P: int, K: int, density, g: torch.Generator):
    if density is None:
        return None
    return torch.rand(P, K, generator=g) < density


def real_rows_finite(a: torch.Tensor, b: torch.Tensor, mask) -> bool:
    m = torch.ones(a.shape[:-1], dtype=torch.bool) if mask is None else mask
    finite = torch.isfinite(a.float() if a.dtype == torch.bfloat16 else a).all(-1) & torch.isfinite(
        b.float() if b.dtype == torch.bfloat16 else b
    ).all(-1)
    return not bool((m & ~finite).any())


# ----------------------------------------------------------------------------- contracts
def check_fit(fit, P, K, mask, dtype, max_iters):
    mask = torch.ones(P, K, dtype=torch.bool) if mask is None else mask
    assert fit.H.shape == (P, 3, 3) and fit.H.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    assert bool(torch.isfinite(fit.H).all())
    assert fit.inliers.shape == (P, K) and fit.inliers.dtype == torch.bool
    assert not bool((fit.inliers & ~mask).any())
    w = fit.weights.detach()
    assert w.shape == (P, K) and bool(torch.isfinite(w).all()) and bool(((w >= 0) & (w <= 1)).all())
    assert not bool((w[~mask] != 0).any())
    assert fit.success.shape == (P,) and fit.success.dtype == torch.bool
    assert torch.equal(fit.num_inliers, fit.inliers.sum(-1))
    assert not bool(fit.success[mask.sum(-1) < 4].any())
    assert not bool(fit.inliers[~fit.success].any()) and not bool((w[~fit.success] != 0).any())
    assert bool((fit.num_iterations >= 0).all()) and bool((fit.num_iterations <= max_iters).all())


def check_filter(out, lead, mask, recipe_kept=True):
    """The structural contract of a FilterResult with the recipe's clusters; ``recipe_kept``:
    the kept matches are the recipe's (``inliers0 & inliers1``; not so for
    ``epipolar_local(return_clusters=True)``, which reports the recipe's clusters beside its own verdicts)."""
    N = lead[-1]
    B = 1 if len(lead) == 1 else lead[0]
    m = (torch.ones(lead, dtype=torch.bool) if mask is None else mask).reshape(B, N)
    for t in (out.inliers, out.inliers0, out.inliers1):
        assert t.shape == lead and t.dtype == torch.bool
        assert not bool((t.reshape(B, N) & ~m).any())
    assert torch.equal(out.inliers, out.inliers0 & out.inliers1) or not recipe_kept
    w = out.weights.detach().reshape(B, N)
    assert bool(torch.isfinite(w).all()) and bool(((w >= 0) & (w <= 1)).all()) and not bool((w[~m] != 0).any())
    nc = out.num_clusters.reshape(B, 2)
    for i, labels in enumerate((out.labels0, out.labels1)):
        lab = labels.reshape(B, N)
        assert labels.shape == lead
        assert bool((lab[~m] == -1).all()) and bool((lab[m] >= 0).all()) and bool((lab < nc[:, i : i + 1]).all())
    P = out.cluster_ids.shape[0]
    assert out.homographies.shape == (P, 3, 3) and bool(torch.isfinite(out.homographies).all())
    assert out.cluster_success.shape == (P,)


# ----------------------------------------------------------------------------- fit_homographies
fit_case = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**31 - 1),
        "P": st.integers(0, 4),
        "K": st.integers(0, 40),
        "kind": st.sampled_from(KINDS),
        "how": st.sampled_from(["homography", "homography", "random", "same"]),
        "outliers": st.sampled_from([0.0, 0.3, 0.7]),
        "noise": st.sampled_from([0.0, 1e-3]),
        "log_scale": st.floats(-6, 7),
        "offset": st.sampled_from([0.0, 0.0, 1e3, 1e5, 1e7]),
        "dtype": st.sampled_from(DTYPES),
        "density": st.sampled_from([None, 1.0, 0.7, 0.3, 0.0]),
        "n_bad": st.sampled_from([0, 0, 0, 1, 3]),
        "method": st.sampled_from(list(dg.METHODS)),
        "threshold": st.sampled_from([1e-3, 0.5, 3.0, 50.0, 1e4]),
        "max_iters": st.sampled_from([1, 7, 60, 400]),
        "chunk_budget": st.sampled_from([1, 100, 4096, 2**23]),
        "confidence": st.sampled_from([0.5, 0.99, 0.999999]),
    }
)


def make_fit_inputs(c):
    g = torch.Generator().manual_seed(c["seed"])
    src = points(c["kind"], c["P"], c["K"], g)
    dst = correspondences(src, c["how"], c["outliers"], c["noise"], g)
    scale = 10.0 ** c["log_scale"]
    src = (src * scale + c["offset"]).to(c["dtype"])
    dst = (dst * scale + c["offset"]).to(c["dtype"])
    src = inject(src, c["n_bad"], g, BAD)
    dst = inject(dst, c["n_bad"] // 2, g, BAD)
    return src, dst, random_mask(c["P"], c["K"], c["density"], g)


@settings(max_examples=EXAMPLES, **PROFILE)
@given(fit_case)
def test_fit_homographies_contract(c):
    src, dst, mask = make_fit_inputs(c)
    kw = {k: c[k] for k in ("method", "threshold", "max_iters", "chunk_budget", "confidence")}
    if not real_rows_finite(src, dst, mask):
        with pytest.raises(dg.InvalidInputError, match="finite"):
            dg.fit_homographies(src, dst, mask, seed=c["seed"], **kw)
        return
    fit = dg.fit_homographies(src, dst, mask, seed=c["seed"], **kw)
    check_fit(fit, c["P"], c["K"], mask, c["dtype"], c["max_iters"])


@settings(max_examples=max(EXAMPLES * 2 // 3, 10), **PROFILE)
@given(fit_case, st.integers(0, 3), st.sampled_from([64, 5000, 2**23]))
def test_fit_homographies_batch_and_budget_invariance(c, extra_pad, budget):
    """Each problem alone (trimmed to its real rows, order kept) gets the masks it gets in the batch."""
    c = {**c, "n_bad": 0, "dtype": torch.float64 if c["dtype"] == torch.float64 else torch.float32, "P": max(c["P"], 1)}
    assume(c["method"] != "lmeds" or c["kind"] in ("uniform", "clustered"))  # see test_bug_lmeds_small_*
    src, dst, mask = make_fit_inputs(c)
    mask = torch.ones(src.shape[:2], dtype=torch.bool) if mask is None else mask
    kw = {k: c[k] for k in ("method", "threshold", "max_iters", "confidence")}
    ref = dg.fit_homographies(src, dst, mask, seed=7, chunk_budget=c["chunk_budget"], **kw)
    other = dg.fit_homographies(src, dst, mask, seed=7, chunk_budget=budget, **kw)
    assert torch.equal(ref.inliers, other.inliers) and torch.equal(ref.num_iterations, other.num_iterations)
    for p in range(src.shape[0]):
        rows = mask[p]
        n = int(rows.sum())
        if c["method"] == "lmeds" and 5 <= n <= 7:
            continue  # known bug, test_reliability.py::test_bug_lmeds_small_problems_depend_on_padding_width
        s = torch.cat([src[p, rows], torch.zeros(extra_pad, 2, dtype=src.dtype)])[None]
        d = torch.cat([dst[p, rows], torch.zeros(extra_pad, 2, dtype=dst.dtype)])[None]
        m = (torch.arange(n + extra_pad) < n)[None]
        alone = dg.fit_homographies(s, d, m, seed=7, chunk_budget=budget, **kw)
        assert torch.equal(alone.inliers[0, :n], ref.inliers[p, rows]), p
        assert torch.equal(alone.num_iterations[0], ref.num_iterations[p]), p


# ----------------------------------------------------------------------------- DepthGuidedFilter
filter_case = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**31 - 1),
        "B": st.integers(0, 3),  # 0 = unbatched (N, 2)
        "N": st.integers(0, 50),
        "kind": st.sampled_from(KINDS),
        "how": st.sampled_from(["homography", "homography", "random", "same"]),
        "outliers": st.sampled_from([0.0, 0.3, 0.7]),
        "log_scale": st.floats(-6, 7),
        "dtype": st.sampled_from(DTYPES),
        "density": st.sampled_from([None, 1.0, 0.7, 0.2]),
        "n_bad": st.sampled_from([0, 0, 0, 1, 2]),
        "depth": st.sampled_from(["none", "map", "map", "point", "point"]),
        "map_hw": st.tuples(st.integers(1, 24), st.integers(1, 24)),
        "map_kind": st.sampled_from(["random", "constant", "invalid", "holes", "int"]),
        "map_dtype": st.sampled_from([torch.float16, torch.float32, torch.float64]),
        "log_depth": st.floats(-6, 7),
        "depth_bad": st.sampled_from([0, 0, 3]),
        "method": st.sampled_from(list(dg.METHODS)),
        "threshold": st.sampled_from([1e-3, 0.5, 3.0, 50.0]),
        "min_samples": st.integers(1, 12),
        "eps": st.sampled_from([None, 1e-3, 0.5, 5.0, 100.0]),
        "local": st.sampled_from([True, True, True, False]),
        "min_cluster_size": st.integers(1, 6),
        "max_iters": st.sampled_from([1, 20, 200]),
        "depth_range": st.sampled_from([1.0, 100.0, 1e4]),
    }
)


def make_filter_inputs(c):
    g = torch.Generator().manual_seed(c["seed"])
    B, N = max(c["B"], 1), c["N"]
    k0 = points(c["kind"], B, N, g)
    k1 = correspondences(k0, c["how"], c["outliers"], 1e-3, g).clamp(0, 1)
    extra = {}
    if c["depth"] == "map":
        h, w = c["map_hw"]
        size = torch.tensor([w, h], dtype=torch.float64)
        k0, k1 = k0.clamp(0, 1) * size - 0.5, k1 * size - 0.5  # on the map: [-0.5, W - 0.5] x [-0.5, H - 0.5]
        maps = []
        for _ in range(2):
            if c["map_kind"] == "constant":
                m = torch.full((B, h, w), 3.0)
            elif c["map_kind"] == "invalid":
                m = torch.full((B, h, w), float("nan"))
            elif c["map_kind"] == "int":
                m = torch.randint(0, 50, (B, h, w), generator=g)
            else:
                m = torch.rand(B, h, w, generator=g) * 10.0 ** c["log_depth"]
                if c["map_kind"] == "holes":
                    m = inject(m, max(h * w // 4, 1), g, BAD + [0.0, -1.0])
            maps.append(m if c["map_kind"] == "int" else m.to(c["map_dtype"]))
        extra = {"depth0": maps[0], "depth1": maps[1]}
    else:
        scale = 10.0 ** c["log_scale"]
        k0, k1 = k0 * scale, k1 * scale
        if c["depth"] == "point":
            z = [torch.rand(B, N, generator=g, dtype=torch.float64) * 10.0 ** c["log_depth"] for _ in range(2)]
            z = [inject(t, c["depth_bad"], g, BAD) for t in z]
            extra = {"point_depth0": z[0].float(), "point_depth1": z[1]}
    k0 = inject(k0.to(c["dtype"]), c["n_bad"], g, BAD)
    k1 = k1.to(c["dtype"])
    mask = random_mask(B, N, c["density"], g)
    if c["B"] == 0:
        k0, k1 = k0[0], k1[0]
        mask = None if mask is None else mask[0]
        extra = {k: v[0] for k, v in extra.items()}
    return k0, k1, mask, extra


def single_pair_cases(c, other):
    """Two filter cases as single clean float32 pairs, ``other`` with ``c``'s kind of depth."""
    c = {**c, "B": 1, "n_bad": 0, "density": None, "dtype": torch.float32, "map_dtype": torch.float32}
    other = {**other, "B": 1, "n_bad": 0, "density": None, "dtype": torch.float32, "map_dtype": torch.float32,
             "depth": c["depth"], "map_hw": c["map_hw"]}
    return c, other


def pair_beside_another(c, other):
    """The pair of case ``c`` alone ``(k0, k1, extra)`` and second in a batch of two after the pair
    of ``other`` (different N, so different padding): ``(K0, K1, mask, extra)``, its ``n`` and ``N``."""
    k0, k1, _, extra = make_filter_inputs(c)
    q0, q1, _, qextra = make_filter_inputs(other)
    n, m = k0.shape[1], q0.shape[1]
    N = max(n, m) + 3
    K0, K1 = torch.zeros(2, N, 2), torch.zeros(2, N, 2)
    mask = torch.zeros(2, N, dtype=torch.bool)
    K0[0, :m], K1[0, :m], mask[0, :m] = q0[0], q1[0], True  # the other pair first
    K0[1, :n], K1[1, :n], mask[1, :n] = k0[0], k1[0], True
    batch_extra = {}
    for key in extra:
        if key.startswith("depth"):
            batch_extra[key] = torch.cat([qextra[key].float(), extra[key].float()])
        else:
            z = torch.zeros(2, N)
            z[0, :m], z[1, :n] = qextra[key][0].float(), extra[key][0].float()
            batch_extra[key] = z
    return (k0, k1, extra), (K0, K1, mask, batch_extra), n, N


def filter_options(c):
    return {k: c[k] for k in ("method", "threshold", "min_samples", "eps", "local", "min_cluster_size", "max_iters", "depth_range")}


@settings(max_examples=EXAMPLES, **PROFILE)
@given(filter_case)
def test_depth_guided_filter_contract(c):
    k0, k1, mask, extra = make_filter_inputs(c)
    if k0.dtype == torch.float16 and c["depth_range"] >= 65504:
        c = {**c, "depth_range": 100.0}  # known bug, test_reliability.py::test_bug_filter_float16_keypoints_*
    flt = dg.DepthGuidedFilter(seed=c["seed"], **filter_options(c))
    if not real_rows_finite(k0, k1, mask):
        with pytest.raises(dg.InvalidInputError, match="finite"):
            flt(k0, k1, mask=mask, **extra)
        return
    out = flt(k0, k1, mask=mask, **extra)
    check_filter(out, tuple(k0.shape[:-1]), mask)
    assert out.depth_used == (c["depth"] != "none" and c["local"])


@settings(max_examples=max(EXAMPLES // 3, 10), **PROFILE)
@given(filter_case, filter_case)
def test_depth_guided_filter_pair_independent_of_its_batch(c, other):
    """A pair filtered alone and next to another pair (different N, so different padding) agrees."""
    c, other = single_pair_cases(c, other)
    if c["method"] == "lmeds":
        c = {**c, "min_cluster_size": max(c["min_cluster_size"], 8)}  # known bug, see test_bug_lmeds_small_*
    (k0, k1, extra), (K0, K1, mask, batch_extra), n, N = pair_beside_another(c, other)
    flt = dg.DepthGuidedFilter(seed=5, **filter_options(c))
    single = flt(k0, k1, **{k: v.float() for k, v in extra.items()})
    both = flt(K0, K1, mask=mask, **batch_extra)
    check_filter(both, (2, N), mask)
    assert torch.equal(both.inliers[1, :n], single.inliers[0])
    assert torch.equal(both.labels0[1, :n], single.labels0[0]) and torch.equal(both.labels1[1, :n], single.labels1[0])


# ----------------------------------------------------------------------------- strategy="epipolar_local"
def epipolar_local_options(c, return_clusters=False):
    return {"strategy": "epipolar_local", "return_clusters": return_clusters,
            **{k: c[k] for k in ("method", "threshold", "max_iters", "depth_range")}}


def check_epipolar_local(out, lead, mask, return_clusters):
    """:func:`check_filter`'s contract where the recipe ran (``return_clusters``); else no
    clusters: labels -1, no homographies, ``inliers0 == inliers1 == inliers``. The global models
    ``(B, 3, 3)`` (``(3, 3)`` unbatched) either way."""
    if return_clusters:
        check_filter(out, lead, mask, recipe_kept=False)
    else:
        B = 1 if len(lead) == 1 else lead[0]
        N = lead[-1]
        m = (torch.ones(lead, dtype=torch.bool) if mask is None else mask).reshape(B, N)
        assert out.inliers.shape == lead and out.inliers.dtype == torch.bool and not bool((out.inliers.reshape(B, N) & ~m).any())
        assert torch.equal(out.inliers0, out.inliers) and torch.equal(out.inliers1, out.inliers)
        w = out.weights.detach().reshape(B, N)
        assert bool(torch.isfinite(w).all()) and bool(((w >= 0) & (w <= 1)).all()) and not bool((w[~m] != 0).any())
        assert bool((out.labels0 == -1).all()) and bool((out.labels1 == -1).all()) and out.homographies.shape == (0, 3, 3)
    models = lead[:-1] + (3, 3)
    assert out.fundamental.shape == models and out.homography.shape == models


@settings(max_examples=EXAMPLES, **PROFILE)
@given(filter_case, st.booleans())
def test_epipolar_local_contract(c, return_clusters):
    k0, k1, mask, extra = make_filter_inputs(c)
    if k0.dtype == torch.float16 and c["depth_range"] >= 65504:
        c = {**c, "depth_range": 100.0}  # known bug, test_reliability.py::test_bug_filter_float16_keypoints_*
    flt = dg.DepthGuidedFilter(seed=c["seed"], **epipolar_local_options(c, return_clusters))
    if not real_rows_finite(k0, k1, mask):
        with pytest.raises(dg.InvalidInputError, match="finite"):
            flt(k0, k1, mask=mask, **extra)
        return
    out = flt(k0, k1, mask=mask, **extra)
    check_epipolar_local(out, tuple(k0.shape[:-1]), mask, return_clusters)
    assert out.depth_used == (c["depth"] != "none")
    if return_clusters:  # the recipe's fields beside the same verdicts, and its own inliers0 / inliers1
        plain = dg.DepthGuidedFilter(seed=c["seed"], **epipolar_local_options(c))(k0, k1, mask=mask, **extra)
        assert torch.equal(out.inliers, plain.inliers) and torch.equal(out.weights, plain.weights)
        recipe = dg.DepthGuidedFilter(seed=c["seed"], **{k: c[k] for k in ("method", "threshold", "max_iters", "depth_range")})(
            k0, k1, mask=mask, **extra)
        assert torch.equal(out.inliers0, recipe.inliers0) and torch.equal(out.labels0, recipe.labels0)


@settings(max_examples=max(EXAMPLES // 3, 10), **PROFILE)
@given(filter_case, filter_case)
def test_epipolar_local_pair_independent_of_its_batch(c, other):
    """A pair filtered alone and next to another pair (different N, so different padding) agrees."""
    c, other = single_pair_cases(c, other)
    (k0, k1, extra), (K0, K1, mask, batch_extra), n, N = pair_beside_another(c, other)
    flt = dg.DepthGuidedFilter(seed=5, **epipolar_local_options(c))
    single = flt(k0, k1, **{k: v.float() for k, v in extra.items()})
    both = flt(K0, K1, mask=mask, **batch_extra)
    check_epipolar_local(both, (2, N), mask, False)
    assert torch.equal(both.inliers[1, :n], single.inliers[0])


# ----------------------------------------------------------------------------- verify_pairs
verify_case = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**31 - 1),
        "pairs": st.integers(1, 3),
        "M": st.integers(0, 60),
        "kind": st.sampled_from(KINDS),
        "how": st.sampled_from(["homography", "random", "same"]),
        "outliers": st.sampled_from([0.0, 0.3, 0.7]),
        "log_scale": st.floats(0, 4),
        "extra_keypoints": st.integers(0, 5),
        "depth": st.sampled_from(["none", "point", "point_nan"]),
        "intrinsics": st.booleans(),
        "strategy": st.sampled_from(["epipolar_local", "epipolar_local", "paper"]),
        "method": st.sampled_from(list(dg.METHODS)),
        "threshold": st.sampled_from([0.5, 3.0, 20.0]),
        "min_num_inliers": st.sampled_from([0, 4, 15]),
    }
)


def make_verify_pairs(c):
    """``pairs`` PairInputs of ``M`` matches (each pair its own size) among keypoints with
    ``extra_keypoints`` unmatched ones, point depth or none, intrinsics or none."""
    from depthguided_torch.sfm.verify import PairInput

    g = torch.Generator().manual_seed(c["seed"])
    out = []
    for i in range(c["pairs"]):
        M = max(c["M"] - 7 * i, 0)
        k0 = points(c["kind"], 1, M, g)
        k1 = correspondences(k0, c["how"], c["outliers"], 1e-3, g)[0].clamp(0, 1) * 10.0 ** c["log_scale"]
        k0 = k0[0] * 10.0 ** c["log_scale"]
        e = c["extra_keypoints"]
        k0 = torch.cat([torch.rand(e, 2, generator=g, dtype=torch.float64) * 10.0 ** c["log_scale"], k0]).numpy()
        k1 = torch.cat([k1, torch.rand(e, 2, generator=g, dtype=torch.float64) * 10.0 ** c["log_scale"]]).numpy()
        order = torch.randperm(M, generator=g).numpy()
        matches = torch.stack([torch.arange(M) + e, torch.arange(M)], -1).numpy()[order]
        depth = {}
        if c["depth"] != "none":
            d0, d1 = (torch.rand(len(k), generator=g, dtype=torch.float64).numpy() * 10 + 1 for k in (k0, k1))
            if c["depth"] == "point_nan":
                d0[::3] = float("nan")
            depth = {"depth0": d0, "depth1": d1}
        K = {}
        if c["intrinsics"]:
            f = 10.0 ** c["log_scale"]
            K = {"K0": [[f, 0, f / 2], [0, f, f / 2], [0, 0, 1]], "K1": [[1.1 * f, 0, f / 2], [0, 1.1 * f, f / 2], [0, 0, 1]]}
        out.append(PairInput(k0, k1, matches, name=f"p{i}", **depth, **K))
    return out


def check_verification(r, pair, min_num_inliers):
    from depthguided_torch.sfm.verify import CONFIGS

    M = len(pair.matches)
    assert r.config in CONFIGS and r.num_matches == M
    assert r.inlier_mask.shape == (M,) and r.inlier_mask.dtype == bool
    assert r.num_inliers == int(r.inlier_mask.sum()) and np.array_equal(r.inlier_matches, np.asarray(pair.matches)[r.inlier_mask])
    if r.config == "DEGENERATE":
        assert r.num_inliers == 0 and r.F is None and r.E is None and r.H is None
        return
    assert r.num_inliers >= max(min_num_inliers, 1)
    assert (r.F is not None) or (r.H is not None)
    for model in (r.F, r.E, r.H):
        assert model is None or (model.shape == (3, 3) and np.isfinite(model).all())
    # E wherever the intrinsics' test passed: CALIBRATED, or a planar pair that passed it (COLMAP keeps
    # E there too)
    assert r.E is None or (pair.K0 is not None and r.config in ("CALIBRATED", "PLANAR_OR_PANORAMIC"))
    assert r.config != "CALIBRATED" or r.E is not None
    if r.config == "UNCALIBRATED" or r.config == "CALIBRATED":
        assert r.F is not None


@settings(max_examples=max(EXAMPLES * 2 // 3, 10), **PROFILE)
@given(verify_case)
def test_verify_pairs_contract(c):
    """Any batch of pairs (random sizes, structures, scales, unmatched keypoints, point depth with
    holes, intrinsics, both strategies, every estimator): one well-formed verification per pair,
    each the pair's own (alone = in the batch)."""
    from depthguided_torch.sfm.verify import verify_pairs

    pairs = make_verify_pairs(c)
    kw = {"strategy": c["strategy"], "method": c["method"], "threshold": c["threshold"], "min_num_inliers": c["min_num_inliers"],
          "seed": c["seed"] % 1000}
    results = verify_pairs(pairs, device="cpu", **kw)
    assert [r.name for r in results] == [p.name for p in pairs]
    for r, p in zip(results, pairs):
        check_verification(r, p, c["min_num_inliers"])
    alone = verify_pairs(pairs[-1:], device="cpu", **kw)[0]
    assert np.array_equal(alone.inlier_mask, results[-1].inlier_mask) and alone.config == results[-1].config
