"""Throughput work on "epipolar_local" (issue 13): the exact grid kNN, ragged batches,
``return_clusters`` and the soft weights. No timing assertions here (see benchmarks/bench_strategies.py)."""

import functools

import numpy as np
import pytest
import torch
from scenes import two_plane_scene

import depthguided_torch as dg
from depthguided_torch.core.consistency import (
    local_affine_residuals,
    neighbour_consensus,
)
from depthguided_torch.core.epipolar import fit_fundamentals
from depthguided_torch.core.neighbours import _sq_dist, knn_indices, knn_within


def reference_knn(points, valid, k):
    """The definition: a stable sort of the squared distances, invalid rows and the point itself infinitely far."""
    _, N, _ = points.shape
    d2 = _sq_dist(points[:, :, None, :], points[:, None, :, :])
    d2 = torch.where(valid[:, None, :] & ~torch.eye(N, dtype=torch.bool)[None], d2, torch.full_like(d2, float("inf")))
    return torch.sort(d2, dim=-1, stable=True).indices[..., : min(k, max(N - 1, 1))]


def stereo_pair(n, outliers=0.3, seed=0, noise=0.5):
    """A random rigid scene (slanted background, box-shaped foreground objects) seen by two
    cameras; outliers are matched to another scene point. Per-point depth of both views."""
    rng = np.random.default_rng(seed)
    W, H, f = 800, 600, 700.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    m = 3 * n + 100
    u, v = rng.uniform(0, W, m), rng.uniform(0, H, m)
    z = 30 + 10 * u / W - 6 * v / H
    for _ in range(3):
        cx, cy, zb = rng.uniform(0, W), rng.uniform(0, H), rng.uniform(6, 18)
        z = np.where((abs(u - cx) < 90) & (abs(v - cy) < 70), np.minimum(z, zb), z)
    X = np.linalg.inv(K) @ np.stack([u, v, np.ones(m)]) * z
    a = np.deg2rad(rng.uniform(-3, 3))
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    X1 = R @ X + np.array([-1.5, 0.1, 0.2])[:, None]
    p = K @ X1
    u1, v1 = p[0] / p[2], p[1] / p[2]
    idx = np.flatnonzero((u1 >= 0) & (u1 < W) & (v1 >= 0) & (v1 < H))
    rng.shuffle(idx)
    n_true = round(n * (1 - outliers))
    src, other = idx[:n], idx[n : 2 * n - n_true]
    k0 = np.stack([u[src], v[src]], 1) + rng.normal(0, noise, (n, 2))
    k1 = np.stack([u1[src], v1[src]], 1) + rng.normal(0, noise, (n, 2))
    d0, d1 = z[src].copy(), X1[2, src].copy()
    k1[n_true:] = np.stack([u1[other], v1[other]], 1)
    d1[n_true:] = X1[2, other]
    truth = np.arange(n) < n_true
    t = lambda x: torch.tensor(x, dtype=torch.float32)
    return {"kpts0": t(k0), "kpts1": t(k1), "depth0": t(d0), "depth1": t(d1), "truth": truth}


# ----------------------------------------------------------------------------- kNN
@pytest.mark.parametrize("kind", ["uniform", "ties", "duplicates", "few_duplicates", "density", "far"])
@pytest.mark.parametrize("D", [2, 3])
def test_grid_knn_equals_brute_force(kind, D, tree_backend):
    g = torch.Generator().manual_seed(hash((kind, D)) % 1000)
    B, N = 3, 300
    pts = torch.rand(B, N, D, generator=g, dtype=torch.float64) * 400
    if kind == "ties":  # an integer lattice: many equal distances
        pts = torch.randint(0, 8, (B, N, D), generator=g).double() * 5
    elif kind == "duplicates":  # matches sharing keypoints: the k-d tree over the distinct points
        pts[:, 100:200] = pts[:, :100]
        pts[:, 200:230] = pts[:, 5:6]
    elif kind == "few_duplicates":  # a few: the tree over all points, the duplicates' queries exactly
        pts[:, 40:44] = pts[:, 7:11]
    elif kind == "density":  # a dense blob in a sparse field: cells fit neither, retries
        pts[:, :150] = 200 + pts[:, :150] * 0.002
    elif kind == "far":  # a few points far from everything else: brute-force fallback
        pts[:, :3] += 1e5
    valid = torch.rand(B, N, generator=g) < 0.8
    valid[1] = torch.rand(N, generator=g) < 0.03  # a nearly empty problem (fewer valid than k)
    valid[2, :] = True
    for k in (1, 5, 12, 20):
        ref = reference_knn(pts, valid, k)
        assert torch.equal(knn_indices(pts, valid, k), ref), (kind, D, k)
        assert torch.equal(knn_indices(pts, valid, k, method="brute"), ref)
        assert torch.equal(knn_indices(pts, valid, k, method="grid"), ref)
        assert torch.equal(knn_indices(pts, valid, k, method="tree"), ref)
        # a small budget sends the tree's undecided queries (ties beyond its proposals) to the
        # grid search instead of brute force
        assert torch.equal(knn_indices(pts, valid, k, method="tree", budget=256), ref)
        # only the valid points asking, as the filter does: the tree can skip duplicates
        asked = knn_indices(pts, valid, k, method="tree", queries=valid)
        assert torch.equal(asked[valid], ref[valid]) and not asked[~valid].any()


