"""The "epipolar_local" strategy and its building blocks."""

import numpy as np
import pytest
import torch
from scenes import deep_volume_scene, scattered_depth_scene, two_plane_scene

import depthguided_torch as dg
from depthguided_torch.core.consistency import (
    local_affine_consistency,
    local_affine_residuals,
    neighbour_consensus,
)
from depthguided_torch.core.epipolar import fit_fundamentals, sampson_distance_sq
from depthguided_torch.core.neighbours import knn_indices
from depthguided_torch.evaluation.metrics import pair_metrics


def test_strategies_keep_paper_first_and_default():
    assert dg.STRATEGIES[0] == "paper" and dg.STRATEGIES[-1] == "epipolar_local"
    assert dg.DepthGuidedFilter().conf["strategy"] == "paper"


def test_fundamental_matrix_of_a_two_plane_scene():
    s = two_plane_scene(seed=1, outlier_fraction=0.3)
    fit = fit_fundamentals(s["kpts0"][None], s["kpts1"][None], threshold=1.5, seed=0)
    assert fit.success.all()
    inl, truth = fit.inliers[0], s["truth"]
    recall = (inl & truth).sum() / truth.sum()
    precision = (inl & truth).sum() / inl.sum()
    assert recall > 0.97 and precision > 0.9
    err = sampson_distance_sq(fit.F, s["kpts0"][None], s["kpts1"][None])[0].sqrt()
    assert err[truth].median() < 0.7


def test_fundamental_fails_cleanly_with_too_few_points():
    fit = fit_fundamentals(torch.rand(2, 7, 2) * 100, torch.rand(2, 7, 2) * 100, seed=0)
    assert not fit.success.any() and not fit.inliers.any()


def test_local_consistency_rejects_a_displaced_match():
    g = torch.Generator().manual_seed(0)
    k0 = torch.rand(1, 200, 2, generator=g) * 400
    k1 = k0 * 1.05 + torch.tensor([10.0, -4.0])
    k1[0, 7] += torch.tensor([15.0, 0.0])  # slides along a horizontal epipolar line
    cand = torch.ones(1, 200, dtype=torch.bool)
    ok = local_affine_consistency(k0, k1, cand, k0, k=12, tau=8.0)
    assert not ok[0, 7] and ok[0].sum() >= 195
    nn = knn_indices(k0, cand, 5)
    assert nn.shape == (1, 200, 5) and not (nn[0] == torch.arange(200)[:, None]).any()


def test_epipolar_local_beats_global_and_paper_on_two_planes():
    s = two_plane_scene(seed=2)
    kw = {"depth0": s["depth0"], "depth1": s["depth1"], "seed": 0, "method": "magsac++"}
    ours = pair_metrics(dg.depth_guided_filter(s["kpts0"], s["kpts1"], strategy="epipolar_local", **kw).inliers, s["truth"])
    paper = pair_metrics(dg.depth_guided_filter(s["kpts0"], s["kpts1"], **kw).inliers, s["truth"])
    assert ours.f1 >= paper.f1 - 1e-9 and ours.precision >= 0.98


def test_epipolar_local_batched_equals_single():
    scenes = [two_plane_scene(seed=s, n_inliers=n) for s, n in ((3, 800), (4, 600))]
    N = max(len(s["kpts0"]) for s in scenes)
    k0, k1 = torch.zeros(2, N, 2), torch.zeros(2, N, 2)
    mask = torch.zeros(2, N, dtype=torch.bool)
    for b, s in enumerate(scenes):
        n = len(s["kpts0"])
        k0[b, :n], k1[b, :n], mask[b, :n] = s["kpts0"], s["kpts1"], True
    flt = dg.DepthGuidedFilter(strategy="epipolar_local", seed=0)
    d0 = torch.stack([s["depth0"] for s in scenes])
    d1 = torch.stack([s["depth1"] for s in scenes])
    both = flt(k0, k1, d0, d1, mask=mask)
    for b, s in enumerate(scenes):
        single = flt(s["kpts0"], s["kpts1"], s["depth0"], s["depth1"])
        assert torch.equal(single.inliers, both.inliers[b, : len(s["kpts0"])])


def test_epipolar_local_options_are_checked():
    with pytest.raises(dg.InvalidInputError, match="neighbors"):
        dg.DepthGuidedFilter(strategy="epipolar_local", neighbors=0)
    with pytest.raises(dg.InvalidInputError, match="f_threshold"):
        dg.DepthGuidedFilter(strategy="epipolar_local", f_threshold=-1.0)
    with pytest.raises(dg.InvalidInputError, match="parallax_gain"):
        dg.DepthGuidedFilter(strategy="epipolar_local", parallax_gain=0.0)
    with pytest.raises(dg.InvalidInputError, match="extrapolation_ratio"):
        dg.DepthGuidedFilter(strategy="epipolar_local", extrapolation_ratio=-0.5)
    with pytest.raises(dg.InvalidInputError, match="planar_ratio"):
        dg.DepthGuidedFilter(strategy="epipolar_local", planar_ratio=1.5)
    assert dg.DepthGuidedFilter(strategy="epipolar_local", planar_ratio=None, extrapolation_ratio=0.0).conf["planar_ratio"] is None
    with pytest.raises(dg.InvalidInputError, match="parallax_depth must be one of"):
        dg.DepthGuidedFilter(strategy="epipolar_local", parallax_depth="disparity")


def test_neighbour_consensus_separates_true_from_random_matches():
    g = torch.Generator().manual_seed(1)
    k0 = torch.rand(1, 600, 2, generator=g) * 500
    k1 = k0 * 0.9 + torch.tensor([20.0, 5.0])
    false = torch.arange(600) % 3 == 0  # a third of the matches point anywhere
    k1[0, false] = torch.rand(int(false.sum()), 2, generator=g) * 500
    mask = torch.ones(1, 600, dtype=torch.bool)
    shared = neighbour_consensus(k0, k1, mask, k=20)[0]
    assert shared[~false].float().median() >= 8 and shared[false].float().median() <= 1
    padded = neighbour_consensus(k0, k1, torch.arange(600)[None] < 590, k=20)
    assert (padded[0, 590:] == 0).all()


def test_neighbour_consensus_of_some_queries_equals_the_full_count_there():
    """``queries``: the counts of those matches only (their neighbours still among all), 0 elsewhere."""
    g = torch.Generator().manual_seed(3)
    k0 = torch.rand(2, 500, 2, generator=g) * 500
    k1 = k0 * 0.95 + torch.tensor([15.0, -5.0])
    k1[:, ::4] = torch.rand(2, 125, 2, generator=g) * 500
    mask = torch.ones(2, 500, dtype=torch.bool)
    mask[1, 450:] = False
    queries = torch.rand(2, 500, generator=g) < 0.2
    full = neighbour_consensus(k0, k1, mask, k=20)
    some = neighbour_consensus(k0, k1, mask, k=20, queries=queries)
    asked = queries & mask
    assert asked.sum() > 100 and torch.equal(some[asked], full[asked])
    assert (some[~asked] == 0).all() and (full[asked] > 0).any()


def _seeded_fit_scene(n_in, n_out, seed):
    """A homography on one textured region (``n_in`` matches) among uniform false matches."""
    g = torch.Generator().manual_seed(seed)
    x0 = torch.rand(n_in + n_out, 2, generator=g) * torch.tensor([790.0, 590.0])
    H = torch.tensor([[0.9, 0.05, 30.0], [-0.04, 1.1, -20.0], [1e-4, 5e-5, 1.0]])
    x0[:n_in] = x0[:n_in] * 0.3 + torch.tensor([100.0, 100.0])
    x1 = torch.rand(n_in + n_out, 2, generator=g) * torch.tensor([790.0, 590.0])
    x1[:n_in] = dg.core.geometry.project(H[None], x0[None, :n_in])[0] + 0.5 * torch.randn(n_in, 2, generator=g)
    return x0, x1