@pytest.mark.parametrize("kind", ["uniform", "duplicates", "ties"])
def test_knn_within_reads_a_supersets_lists(kind, tree_backend):
    """A subset's neighbours read from the superset's lists (the 2D mode reuses the consensus
    search) equal the subset's own search, also where a list holds too few subset points."""
    g = torch.Generator().manual_seed(7)
    B, N = 3, 400
    pts = torch.rand(B, N, 2, generator=g, dtype=torch.float64) * 300
    if kind == "duplicates":
        pts[:, 150:300] = pts[:, :150]
    elif kind == "ties":
        pts = torch.randint(0, 10, (B, N, 2), generator=g).double() * 4
    valid = torch.rand(B, N, generator=g) < 0.9
    valid[1, 30:] = False  # a small problem
    valid[2, 14:] = False  # one with fewer valid points than a list holds: its lists end in filler rows
    for share in (0.95, 0.5, 0.1):  # from every list enough to none
        subset = valid & (torch.rand(B, N, generator=g) < share)
        for K, k in ((20, 12), (12, 12), (6, 12), (130, 12)):  # 130: ranks past int8
            lists = knn_indices(pts, valid, K, queries=valid)
            read = knn_within(pts, subset, k, lists)
            own = knn_indices(pts, subset, k, queries=subset)
            assert read.shape == own.shape and torch.equal(read[subset], own[subset]), (kind, share, K, k)
            assert not read[~subset].any()
    assert torch.equal(knn_within(pts, valid, 12, None), knn_indices(pts, valid, 12, queries=valid))


@pytest.mark.parametrize("method", ["tree", "grid", "brute"])
def test_knn_edge_cases(method):
    knn = functools.partial(knn_indices, method=method)
    empty = knn(torch.zeros(2, 0, 3, dtype=torch.float64), torch.zeros(2, 0, dtype=torch.bool), 4)
    assert empty.shape == (2, 0, 4)
    one = knn(torch.zeros(1, 1, 2, dtype=torch.float64), torch.ones(1, 1, dtype=torch.bool), 4)
    assert one.shape == (1, 1, 1)
    pts = torch.rand(2, 50, 2, dtype=torch.float64) * 100
    none_valid = torch.zeros(2, 50, dtype=torch.bool)
    assert torch.equal(knn(pts, none_valid, 6), reference_knn(pts, none_valid, 6))
    # only some rows asked: they equal the full answer, the others are 0
    valid = torch.rand(2, 50) < 0.7
    queries = torch.rand(2, 50) < 0.5
    part = knn(pts, valid, 6, queries=queries)
    full = reference_knn(pts, valid, 6)
    assert torch.equal(part[queries], full[queries]) and not part[~queries].any()
    # float32 points, compared in float32
    p32 = pts.float()
    assert torch.equal(knn(p32, valid, 6), reference_knn(p32, valid, 6))


def test_neighbour_consensus_ignores_padding():
    s = stereo_pair(400, seed=3)
    k0, k1 = s["kpts0"][None], s["kpts1"][None]
    full = neighbour_consensus(k0, k1, torch.ones(1, 400, dtype=torch.bool))
    pad0, pad1 = torch.zeros(2, 700, 2), torch.zeros(2, 700, 2)
    pad0[1, :400], pad1[1, :400] = k0[0], k1[0]
    mask = torch.zeros(2, 700, dtype=torch.bool)
    mask[1, :400] = True
    padded = neighbour_consensus(pad0, pad1, mask)
    assert torch.equal(padded[1, :400], full[0]) and not padded[0].any() and not padded[1, 400:].any()


def test_local_residuals_of_queried_rows_equal_the_full_computation():
    s = stereo_pair(500, seed=4)
    x0, x1 = s["kpts0"][None].double(), s["kpts1"][None].double()
    feats = torch.cat([x0, s["depth0"][None, :, None].double()], -1)
    cand = torch.from_numpy(s["truth"])[None] | (torch.rand(1, 500) < 0.2)
    full = local_affine_residuals(x0, x1, cand, feats, k=12, regress_on=feats)
    part = local_affine_residuals(x0, x1, cand, feats, k=12, regress_on=feats, queries=cand)
    for a, b in zip(full[:4], part[:4]):
        assert torch.equal(a[cand], b[cand])
    assert torch.isinf(part.err[~cand]).all() and not part.enough[~cand].any()


# ----------------------------------------------------------------------------- ragged batches
def _pad(pairs):
    N = max(len(p["kpts0"]) for p in pairs)
    B = len(pairs)
    out = {k: torch.zeros(B, N, 2) for k in ("kpts0", "kpts1")}
    out.update({k: torch.zeros(B, N) for k in ("depth0", "depth1")})
    mask = torch.zeros(B, N, dtype=torch.bool)
    for b, p in enumerate(pairs):
        n = len(p["kpts0"])
        for key, padded in out.items():
            padded[b, :n] = p[key]
        mask[b, :n] = True
    return out, mask