def test_sampled_seed_counts_give_the_full_counts_results(monkeypatch):
    """With depth (and in verification's 2D mode) the consensus first counts an evenly spaced
    sample; pairs it settles skip the seeded fits, the others get every match's count. The
    masks equal those of counting every match (``_SEED_SAMPLE`` above the pair sizes), on a
    batch that holds a pair the sample settles, one it cannot (12 % inliers: seeded) and one
    small enough to be counted whole."""
    from depthguided_torch.core import epipolar_local as strategy_module

    s = two_plane_scene(seed=2)
    pairs = [(s["kpts0"], s["kpts1"]), _seeded_fit_scene(96, 704, 5), (s["kpts0"][:200], s["kpts1"][:200])]
    N = max(len(a) for a, _ in pairs)
    k0, k1 = torch.zeros(3, N, 2), torch.zeros(3, N, 2)
    mask = torch.zeros(3, N, dtype=torch.bool)
    for b, (a, c) in enumerate(pairs):
        k0[b, : len(a)], k1[b, : len(a)], mask[b, : len(a)] = a, c, True
    depth = torch.rand(3, N, generator=torch.Generator().manual_seed(0)) * 10 + 5
    calls = []
    sampled = strategy_module._seeds_where_needed

    def spy(conf, kpts0, kpts1, mask_, explained):
        seeds = sampled(conf, kpts0, kpts1, mask_, explained)
        calls.append(seeds)
        return seeds

    monkeypatch.setattr(strategy_module, "_seeds_where_needed", spy)
    run = lambda: dg.depth_guided_filter(k0, k1, mask=mask, point_depth0=depth, point_depth1=depth, strategy="epipolar_local",
                                          method="magsac++", seed=0)
    lazy = run()
    seeds = calls[-1]
    assert torch.equal(seeds[0], mask[0])  # settled: no seeded fits
    assert (seeds[1] != mask[1]).any() and (seeds[2] != mask[2]).any()  # counted: seeds of their own
    every_pair = dg.depth_guided_filter(k0, k1, mask=mask, point_depth0=depth, point_depth1=depth, strategy="epipolar_local",
                                        method="magsac++", seed=0, seed_cover=1.5)  # above 1: every pair's seeded fits run
    assert (calls[-1][0] != mask[0]).any()  # so none is settled
    monkeypatch.setattr(strategy_module, "_SEED_SAMPLE", 10**6)  # every pair counted whole
    full = run()
    assert torch.equal(lazy.inliers, full.inliers) and torch.equal(lazy.fundamental, full.fundamental)
    every_full = dg.depth_guided_filter(k0, k1, mask=mask, point_depth0=depth, point_depth1=depth, strategy="epipolar_local",
                                        method="magsac++", seed=0, seed_cover=1.5)
    assert torch.equal(every_pair.inliers, every_full.inliers)


def test_parallax_term_predicts_across_a_depth_edge():
    """Rectified stereo with a depth step: the disparity is affine in (normalised) depth. With a
    small depth weight, neighbourhoods straddle the step; the plane-plus-parallax model
    predicts the matches there, a plain affine map does not."""
    g = torch.Generator().manual_seed(2)
    x0 = torch.rand(1, 400, 2, generator=g) * 200
    depth = torch.where(x0[..., 0] > 100, torch.tensor(60.0), torch.tensor(40.0))
    x1 = x0.clone()
    x1[..., 0] -= 50.0 - 0.5 * depth  # disparity 30 px in front, 20 px behind
    cand = torch.ones(1, 400, dtype=torch.bool)
    feats = torch.cat([x0, 0.5 * depth[..., None]], -1)
    edge = (x0[0, :, 0] - 100).abs() < 8
    plain = local_affine_residuals(x0, x1, cand, feats, k=12)
    parallax = local_affine_residuals(x0, x1, cand, feats, k=12, regress_on=torch.cat([x0, depth[..., None]], -1))
    assert parallax.enough.all() and torch.quantile(parallax.err[0, edge], 0.95) < 0.1
    assert plain.err[0, edge].median() > 2.0


def test_seeded_global_fit_rescues_a_pair_with_few_inliers():
    """12 % inliers: 2000 hypotheses on all matches rarely find the homography; the
    neighbourhood-consensus seeds lift the inlier ratio."""
    g = torch.Generator().manual_seed(5)
    n_in, n_out = 96, 704
    x0 = torch.rand(n_in + n_out, 2, generator=g) * torch.tensor([790.0, 590.0])
    H = torch.tensor([[0.9, 0.05, 30.0], [-0.04, 1.1, -20.0], [1e-4, 5e-5, 1.0]])
    x1 = dg.core.geometry.project(H[None], x0[None])[0]
    x1[:n_in] += 0.5 * torch.randn(n_in, 2, generator=g)
    x0[:n_in] = x0[:n_in] * 0.3 + torch.tensor([100.0, 100.0])  # true matches on one textured region
    x1[:n_in] = dg.core.geometry.project(H[None], x0[None, :n_in])[0] + 0.5 * torch.randn(n_in, 2, generator=g)
    x1[n_in:] = torch.rand(n_out, 2, generator=g) * torch.tensor([790.0, 590.0])
    truth = torch.arange(n_in + n_out) < n_in
    depth = torch.ones(1, 600, 800)
    out = dg.depth_guided_filter(x0, x1, depth, depth, strategy="epipolar_local", method="magsac++", seed=0)
    m = pair_metrics(out.inliers.numpy(), truth.numpy())
    assert m.recall >= 0.9 and m.precision >= 0.95