@pytest.mark.parametrize("method", ["magsac++", "ransac"])
def test_ragged_batch_equals_one_call_per_pair(method):
    pairs = [stereo_pair(n, seed=i) for i, n in enumerate((120, 900, 40, 350, 7))]
    padded, mask = _pad(pairs)
    kw = {"strategy": "epipolar_local", "method": method, "seed": 0}
    both = dg.depth_guided_filter(padded["kpts0"], padded["kpts1"], mask=mask, point_depth0=padded["depth0"],
                                  point_depth1=padded["depth1"], **kw)
    for b, p in enumerate(pairs):
        n = len(p["kpts0"])
        one = dg.depth_guided_filter(p["kpts0"], p["kpts1"], point_depth0=p["depth0"], point_depth1=p["depth1"], **kw)
        assert torch.equal(one.inliers, both.inliers[b, :n]), b
        assert torch.allclose(one.weights, both.weights[b, :n], atol=1e-5), b
        assert not both.inliers[b, n:].any() and not both.weights[b, n:].any()


def test_fundamental_blocks_equal_one_problem_each():
    pairs = [stereo_pair(n, seed=10 + i) for i, n in enumerate((60, 800, 300, 5))]
    padded, mask = _pad(pairs)
    fit = fit_fundamentals(padded["kpts0"], padded["kpts1"], mask, threshold=1.5, seed=0)
    for b, p in enumerate(pairs):
        n = len(p["kpts0"])
        one = fit_fundamentals(p["kpts0"][None], p["kpts1"][None], threshold=1.5, seed=0)
        assert torch.equal(one.success, fit.success[b : b + 1]) and torch.equal(one.inliers[0], fit.inliers[b, :n])
        assert torch.allclose(one.F[0], fit.F[b], atol=1e-6)
    assert not fit.success[3]


# ----------------------------------------------------------------------------- return_clusters
def test_return_clusters_off_gives_shaped_empty_cluster_fields():
    s = two_plane_scene(seed=2)
    kw = {"depth0": s["depth0"], "depth1": s["depth1"], "seed": 0, "method": "magsac++", "strategy": "epipolar_local"}
    off = dg.depth_guided_filter(s["kpts0"], s["kpts1"], **kw)
    on = dg.depth_guided_filter(s["kpts0"], s["kpts1"], return_clusters=True, **kw)
    paper = dg.depth_guided_filter(s["kpts0"], s["kpts1"], **{**kw, "strategy": "paper"})
    assert torch.equal(off.inliers, on.inliers) and torch.equal(off.weights, on.weights)
    N = len(s["kpts0"])
    assert (off.labels0 == -1).all() and (off.labels1 == -1).all() and off.labels0.shape == (N,)
    assert off.homographies.shape == (0, 3, 3) and off.cluster_ids.shape == (0, 3) and off.cluster_success.shape == (0,)
    assert off.num_clusters.shape == (2,) and not off.num_clusters.any()
    assert torch.equal(off.inliers0, off.inliers) and torch.equal(off.inliers1, off.inliers) and off.depth_used
    assert off.timings["clustering"] == 0.0
    for f in ("labels0", "labels1", "homographies", "cluster_ids", "cluster_success", "num_clusters", "inliers0", "inliers1"):
        assert torch.equal(getattr(on, f), getattr(paper, f)), f
    with pytest.raises(dg.InvalidInputError, match="return_clusters"):
        dg.DepthGuidedFilter(strategy="epipolar_local", return_clusters=1)


def test_return_clusters_off_batched_and_empty():
    r = dg.depth_guided_filter(torch.zeros(3, 0, 2), torch.zeros(3, 0, 2), strategy="epipolar_local", seed=0)
    assert r.inliers.shape == (3, 0) and r.labels0.shape == (3, 0) and r.num_clusters.shape == (3, 2)
    assert r.weights.shape == (3, 0)


# ----------------------------------------------------------------------------- soft weights
def test_weights_agree_with_inliers():
    agree = total = 0
    for seed in range(4):
        s = stereo_pair(1000, seed=seed)
        for method in ("magsac++", "ransac"):
            r = dg.depth_guided_filter(s["kpts0"], s["kpts1"], point_depth0=s["depth0"], point_depth1=s["depth1"],
                                       strategy="epipolar_local", method=method, seed=0)
            assert ((r.weights >= 0) & (r.weights <= 1)).all()
            agree += int(((r.weights > 0.5) == r.inliers).sum())
            total += r.inliers.numel()
    s = two_plane_scene(seed=1)
    r = dg.depth_guided_filter(s["kpts0"], s["kpts1"], s["depth0"], s["depth1"], strategy="epipolar_local", method="magsac++", seed=0)
    agree += int(((r.weights > 0.5) == r.inliers).sum())
    total += r.inliers.numel()
    assert agree >= 0.99 * total, agree / total


@pytest.mark.parametrize("method", ["magsac++", "ransac"])
def test_weights_gradcheck(method):
    s = stereo_pair(150, seed=5, outliers=0.2)
    k0, k1 = s["kpts0"].double(), s["kpts1"].double()
    d0, d1 = s["depth0"].double(), s["depth1"].double()
    which = torch.tensor([0, 1, 2])  # perturb three matches (both coordinates, both images)

    def weights(delta0, delta1):
        a = k0.index_add(0, which, delta0)
        b = k1.index_add(0, which, delta1)
        return dg.depth_guided_filter(a, b, point_depth0=d0, point_depth1=d1, strategy="epipolar_local", method=method, seed=0).weights

    z = torch.zeros(3, 2, dtype=torch.float64, requires_grad=True)
    z1 = torch.zeros(3, 2, dtype=torch.float64, requires_grad=True)
    w = weights(z, z1)
    assert w.requires_grad and (w[which] > 0).all()
    assert torch.autograd.gradcheck(weights, (z, z1), eps=1e-6, atol=1e-5, rtol=1e-3)