@pytest.mark.slow
@pytest.mark.parametrize("depth_noise", [None, 0.5])
def test_epipolar_local_beats_the_fundamental_peer_on_motorcycle(depth_noise):
    pytest.importorskip("skimage")
    pytest.importorskip("cv2")
    from depthguided_torch.evaluation.datasets import motorcycle_pair
    from depthguided_torch.evaluation.peers import opencv_fundamental

    p = motorcycle_pair(depth_noise=depth_noise)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
    ours = pair_metrics(dg.depth_guided_filter(t(p.kpts0), t(p.kpts1), t(p.depth0), t(p.depth1), strategy="epipolar_local",
                                               method="magsac++", seed=0).inliers, p.truth)
    paper = pair_metrics(dg.depth_guided_filter(t(p.kpts0), t(p.kpts1), t(p.depth0), t(p.depth1), method="magsac++", seed=0).inliers, p.truth)
    peer = pair_metrics(opencv_fundamental(p, 1.5, 0), p.truth)
    # measured, ground-truth depth: paper recipe F1 0.887; epipolar_local 0.9745 (P 95.4, R 99.6);
    # the best peer, OpenCV's USAC_MAGSAC fundamental matrix at 1.5 px, 0.9715 (P 94.5, R 100).
    # Simulated monocular depth (S = 0.5) is blunt: epipolar_local keeps the peer's matches (a tie).
    assert ours.f1 >= peer.f1 - 1e-12 and ours.precision >= peer.precision - 0.005
    assert ours.f1 >= paper.f1 + 0.05
    if depth_noise is None:  # exact depth is sharp: a clear win, not a tie
        assert ours.f1 >= peer.f1 + 0.002


@pytest.mark.slow
def test_epipolar_local_matches_the_fundamental_peer_on_synthetic_scenes():
    pytest.importorskip("cv2")
    from depthguided_torch.evaluation.datasets import load_dataset
    from depthguided_torch.evaluation.metrics import macro_average
    from depthguided_torch.evaluation.peers import opencv_fundamental

    pairs = load_dataset("synthetic:3")
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
    ours = macro_average([pair_metrics(dg.depth_guided_filter(t(p.kpts0), t(p.kpts1), t(p.depth0), t(p.depth1),
                                                              strategy="epipolar_local", method="magsac++", seed=0).inliers, p.truth)
                          for p in pairs])
    peer = macro_average([pair_metrics(opencv_fundamental(p, 1.5, 0), p.truth) for p in pairs])
    # measured: equal on these 3 scenes (F1 0.9994 both); on all 20 scenes 0.9997 vs 0.9995 (README)
    assert ours["f1"] >= peer["f1"] - 1e-12 and ours["precision"] >= peer["precision"] - 0.005


def test_blunt_depth_keeps_true_matches_that_sharp_depth_would_reject():
    """With noisy depth the parallax term hurts the local predictions: the filter notices (its
    depth term no longer cuts the median error by parallax_gain) and rejects only decisive
    outliers. Forcing the sharp-depth tolerance (parallax_gain -> 0) loses true matches."""
    s = scattered_depth_scene()
    run = lambda d0, d1, **kw: dg.depth_guided_filter(s["kpts0"], s["kpts1"], point_depth0=d0, point_depth1=d1,
                                                      strategy="epipolar_local", method="magsac++", seed=0, **kw).inliers
    blunt = pair_metrics(run(s["noisy0"], s["noisy1"]), s["truth"])
    forced_sharp = pair_metrics(run(s["noisy0"], s["noisy1"], parallax_gain=1e-9), s["truth"])
    assert blunt.precision == 1.0 and blunt.recall >= 0.99  # measured: P 1.0, R 1.0
    assert forced_sharp.recall <= blunt.recall - 0.05  # measured: R 0.902
    # exact depth of a scene with parallax is sharp: the default behaves as the forced sharp mode
    exact, exact_sharp = run(s["depth"], s["depth"]), run(s["depth"], s["depth"], parallax_gain=1e-9)
    assert torch.equal(exact, exact_sharp) and not exact[~s["truth"]].any()