def test_knn_unknown_method_is_a_typed_error():
    from depthguided_torch import InvalidInputError

    with pytest.raises(InvalidInputError, match="method"):
        knn_indices(torch.zeros(1, 5, 2), torch.ones(1, 5, dtype=torch.bool), 2, method="octree")


def test_preemptive_fundamental_scoring_keeps_the_inliers(monkeypatch):
    """Preemptive scoring (each chunk scored on 256 rows first, its best 4 on all rows) finds
    the same inliers as scoring every hypothesis on all rows, on pairs with 30 % outliers."""
    from depthguided_torch.core import epipolar

    for n, seed in ((1500, 1), (4000, 2)):
        p = stereo_pair(n, seed=seed)
        k0, k1 = p["kpts0"][None], p["kpts1"][None]
        pre = fit_fundamentals(k0, k1, threshold=1.5, seed=0)
        monkeypatch.setattr(epipolar, "_PRESCORE_ROWS", 10**9)  # every hypothesis on all rows
        full = fit_fundamentals(k0, k1, threshold=1.5, seed=0)
        monkeypatch.undo()
        assert pre.success.all() and full.success.all()
        agree = (pre.inliers == full.inliers).double().mean()
        assert agree > 0.995, (n, float(agree))
        truth = torch.as_tensor(p["truth"])[None].bool()
        assert (pre.inliers & truth).sum() >= 0.98 * truth.sum(), n


def test_preemptive_scoring_drops_all_but_the_best_of_a_chunk():
    """Where preemptive scoring runs, a chunk's hypotheses outside its top 4 on the 256 rows
    count -1 and the others their inliers on all rows."""
    from depthguided_torch.core import epipolar
    from depthguided_torch.core.geometry import apply_transform, normalization_transform

    p = stereo_pair(1200, seed=4)
    src, dst = p["kpts0"][None].double(), p["kpts1"][None].double()
    mask = torch.ones(1, src.shape[1], dtype=torch.bool)
    T0, T1 = normalization_transform(src, mask), normalization_transform(dst, mask)
    s, d = apply_transform(T0, src), apply_transform(T1, dst)
    to_pixels = lambda Fn, a: T1[a].transpose(-1, -2)[:, None] @ Fn @ T0[a][:, None]
    n = mask.sum(-1)
    rows = torch.ones_like(mask)
    thr2 = torch.full((1,), 1.5**2, dtype=torch.float64)
    act = torch.zeros(1, dtype=torch.long)
    features = epipolar._scoring_features(src, dst, rows)
    Fc, count = epipolar._score_hypotheses(act, 0, n, 0, 64, 64, s, d, features, rows, thr2, to_pixels, torch.float64)
    assert count.shape == (1, 64) and int((count >= 0).sum()) == epipolar._PRESCORE_KEEP
    Fp = to_pixels(Fc, act)
    Fp = Fp / Fp.flatten(-2).norm(dim=-1)[..., None, None]
    all_rows = (epipolar.sampson_distance_sq(Fp, src, dst) <= thr2).sum(-1)
    kept = count >= 0
    assert torch.equal(count[kept], all_rows[kept])


def _planned_chunks(monkeypatch):
    """The chunks round 2 of ``fit_fundamentals`` plans, per call (a list the fits append to)."""
    from depthguided_torch.core import epipolar

    planned, real = [], epipolar._plan_round
    monkeypatch.setattr(epipolar, "_plan_round", lambda need, device: planned.append(sum(need)) or real(need, device))
    return planned


def test_noise_aware_bound_stops_a_noisy_search_earlier_and_leaves_a_quiet_one_alone(monkeypatch):
    """``bound_sigmas``: at 1.2 px of keypoint noise a 2 px threshold undercounts the inliers, and
    the bound from the count at the pair's noise-adaptive gate plans fewer hypotheses while the
    models explain the true matches as well; at 0.2 px the gate is the threshold: the same models, bit for bit."""
    from depthguided_torch.core.epipolar import sampson_distance_sq

    planned = _planned_chunks(monkeypatch)
    noisy = [stereo_pair(1000, outliers=0.45, seed=s, noise=1.2) for s in (11, 12, 13)]
    k0, k1 = torch.stack([p["kpts0"] for p in noisy]).float(), torch.stack([p["kpts1"] for p in noisy]).float()
    truth = torch.stack([torch.as_tensor(p["truth"]) for p in noisy]).bool()
    full = fit_fundamentals(k0, k1, threshold=2.0, seed=0)
    short = fit_fundamentals(k0, k1, threshold=2.0, seed=0, bound_sigmas=3.0)
    assert full.success.all() and short.success.all()
    assert planned[1] <= 0.75 * planned[0], planned  # 93 -> 61 chunks when written
    # the shorter search's models explain the true matches about as well (within 3 px)
    held = [((sampson_distance_sq(f.F.double(), k0.double(), k1.double()) <= 9.0) & truth).sum(-1) for f in (full, short)]
    assert (held[1] >= 0.97 * held[0]).all(), held
    quiet = [stereo_pair(1000, outliers=0.45, seed=s, noise=0.2) for s in (11, 12)]
    q0, q1 = torch.stack([p["kpts0"] for p in quiet]).float(), torch.stack([p["kpts1"] for p in quiet]).float()
    a, b = fit_fundamentals(q0, q1, threshold=2.0, seed=0), fit_fundamentals(q0, q1, threshold=2.0, seed=0, bound_sigmas=3.0)
    assert torch.equal(a.F, b.F) and torch.equal(a.inliers, b.inliers)
    with pytest.raises(ValueError, match="bound_sigmas"):
        fit_fundamentals(q0, q1, bound_sigmas=-1.0)


def test_a_noise_bounded_search_does_not_depend_on_its_batch():
    """With ``bound_sigmas`` a problem's plan (from the wide count) may end before the bound of
    its threshold count; it must stop there, not run on to the largest need of its round-2 group
    (session 21's code did: one pair of a verify batch at 1.2 px kept 159 other inliers than
    alone). Pairs of different noise and outlier shares need different chunks."""
    g = torch.Generator().manual_seed(22)  # a batch where session 21's code differed (its pair 1)
    specs = [(320 + i, float(torch.rand(1, generator=g) * 0.5 + 0.25), float(torch.rand(1, generator=g) + 0.8)) for i in range(6)]
    pairs = [stereo_pair(600, outliers=o, seed=s, noise=z) for s, o, z in specs]
    k0, k1 = torch.stack([p["kpts0"] for p in pairs]).float(), torch.stack([p["kpts1"] for p in pairs]).float()
    for sigmas in (0.0, 3.0):
        together = fit_fundamentals(k0, k1, threshold=2.0, seed=0, bound_sigmas=sigmas)
        for j in range(len(pairs)):
            alone = fit_fundamentals(k0[j:j + 1], k1[j:j + 1], threshold=2.0, seed=0, bound_sigmas=sigmas)
            assert torch.equal(together.F[j], alone.F[0]) and torch.equal(together.inliers[j], alone.inliers[0]), (sigmas, j)


def test_search_noise_bound_is_off_in_the_filter_and_on_in_verify(monkeypatch):
    """The filter's option reaches both fundamental-matrix fits as the gate's ``noise_sigmas``
    (3 in the 2D mode, as set with depth); off (the filter's default) the bound is at the fixed
    gate; verify turns it on unless ``filter_conf`` says otherwise; it must be a bool."""
    from depthguided_torch.core import epipolar
    from depthguided_torch.sfm.verify import PairInput, verify_pairs

    seen = []
    real = epipolar.fit_fundamentals
    monkeypatch.setattr(epipolar, "fit_fundamentals", lambda *a, **k: seen.append(k["bound_sigmas"]) or real(*a, **k))
    p = stereo_pair(300, seed=5)
    dg.depth_guided_filter(p["kpts0"], p["kpts1"], strategy="epipolar_local", seed=0, seed_cover=2.0)
    assert seen == [0.0, 0.0]
    seen.clear()
    dg.depth_guided_filter(p["kpts0"], p["kpts1"], strategy="epipolar_local", seed=0, seed_cover=2.0, search_noise_bound=True)
    assert seen == [3.0, 3.0]  # the 2D mode's noise_sigmas
    seen.clear()
    dg.depth_guided_filter(p["kpts0"], p["kpts1"], point_depth0=p["depth0"], point_depth1=p["depth1"], strategy="epipolar_local",
                           seed=0, search_noise_bound=True, noise_sigmas=2.5)
    assert seen and set(seen) == {2.5}
    pair = PairInput(p["kpts0"].numpy(), p["kpts1"].numpy(), np.stack([np.arange(300)] * 2, 1))
    seen.clear()
    verify_pairs([pair], device="cpu")
    assert seen and set(seen) == {3.0}
    seen.clear()
    verify_pairs([pair], device="cpu", filter_conf={"search_noise_bound": False})
    assert seen and set(seen) == {0.0}
    with pytest.raises(ValueError, match="search_noise_bound"):
        dg.depth_guided_filter(p["kpts0"], p["kpts1"], strategy="epipolar_local", search_noise_bound=1)


def test_plane_iters_caps_the_global_homography_search(monkeypatch):
    """The global homography of epipolar_local runs at most ``plane_iters`` hypotheses (it
    serves the planar test; default: ``max_iters``); ``max_iters`` still bounds the fundamental
    matrix's search."""
    from depthguided_torch.core import epipolar, epipolar_local

    seen = {}
    real_h, real_f = epipolar_local.fit_homographies, epipolar.fit_fundamentals
    monkeypatch.setattr(epipolar_local, "fit_homographies", lambda *a, **k: (seen.setdefault("H", k["max_iters"]), real_h(*a, **k))[1])
    monkeypatch.setattr(epipolar, "fit_fundamentals", lambda *a, **k: (seen.setdefault("F", k["max_iters"]), real_f(*a, **k))[1])
    p = stereo_pair(300, seed=5)
    dg.depth_guided_filter(p["kpts0"], p["kpts1"], strategy="epipolar_local", method="magsac++", seed=0, max_iters=1500)
    assert seen == {"H": 1500, "F": 1500}  # default: no cap
    for max_iters, plane_iters, H in ((300, 200, 200), (300, 1000, 300)):
        seen.clear()
        dg.depth_guided_filter(p["kpts0"], p["kpts1"], strategy="epipolar_local", method="magsac++", seed=0,
                               max_iters=max_iters, plane_iters=plane_iters)
        assert seen == {"H": H, "F": max_iters}