@pytest.mark.slow
def test_fundamental_refinement_reaches_ground_truth_accuracy():
    """On the synthetic scenes the refined F explains the true matches as well as the exact F
    (90th percentile of their Sampson distances within 10 %). Measured: 0.136-0.198 px vs
    0.132-0.191 px; before the MSAC-scored refinement urban_004 had 0.403 vs 0.179."""
    from depthguided_torch.evaluation.datasets import load_dataset

    skew = lambda t: np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    for p in load_dataset("synthetic:5"):
        m = p.meta
        R = m["R1"] @ m["R0"].T
        F_true = np.linalg.inv(m["K1"]).T @ skew(m["t1"] - R @ m["t0"]) @ R @ np.linalg.inv(m["K0"])
        k0, k1 = (torch.from_numpy(np.asarray(k, np.float64))[None] for k in (p.kpts0, p.kpts1))
        fit = fit_fundamentals(k0, k1, threshold=1.5, seed=0)
        truth = torch.from_numpy(p.truth)
        p90 = lambda F, k0=k0, k1=k1, truth=truth: sampson_distance_sq(F, k0, k1)[0].sqrt()[truth].quantile(0.9)
        assert fit.success.all() and p90(fit.F) <= 1.1 * p90(torch.from_numpy(F_true)[None]), p.name


@pytest.mark.parametrize("n", [0, 1, 5])
def test_epipolar_local_degenerate_input_is_well_formed(n):
    """No matches, one match, too few for a fundamental matrix: shaped results, with and without
    depth, batched with an empty pair beside a full one."""
    k0 = torch.rand(n, 2) * 100
    for kw in ({}, {"point_depth0": torch.rand(n), "point_depth1": torch.rand(n)}):
        r = dg.depth_guided_filter(k0, k0 + 1.0, strategy="epipolar_local", seed=0, **kw)
        assert r.inliers.shape == (n,) and r.inliers.dtype == torch.bool
    kb0, mask = torch.zeros(2, 40, 2), torch.zeros(2, 40, dtype=torch.bool)
    kb0[0], mask[0] = torch.rand(40, 2) * 300, True
    d = torch.rand(2, 40)
    r = dg.depth_guided_filter(kb0, kb0 + 5.0, mask=mask, point_depth0=d, point_depth1=d, strategy="epipolar_local", seed=0)
    assert r.inliers.shape == (2, 40) and not r.inliers[1].any() and r.inliers[0].sum() >= 38


@pytest.mark.parametrize("strategy", ["epipolar_local", "paper"])
def test_filter_without_gradients_runs_in_inference_mode_and_returns_normal_tensors(strategy):
    # nothing to differentiate: the filter runs in inference mode, with the arithmetic of the
    # differentiable run (equal masks and weights) and normal tensors out, usable by autograd
    s = two_plane_scene(seed=5)
    kw = {"depth0": s["depth0"], "depth1": s["depth1"], "seed": 0, "strategy": strategy}
    plain = dg.depth_guided_filter(s["kpts0"], s["kpts1"], **kw)
    k0 = s["kpts0"].clone().requires_grad_(True)
    tracked = dg.depth_guided_filter(k0, s["kpts1"], **kw)
    assert tracked.weights.requires_grad and not plain.weights.requires_grad
    assert torch.equal(plain.inliers, tracked.inliers)
    assert torch.equal(plain.weights, tracked.weights.detach())
    for name in ("inliers", "weights", "labels0", "homographies", "num_clusters"):
        assert not getattr(plain, name).is_inference(), name
    scale = torch.ones((), requires_grad=True)
    (plain.weights * scale).sum().backward()  # an inference tensor would refuse to be saved
    assert scale.grad is not None and float(scale.grad) == pytest.approx(float(plain.weights.sum()))
    with torch.inference_mode():  # a caller's own inference mode is kept
        assert dg.depth_guided_filter(s["kpts0"], s["kpts1"], **kw).weights.is_inference()