def test_sequential_winner_equals_a_chunk_by_chunk_search():
    """Round 2 of the fundamental-matrix search scores many chunks at once and emulates the
    chunk-by-chunk search on the device: the same winner and inlier count as a loop that
    stops each problem after the first chunk where its iteration bound is reached, or after its
    own planned chunks."""
    import math

    from depthguided_torch.core import epipolar, sampling

    g = torch.Generator().manual_seed(0)
    G, chunk, done, max_iters, conf = 40, 8, 8, 70, 0.999
    C = max_iters - done  # 62: 7 full chunks and a short one
    n = torch.randint(20, 60, (G,), generator=g)
    count = torch.randint(-1, 60, (G, C), generator=g).minimum(n[:, None])
    best = torch.randint(-1, 30, (G,), generator=g)
    Fc = torch.randn(G, C, 3, 3, generator=g, dtype=torch.float64)
    best_F = torch.randn(G, 3, 3, generator=g, dtype=torch.float64)
    bound_of = lambda b, m: sampling.iteration_bound(b, m, conf, max_iters, sample_size=8)
    nch = -(-C // chunk)
    # each problem's own plan: all chunks (the bound alone stops it), or fewer (bound_sigmas' plan)
    for own in (torch.full((G,), nch), torch.randint(1, nch + 1, (G,), generator=g)):
        got_best, got_F = epipolar._sequential_winner(Fc, count, best, best_F, n, done, chunk, bound_of, own)
        for p in range(G):  # the reference: one chunk at a time, at most own[p] of them
            b, F, d, taken = int(best[p]), best_F[p], done, 0
            while d < max_iters:
                a, e = d - done, min(d - done + chunk, C)
                cb, j = count[p, a:e].max(0)
                if int(cb) > b:
                    b, F = int(cb), Fc[p, a + int(j)]
                d += e - a
                taken += 1
                w = max(b, 0) / int(n[p])
                bound = math.ceil(math.log1p(-conf) / math.log1p(-min(w**8, 1 - 1e-16))) if w**8 > 1e-16 else max_iters
                if min(max(bound, 1), max_iters) <= d or taken >= int(own[p]):
                    break
            assert int(got_best[p]) == b and torch.equal(got_F[p], F), p


def test_fundamental_search_syncs_do_not_depend_on_problems_or_rows():
    """Two rounds whatever the batch: the host syncs of fit_fundamentals are the same for one
    problem and for 48 problems of mixed inlier ratios, and for 1000 and 8000 rows."""
    from test_host_syncs import HostSyncCounter

    def syncs(P, N):
        pairs = [stereo_pair(N, outliers=0.2 + 0.5 * (i % 5) / 4, seed=i) for i in range(P)]
        k0 = torch.stack([torch.as_tensor(p["kpts0"]) for p in pairs])
        k1 = torch.stack([torch.as_tensor(p["kpts1"]) for p in pairs])
        with HostSyncCounter() as c:
            fit_fundamentals(k0, k1, threshold=1.5, seed=0)
        return sum(c.calls.values())

    counts = {(P, N): syncs(P, N) for P, N in ((1, 1000), (48, 1000), (1, 8000))}
    assert len(set(counts.values())) == 1, counts


def _volume_pair(n, seed=0, noise=0.5, outliers=0.3):
    """Points scattered in depth (no dominant plane) seen by two cameras; outliers uniform."""
    rng = np.random.default_rng(seed)
    W, H, f = 800, 600, 700.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    u, v, z = rng.uniform(0, W, n), rng.uniform(0, H, n), rng.uniform(8, 40, n)
    X = np.linalg.inv(K) @ np.stack([u, v, np.ones(n)]) * z
    X1 = X + np.array([-2.0, 0.2, 0.3])[:, None]
    p = K @ X1
    k0 = np.stack([u, v], 1) + rng.normal(0, noise, (n, 2))
    k1 = np.stack([p[0] / p[2], p[1] / p[2]], 1) + rng.normal(0, noise, (n, 2))
    bad = rng.random(n) < outliers
    k1[bad] = np.stack([rng.uniform(0, W, bad.sum()), rng.uniform(0, H, bad.sum())], 1)
    return torch.tensor(k0, dtype=torch.float32), torch.tensor(k1, dtype=torch.float32)


def test_plane_share_bounds_the_homography_search_where_no_plane_dominates(monkeypatch):
    """epipolar_local fits F first; the global homography's search then needs to find only a
    plane explaining ``plane_share`` of F's inliers (a per-problem ``min_inlier_ratio``), so in
    a scene without a dominant plane it stops long before ``max_iters``; ``plane_share=0``
    searches up to ``max_iters`` as before. The kept matches of this scene do not change."""
    import math

    from depthguided_torch.core import epipolar_local

    seen = []
    real_h = epipolar_local.fit_homographies
    monkeypatch.setattr(epipolar_local, "fit_homographies", lambda *a, **k: seen.append((k.get("min_inlier_ratio"), real_h(*a, **k))) or seen[-1][1])
    k0, k1 = _volume_pair(600, seed=2)
    full = dg.depth_guided_filter(k0, k1, strategy="epipolar_local", method="magsac++", seed=0, plane_share=0.0)
    ratio0, fit0 = seen.pop()
    assert torch.equal(ratio0, torch.zeros_like(ratio0)) and (fit0.num_iterations == 2000).all()
    out = dg.depth_guided_filter(k0, k1, strategy="epipolar_local", method="magsac++", seed=0)
    ratio, fit = seen.pop()
    # one problem per fit made (the seeded one only where the first leaves seeds unexplained: seed_cover)
    assert ratio.ndim == 1 and 1 <= len(ratio) <= 2 and ((ratio > 0.2) & (ratio <= 0.5)).all()  # half of F's inlier share (about 0.7)
    bound = torch.tensor([math.ceil(math.log(1e-3) / math.log(1 - r**4)) for r in ratio.tolist()])
    assert (fit.num_iterations <= bound).all() and (fit.num_iterations < 1000).all()
    assert torch.equal(out.inliers, full.inliers)


def test_depth_gain_compares_the_models_on_a_bounded_sample(monkeypatch):
    """Step 4's plain affine fits (is depth sharp?) run on at most ``_GAIN_SAMPLE`` candidates a
    problem, spread over its candidates, whose local fits come first (a second call fits the
    others from image 0, a third from image 1 only where image 0's disagrees); on a pair with
    exact depth the sample reaches the verdict of every candidate: the same masks as with no
    bound, and the same weights but where image 0 agrees outside the sample (its local ratio
    alone, not the smaller of the two: a lower score, still above 0.5)."""
    from depthguided_torch.core import consistency, epipolar_local

    pair = stereo_pair(900, seed=4)
    kw = {"point_depth0": pair["depth0"], "point_depth1": pair["depth1"], "strategy": "epipolar_local", "method": "magsac++", "seed": 0}
    seen = []
    real = consistency.local_affine_residuals

    def spy(*args, **kwargs):
        plain = kwargs["compare_plain"]
        seen.append((kwargs["queries"].sum(-1), plain.sum(-1) if isinstance(plain, torch.Tensor) else None))
        return real(*args, **kwargs)

    monkeypatch.setattr(consistency, "local_affine_residuals", spy)
    bounded = dg.depth_guided_filter(pair["kpts0"], pair["kpts1"], **kw)
    (sampled_both, compared_both), (others0, none0), (others1, none1) = seen
    # parallax_depth="auto": the sample in both views with the depth as given, then again with its
    # reciprocal, in one call (4 problems); the plain model on the first form's only
    sampled, compared = sampled_both[:2], compared_both[:2]
    assert torch.equal(sampled_both[2:], sampled) and (compared_both[2:] == 0).all()
    assert none0 is None and none1 is None and torch.equal(sampled, compared)  # the sample's fits compare the two models, the others' do not
    assert (others0[1] == 0) and (others1[0] == 0)  # the second call fits image 0's view only, the third image 1's
    assert (sampled[0] + others0[0] > epipolar_local._GAIN_SAMPLE) and 0 < others1[1] < others0[0] / 4  # image 1 where image 0 disagrees
    assert (compared <= epipolar_local._GAIN_SAMPLE).all() and (2 * compared > epipolar_local._GAIN_SAMPLE).all()  # every ceil(n / 256)-th
    monkeypatch.setattr(epipolar_local, "_GAIN_SAMPLE", 10**9)
    every = dg.depth_guided_filter(pair["kpts0"], pair["kpts1"], **kw)
    assert torch.equal(seen[3][1][:2], seen[3][0][:2]) and (seen[4][0] == 0).all() and (seen[5][0] == 0).all()  # no bound: all in the first call
    assert torch.equal(bounded.inliers, every.inliers)
    same = bounded.weights == every.weights
    assert same.float().mean() > 0.3 and (bounded.weights <= every.weights + 1e-12).all()
    assert torch.equal(bounded.weights > 0.5, every.weights > 0.5)


def test_abstaining_pairs_fit_no_local_model_beyond_the_sample(monkeypatch):
    """Step 5 reads the pair's coherence on the sample: in a pair whose matches do not share one
    local motion (points in a volume, no depth) the local check abstains, so no candidate beyond
    the sample is fitted, and every candidate of the gate is kept; a coherent pair in the same
    batch is fitted in full (from image 1 where image 0's fit disagrees), with the masks it gets
    alone."""
    from scenes import volume_scene

    from depthguided_torch.core import consistency

    vol, stereo = volume_scene(noise=0.7), stereo_pair(900, seed=4)
    assert vol["kpts0"].shape[0] > 2 * 256  # the sample is a part of the volume pair's candidates
    n = max(vol["kpts0"].shape[0], stereo["kpts0"].shape[0])
    pad = lambda x: torch.cat([x, x.new_zeros(n - x.shape[0], 2)])
    k0 = torch.stack([pad(vol["kpts0"].float()), pad(stereo["kpts0"].float())])
    k1 = torch.stack([pad(vol["kpts1"].float()), pad(stereo["kpts1"].float())])
    mask = torch.stack([torch.arange(n) < vol["kpts0"].shape[0], torch.arange(n) < stereo["kpts0"].shape[0]])
    seen = []
    real = consistency.local_affine_residuals

    def spy(*args, **kwargs):
        seen.append(kwargs["queries"].sum(-1))
        return real(*args, **kwargs)

    monkeypatch.setattr(consistency, "local_affine_residuals", spy)
    kw = {"strategy": "epipolar_local", "method": "magsac++", "seed": 0}
    both = dg.depth_guided_filter(k0, k1, mask=mask, **kw)
    rest0, rest1 = seen[1], seen[2]  # (2B,) each: image 0's view of each pair, then image 1's
    assert rest0[0] == rest0[2] == rest1[0] == rest1[2] == 0  # the volume pair abstains: nothing beyond its sample
    assert rest0[1] > 0 and rest0[3] == 0  # the stereo pair is judged in full from image 0 ...
    assert rest1[1] == 0 and rest1[3] < rest0[1]  # ... and from image 1 where image 0 disagrees
    alone = dg.depth_guided_filter(stereo["kpts0"], stereo["kpts1"], **kw)
    assert torch.equal(both.inliers[1, : stereo["kpts0"].shape[0]], alone.inliers)


def test_seeded_fits_run_only_where_the_first_fit_leaves_seeds_unexplained(monkeypatch):
    """Step 1 fits F on all matches first; the seeded F and H fits run only for the pairs whose
    all-matches F explains less than ``seed_cover`` of the seeds (elsewhere the seeded search,
    which samples and scores the seeds only, would find that model again). Where they are
    skipped the result is the one with both fits everywhere (``seed_cover`` above 1)."""
    from depthguided_torch.core import epipolar, epipolar_local

    f_problems, h_problems = [], []
    real_f, real_h = epipolar.fit_fundamentals, epipolar_local.fit_homographies
    monkeypatch.setattr(epipolar, "fit_fundamentals", lambda src, *a, **k: f_problems.append(src.shape[0]) or real_f(src, *a, **k))
    monkeypatch.setattr(epipolar_local, "fit_homographies", lambda src, *a, **k: h_problems.append(src.shape[0]) or real_h(src, *a, **k))
    pairs = [_volume_pair(600, seed=s) for s in (2, 3, 4)]
    k0, k1 = torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])
    both = dg.depth_guided_filter(k0, k1, strategy="epipolar_local", method="magsac++", seed=0, seed_cover=2.0)
    assert f_problems == [3, 3] and h_problems == [6]  # every pair: all matches, then the seeds
    f_problems.clear(), h_problems.clear()
    out = dg.depth_guided_filter(k0, k1, strategy="epipolar_local", method="magsac++", seed=0)
    assert f_problems == [3, 0] and h_problems == [3]  # clean pairs: the first fit explains their seeds
    assert torch.equal(out.inliers, both.inliers) and torch.equal(out.weights, both.weights)
    assert torch.equal(out.fundamental, both.fundamental) and torch.equal(out.homography, both.homography)
    f_problems.clear(), h_problems.clear()
    dg.depth_guided_filter(k0, k1, strategy="epipolar_local", method="magsac++", seed=0, seed_cover=1.0)
    assert f_problems[0] == 3 and 1 <= f_problems[1] <= 3 and h_problems == [3 + f_problems[1]]  # some seed is off every fit
    with pytest.raises(dg.InvalidInputError, match="seed_cover"):
        dg.depth_guided_filter(k0, k1, strategy="epipolar_local", seed_cover=-0.5)


def test_seed_cover_is_measured_at_the_pairs_noise_adaptive_gate(monkeypatch):
    """With 1.5 px keypoint noise a right all-matches F leaves many true seeds outside the fixed
    2 px gate; measured at the pair's noise-adaptive gate (the one the pair is judged by) it
    explains them, so the seeded fits are skipped: the same matches and fundamental matrices as
    with both fits everywhere (the seeded homography, which can win on a scene without a plane,
    moves the weights of the homography's inliers a little). With a fixed gate
    (``noise_sigmas=0``) the cover is read at that gate and the seeded fits run."""
    from depthguided_torch.core import epipolar

    f_problems = []
    real_f = epipolar.fit_fundamentals
    monkeypatch.setattr(epipolar, "fit_fundamentals", lambda src, *a, **k: f_problems.append(src.shape[0]) or real_f(src, *a, **k))
    pairs = [_volume_pair(600, seed=s, noise=1.5) for s in (2, 3, 4)]
    k0, k1 = torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])
    kw = {"strategy": "epipolar_local", "method": "magsac++", "seed": 0}
    out = dg.depth_guided_filter(k0, k1, **kw)
    assert f_problems == [3, 0]
    f_problems.clear()
    both = dg.depth_guided_filter(k0, k1, **kw, seed_cover=2.0)
    assert f_problems == [3, 3]
    assert torch.equal(out.inliers, both.inliers) and torch.equal(out.fundamental, both.fundamental)
    assert torch.allclose(out.weights, both.weights, atol=1e-3)
    f_problems.clear()
    dg.depth_guided_filter(k0, k1, **kw, noise_sigmas=0)
    assert f_problems == [3, 3]  # at the fixed gate the noise alone leaves seeds unexplained