def test_without_the_2d_local_check_the_gate_decides_alone():
    """``local_without_depth=False``: a pair without depth keeps exactly its epipolar gate's
    candidates (what an unbounded local tolerance would keep: a superset of the default's), with
    the gate's soft scores; a pair with depth is unchanged; the option must be a bool."""
    s = two_plane_scene(seed=2)
    kw = {"strategy": "epipolar_local", "seed": 0, "method": "magsac++"}
    default = dg.depth_guided_filter(s["kpts0"], s["kpts1"], **kw)
    gate = dg.depth_guided_filter(s["kpts0"], s["kpts1"], local_without_depth=False, **kw)
    unbounded = dg.depth_guided_filter(s["kpts0"], s["kpts1"], local_tolerance=1e9, **kw)
    assert torch.equal(gate.inliers, unbounded.inliers)
    assert bool((gate.inliers | ~default.inliers).all()) and gate.inliers.sum() > default.inliers.sum()  # the check vetoed some
    assert ((gate.weights > 0.5) == gate.inliers).float().mean() >= 0.99
    with_depth = dict(depth0=s["depth0"], depth1=s["depth1"], **kw)
    assert torch.equal(dg.depth_guided_filter(s["kpts0"], s["kpts1"], **with_depth).inliers,
                       dg.depth_guided_filter(s["kpts0"], s["kpts1"], local_without_depth=False, **with_depth).inliers)
    with pytest.raises(dg.InvalidInputError, match="local_without_depth must be a bool"):
        dg.DepthGuidedFilter(strategy="epipolar_local", local_without_depth=0)
    with pytest.raises(dg.InvalidInputError, match="plane_support must be a number in"):
        dg.DepthGuidedFilter(strategy="epipolar_local", plane_support=1.5)


def _recall_precision(out, truth):
    tp = int((out.inliers & truth).sum())
    return tp / int(truth.sum()), tp / max(int(out.inliers.sum()), 1)


def test_parallax_term_in_inverse_depth_keeps_a_deep_volume():
    """The plane-plus-parallax local model is exact in inverse depth (``x' ~ H x + e' / Z``). With
    depth ``Z`` as given, a neighbourhood spanning depths in a ratio of 4 misses its own true
    matches (11 % of them lost on this scene); ``parallax_depth="auto"`` (the default) fits the
    pair's sample both ways and takes the reciprocal there, and keeps the depth as given where
    it is inverse depth already: both inputs then keep every true match."""
    s = deep_volume_scene(n=5000, seed=0)
    truth = s["truth"]
    run = lambda a, b, form: dg.depth_guided_filter(s["kpts0"], s["kpts1"], point_depth0=a, point_depth1=b, strategy="epipolar_local",
                                                    seed=0, parallax_depth=form)
    z, inv = (s["depth0"], s["depth1"]), (1 / s["depth0"], 1 / s["depth1"])
    given_z = _recall_precision(run(*z, "given"), truth)
    assert given_z[0] < 0.95  # the misfit this option is for
    for depth in (z, inv):
        recall, precision = _recall_precision(run(*depth, "auto"), truth)
        assert recall >= 0.995 and precision >= 0.995
    assert _recall_precision(run(*z, "inverse"), truth)[0] >= 0.995
    # inverse depth given: "auto" keeps it as given, where "inverse" would take its reciprocal
    auto_inv, given_inv = run(*inv, "auto"), run(*inv, "given")
    assert torch.equal(auto_inv.inliers, given_inv.inliers)


def test_parallax_depth_of_signed_depth_is_the_depth_as_given():
    """A reciprocal of signed values means nothing: a pair with a valid depth <= 0 keeps the
    depth as given in its parallax term, whatever ``parallax_depth`` says; its batch-mate is
    unaffected."""
    s = two_plane_scene(n_inliers=300, seed=5)
    d0 = torch.rand(len(s["kpts0"]), generator=torch.Generator().manual_seed(0)) * 20 - 5  # some negative
    d1 = d0 + 1
    given = dg.depth_guided_filter(s["kpts0"], s["kpts1"], point_depth0=d0, point_depth1=d1, strategy="epipolar_local", seed=0,
                                   parallax_depth="given")
    for form in ("auto", "inverse"):
        out = dg.depth_guided_filter(s["kpts0"], s["kpts1"], point_depth0=d0, point_depth1=d1, strategy="epipolar_local", seed=0,
                                     parallax_depth=form)
        assert torch.equal(out.inliers, given.inliers) and torch.equal(out.weights, given.weights)
