"""verify_pairs, the per-batch verification: configurations as COLMAP decides them, F / E / H,
batching, bad input."""

import numpy as np
import pytest
import torch

from depthguided_torch.sfm.errors import BadMatchesError, SfmInputError
from depthguided_torch.sfm.verify import PairInput, verify_pairs

K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])


def _rot(ax, ay):
    cx, sx, cy, sy = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)
    return np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])


def _pair(seed, n=400, outliers=0.3, planar=False, noise=0.3):
    """Two views of points in a volume (or on a plane) with shuffled outlier matches; returns the
    PairInput, the true-match mask over its matches and (R, t) of camera 1."""
    rng = np.random.default_rng(seed)
    if planar:
        X = np.c_[rng.uniform(-3, 3, (n, 2)), np.full(n, 10.0)]
    else:
        X = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(6, 14, n)]
    R, t = _rot(0.02, -0.08), np.array([1.0, 0.05, 0.1])
    project = lambda P: (P @ K.T)[:, :2] / (P @ K.T)[:, 2:]
    x0, x1 = project(X), project(X @ R.T + t)
    x0 += rng.normal(0, noise, x0.shape)
    x1 += rng.normal(0, noise, x1.shape)
    matches = np.stack([np.arange(n), np.arange(n)], -1)
    bad = rng.random(n) < outliers
    matches[bad, 1] = rng.permutation(np.nonzero(bad)[0])
    true = matches[:, 0] == matches[:, 1]
    depth0 = X[:, 2].astype(np.float32)
    depth1 = (X @ R.T + t)[:, 2].astype(np.float32)
    return PairInput(x0, x1, matches, name=f"pair{seed}"), true, (R, t), (depth0, depth1)


def test_configurations_follow_colmaps_rules():
    general, true_g, (R, t), _ = _pair(0)
    planar, true_p, _, _ = _pair(1, planar=True)
    calibrated = PairInput(general.kpts0, general.kpts1, general.matches, K0=K, K1=K, name="calibrated")
    few = PairInput(general.kpts0, general.kpts1, general.matches[:10], name="few")
    res = verify_pairs([general, planar, calibrated, few], device="cpu")
    g, p, c, f = res
    assert g.config == "UNCALIBRATED" and g.E is None and g.F is not None and g.H is not None
    assert p.config == "PLANAR_OR_PANORAMIC"
    assert c.config == "CALIBRATED" and c.E is not None
    assert f.config == "DEGENERATE" and f.num_inliers == 0 and f.inlier_matches.shape == (0, 2) and f.F is None
    for r, true in ((g, true_g), (p, true_p)):
        assert r.inlier_mask.shape == true.shape
        assert (r.inlier_mask & true).sum() / r.inlier_mask.sum() > 0.97
        assert (r.inlier_mask & true).sum() / true.sum() > 0.6
        assert r.num_inliers == len(r.inlier_matches) == r.inlier_mask.sum()
    # E is the true essential matrix up to scale and sign: [t]x R
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E_true = tx @ R
    E_true /= np.linalg.norm(E_true)
    assert min(np.linalg.norm(c.E - E_true), np.linalg.norm(c.E + E_true)) < 0.03
    # F: the epipolar constraint holds on the kept matches
    x0 = np.c_[general.kpts0[c.inlier_matches[:, 0]], np.ones(c.num_inliers)]
    x1 = np.c_[general.kpts1[c.inlier_matches[:, 1]], np.ones(c.num_inliers)]
    l1 = x0 @ c.F.T
    assert np.median(np.abs((x1 * l1).sum(1)) / np.linalg.norm(l1[:, :2], axis=1)) < 1.0


def test_exact_intrinsics_make_noisy_pairs_calibrated():
    """At 1 px noise E (fitted on the manifold) explains as many kept matches as F: CALIBRATED,
    with E near the true one (a projected linear E alone failed this on wide-angle pairs)."""
    for seed in (6, 7, 8):
        g, _, (R, t), _ = _pair(seed, noise=1.0)
        c = verify_pairs([PairInput(g.kpts0, g.kpts1, g.matches, K0=K, K1=K)], device="cpu")[0]
        assert c.config == "CALIBRATED", c.stats
        assert c.stats["n_E"] >= 0.98 * c.stats["n_F"]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        E_true = tx @ R / np.linalg.norm(tx @ R)
        assert min(np.linalg.norm(c.E - E_true), np.linalg.norm(c.E + E_true)) < 0.03


def test_a_pair_does_not_depend_on_its_batch():
    a, *_ = _pair(2)
    b, *_ = _pair(3, n=150)
    alone = verify_pairs([a], device="cpu")[0]
    together = verify_pairs([b, a], device="cpu")[1]
    np.testing.assert_array_equal(alone.inlier_mask, together.inlier_mask)
    assert alone.config == together.config


def test_depth_per_keypoint_and_maps_reach_the_filter():
    pair, _true, _, (d0, d1) = _pair(4)
    # per-keypoint depth (indexed by keypoint, not by match)
    with_depth = PairInput(pair.kpts0, pair.kpts1, pair.matches, depth0=d0, depth1=d1)
    r = verify_pairs([with_depth], device="cpu")[0]
    assert r.depth_used
    assert not verify_pairs([pair], device="cpu")[0].depth_used
    half = PairInput(pair.kpts0, pair.kpts1, pair.matches, depth0=d0)  # one image only: 2D mode
    assert not verify_pairs([half], device="cpu")[0].depth_used
    dmap = PairInput(pair.kpts0[:5] * 0 + 2, pair.kpts1[:5] * 0 + 2, np.zeros((0, 2), np.int64), depth0=np.ones((4, 4)), depth1=np.ones((4, 4)))
    empty = verify_pairs([dmap], device="cpu")[0]
    assert empty.config == "DEGENERATE" and empty.num_matches == 0
    # a map must cover its matched keypoints (a model's 64x48 output for a larger image is refused,
    # not read as "no depth" for every keypoint beyond it); one covering them is sampled
    k0, k1 = pair.kpts0 - pair.kpts0.min(0) + 1, pair.kpts1 - pair.kpts1.min(0) + 1  # the generator's points spill out of the image
    W, H = (np.ceil(np.maximum(k0.max(0), k1.max(0))) + 1).astype(int)
    small = PairInput(k0, k1, pair.matches, depth0=np.ones((48, 64)), depth1=np.ones((H, W)))
    with pytest.raises(SfmInputError, match=r"the depth map of image 0 \(64x48\) does not cover its matched keypoints"):
        verify_pairs([small], device="cpu")
    covering = verify_pairs([PairInput(k0, k1, pair.matches, depth0=np.ones((H, W)), depth1=np.ones((H, W)))], device="cpu")[0]
    assert covering.depth_used


def test_bad_pairs_are_refused():
    pair, *_ = _pair(5, n=50)
    with pytest.raises(BadMatchesError, match="outside the 50 keypoints of image 1"):
        verify_pairs([PairInput(pair.kpts0, pair.kpts1, pair.matches + np.array([0, 1]))], device="cpu")
    with pytest.raises(BadMatchesError, match="integer"):
        verify_pairs([PairInput(pair.kpts0, pair.kpts1, pair.matches.astype(float))], device="cpu")
    with pytest.raises(SfmInputError, match="filter_conf must not hold 'threshold'"):
        verify_pairs([pair], device="cpu", filter_conf={"threshold": 2.0})
    with pytest.raises(SfmInputError, match="strategy"):
        verify_pairs([pair], device="cpu", strategy="nope")
    with pytest.raises(ValueError, match="unknown options"):
        verify_pairs([pair], device="cpu", filter_conf={"colour": 1})
    if not torch.cuda.is_available():
        with pytest.raises(SfmInputError, match="CUDA is not available"):
            verify_pairs([pair], device="cuda")


def test_missing_extra_is_named(monkeypatch, tmp_path):
    import sys

    import depthguided_torch as dg

    monkeypatch.setitem(sys.modules, "pycolmap", None)
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(ImportError, match=r"pip install depthguided_torch\[sfm\]"):
        dg.verify_colmap_database(tmp_path / "db.db", device="cpu")
    (tmp_path / "p.txt").write_text("a b\n")
    for name in ("f.h5", "m.h5"):
        (tmp_path / name).write_bytes(b"")
    with pytest.raises(ImportError, match=r"pip install depthguided_torch\[sfm\].*h5py"):
        dg.verify_hloc(tmp_path / "f.h5", tmp_path / "m.h5", tmp_path / "p.txt", tmp_path / "o.h5", device="cpu")


def test_depth_folder_matches_names_and_stretches_maps(tmp_path):
    import depthguided_torch as dg
    from depthguided_torch.sfm.image_depth import (
        DepthFolder,
        MissingDepthError,
        depth_at_keypoints,
    )

    (tmp_path / "seq").mkdir()
    # a map of half the image's size whose value is its column: x_map = (x + 0.5) / 2 - 0.5
    dg.save_depth(str(tmp_path / "seq" / "0001.npy"), np.tile(np.arange(1, 51, dtype=np.float32), (40, 1)))
    dg.save_depth(str(tmp_path / "0002.pfm"), np.ones((80, 100), np.float32))
    folder = DepthFolder(tmp_path)
    assert folder.path("seq/0001.jpg") == str(tmp_path / "seq" / "0001.npy")
    assert folder.path("other/0002.jpg") == str(tmp_path / "0002.pfm")  # by the file name's stem
    with pytest.raises(MissingDepthError, match="seq/0003.jpg"):
        folder.path("seq/0003.jpg")
    kpts = np.array([[9.5, 3.0], [39.5, 70.0], [200.0, 10.0]])
    d = folder("seq/0001.jpg", kpts, (100, 80))
    np.testing.assert_allclose(d[:2], [(9.5 + 0.5) / 2 - 0.5 + 1, (39.5 + 0.5) / 2 - 0.5 + 1], rtol=1e-5)
    assert np.isnan(d[2])  # outside the image
    same = depth_at_keypoints(torch.ones(80, 100), kpts[:2], (100, 80))
    np.testing.assert_allclose(same, [1, 1])


def _refit_instead(monkeypatch):
    """Make verify_pairs ignore the filter's global models and fit F and H robustly on the kept
    matches, as it did before it reused them."""
    import dataclasses

    from depthguided_torch.sfm import verify as verify_mod

    real = verify_mod._global_models
    monkeypatch.setattr(verify_mod, "_global_models",
                        lambda out, *a: real(dataclasses.replace(out, fundamental=None, homography=None), *a))


def test_the_filters_models_agree_with_a_refit_on_the_kept_matches(monkeypatch):
    """epipolar_local's F and H, reported instead of a second robust fit: the same
    configurations, and inlier counts within a few matches of a refit's (H's where a plane
    explains half of F's inliers: the filter's search for H stops where none can; F's and E's
    but on the planar pair, where no F is determined)."""
    pairs = []
    for seed, kw in ((0, {}), (1, {"planar": True}), (6, {"noise": 1.0}), (9, {"outliers": 0.6})):
        p, _, _, (d0, d1) = _pair(seed, **kw)
        pairs.append(PairInput(p.kpts0, p.kpts1, p.matches, K0=K, K1=K, name=f"K{seed}"))
        pairs.append(PairInput(p.kpts0, p.kpts1, p.matches, name=f"2D{seed}"))
        pairs.append(PairInput(p.kpts0, p.kpts1, p.matches, depth0=d0, depth1=d1, name=f"depth{seed}"))
    reused = verify_pairs(pairs, device="cpu")
    _refit_instead(monkeypatch)
    refit = verify_pairs(pairs, device="cpu")
    for a, b in zip(reused, refit):
        assert a.config == b.config, (a.name, a.stats, b.stats)
        np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)  # the filter's kept matches either way
        n = a.stats["n_kept"]
        # F is not determined by a plane (any epipole fits it): on the planar pair two fits agree on H only
        planar = a.config == "PLANAR_OR_PANORAMIC"
        assert abs(a.stats["n_F"] - b.stats["n_F"]) <= max(2, 0.01 * n) or planar, (a.name, a.stats, b.stats)
        # the filter searches H only for a plane that explains plane_share (0.5) of F's inliers:
        # where none does, both homographies are weak (far from COLMAP's PLANAR ratio, 0.8)
        weak = max(a.stats["n_H"], b.stats["n_H"]) < 0.5 * a.stats["n_F"]
        assert abs(a.stats["n_H"] - b.stats["n_H"]) <= max(3, 0.05 * n) or weak, (a.name, a.stats, b.stats)
        if a.E is not None and not planar:
            assert abs(a.stats["n_E"] - b.stats["n_E"]) <= max(2, 0.01 * n), (a.name, a.stats, b.stats)
            # two estimates from the same noisy matches (K6: 1 px of noise, 0.022 apart)
            assert min(np.linalg.norm(a.E - b.E), np.linalg.norm(a.E + b.E)) < 0.03
        assert a.stats["n_F"] >= 0.97 * n or a.config == "PLANAR_OR_PANORAMIC", (a.name, a.stats)


def test_the_paper_recipe_still_fits_f_and_h_on_the_kept_matches():
    general, *_ = _pair(0)
    planar, *_ = _pair(1, planar=True)
    g, p = verify_pairs([general, planar], strategy="paper", device="cpu")
    assert g.config == "UNCALIBRATED" and g.F is not None and g.stats["n_F"] >= 0.95 * g.stats["n_kept"]
    assert p.config == "PLANAR_OR_PANORAMIC"


def test_epipolar_local_exposes_its_global_models():
    from depthguided_torch import depth_guided_filter
    from depthguided_torch.core.epipolar import sampson_distance_sq
    from depthguided_torch.core.geometry import transfer_error_sq

    a, true, _, _ = _pair(0)
    b, *_ = _pair(1, planar=True)
    k0 = torch.tensor(np.stack([a.kpts0[a.matches[:, 0]], b.kpts0[b.matches[:, 0]]]), dtype=torch.float32)
    k1 = torch.tensor(np.stack([a.kpts1[a.matches[:, 1]], b.kpts1[b.matches[:, 1]]]), dtype=torch.float32)
    mask = torch.ones(3, 400, dtype=torch.bool)
    mask[2, 5:] = False  # a pair of 5 matches: no F (NaN), a homography
    k0, k1 = torch.cat([k0, k0[:1]]), torch.cat([k1, k1[:1]])
    out = depth_guided_filter(k0, k1, mask=mask, strategy="epipolar_local", method="magsac++", seed=0)
    F, H = out.fundamental, out.homography
    assert F.shape == H.shape == (3, 3, 3) and not F.requires_grad
    assert torch.isfinite(F[:2]).all() and torch.isnan(F[2]).all() and torch.isfinite(H[2]).all()
    # every kept match is a candidate of the gate: near F's epipolar lines (the gate is at most
    # 1.5 threshold) or a homography inlier
    near_f = sampson_distance_sq(F[:2].double(), k0[:2].double(), k1[:2].double()) <= 4.5 ** 2
    near_h = transfer_error_sq(H[:2].double(), k0[:2].double(), k1[:2].double()) <= 9.0
    assert bool((out.inliers[:2] <= (near_f | near_h)).all())
    assert (out.inliers[0] & torch.from_numpy(true)).sum() / out.inliers[0].sum() > 0.97
    single = depth_guided_filter(k0[0], k1[0], strategy="epipolar_local", method="magsac++", seed=0)
    assert single.fundamental.shape == (3, 3) and torch.allclose(single.fundamental, F[0])
    paper = depth_guided_filter(k0[0], k1[0], strategy="paper", seed=0)
    assert paper.fundamental is None and paper.homography is None
    clusters = depth_guided_filter(k0, k1, mask=mask, strategy="epipolar_local", method="magsac++", seed=0, return_clusters=True)
    assert torch.equal(clusters.fundamental.nan_to_num(), F.nan_to_num()) and torch.equal(clusters.homography, H)


def test_verification_options_are_defined_once_and_checked_first(tmp_path):
    """verify_colmap_database, verify_hloc and verify_hloc_on_ray take the options of VerifyOptions,
    list them in their signatures, and name an unknown or bad option before reading anything."""
    import dataclasses
    import inspect

    import depthguided_torch as dg
    from depthguided_torch.distributed.ray_verify import verify_hloc_on_ray
    from depthguided_torch.sfm.options import VerifyOptions

    fields = {f.name: f.default for f in dataclasses.fields(VerifyOptions)}
    nowhere = tmp_path / "nowhere"
    calls = {"verify_colmap_database": lambda **kw: dg.verify_colmap_database(nowhere, **kw),
             "verify_hloc": lambda **kw: dg.verify_hloc(nowhere, nowhere, nowhere, tmp_path / "out.h5", **kw),
             "verify_hloc_on_ray": lambda **kw: verify_hloc_on_ray(nowhere, nowhere, nowhere, tmp_path / "out.h5", **kw)}
    for name, fn in (("verify_colmap_database", dg.verify_colmap_database), ("verify_hloc", dg.verify_hloc),
                     ("verify_hloc_on_ray", verify_hloc_on_ray)):
        params = inspect.signature(fn).parameters
        for key, default in fields.items():
            assert params[key].kind is inspect.Parameter.KEYWORD_ONLY
            assert params[key].default == (False if (name, key) == ("verify_hloc_on_ray", "progress") else default)
        with pytest.raises(SfmInputError, match=f"{name}: unknown option 'colour'"):
            calls[name](colour=1)
        with pytest.raises(SfmInputError, match=r"unknown options \['colour'\]"):
            calls[name](filter_conf={"colour": 1})
        with pytest.raises(SfmInputError, match="filter_conf must not hold 'threshold'"):
            calls[name](filter_conf={"threshold": 2.0})
        with pytest.raises(ValueError, match="batch_size"):
            calls[name](batch_size=0)
        with pytest.raises(ValueError, match="batch_matches"):
            calls[name](batch_matches=0)
        with pytest.raises(SfmInputError, match="undistort must be a bool"):
            calls[name](undistort="no")
        with pytest.raises(SfmInputError, match="strategy"):
            calls[name](strategy="best")
        with pytest.raises(SfmInputError, match="one depth source"):
            calls[name](depth_dir=tmp_path, point_depth=lambda *a: None)
    opts = VerifyOptions.parse({"threshold": 2.0}, "test")
    assert opts.verify_kwargs() == {"strategy": "epipolar_local", "method": "magsac++", "threshold": 2.0,
                                    "min_num_inliers": 15, "seed": 0, "filter_conf": None, "calibrated_search": True}


@pytest.mark.slow
def test_a_pairs_essential_matrix_does_not_depend_on_its_batch(tmp_path):
    """The refinement of E runs until each pair has converged (up to ``_LM_ITERS`` steps): on
    this scene a pair whose linear E starts far from the minimum needed 12-15 steps, and with at
    most 10 its E was 1.8 degrees off in one batching (batches of 16) and 0.03 in others."""
    pycolmap = pytest.importorskip("pycolmap")
    from depthguided_torch import verify_colmap_database
    from depthguided_torch.evaluation.colmap_scenes import (
        exact_depth,
        synthetic_database,
    )

    base = tmp_path / "base.db"
    rec = synthetic_database(str(base), images=12, points=900, inlier_ratio=0.55, noise=0.7, seed=2)
    depth = exact_depth(rec)
    found = []
    for name, batching in (("sixteen", {"batch_size": 16, "batch_matches": 10**9}), ("alone", {"batch_size": 1})):
        path = tmp_path / f"{name}.db"
        path.write_bytes(base.read_bytes())
        verify_colmap_database(path, point_depth=lambda n, k, wh: depth[n], processes=1, progress=False, **batching)
        with pycolmap.Database.open(str(path)) as db:
            ids, geometries = db.read_two_view_geometries()
        found.append({i: g for i, g in zip(ids, geometries)})
    sixteen, alone = found
    assert set(sixteen) == set(alone) and len(alone) == 66
    for i, g in alone.items():
        h = sixteen[i]
        np.testing.assert_array_equal(np.asarray(g.inlier_matches), np.asarray(h.inlier_matches))
        E, E2 = np.asarray(g.E), np.asarray(h.E)
        assert min(np.abs(E - E2).max(), np.abs(E + E2).max()) < 1e-6, i


def test_batches_hold_at_most_batch_size_pairs_and_batch_matches_matches():
    """Small pairs share a batch (its call's fixed cost is most of theirs), a pair above the budget
    is a batch of its own, and a pool's workers get two batches each where the pairs allow."""
    from depthguided_torch.sfm.drivers import _batches

    items, counts = list(range(10)), [100, 5000, 300, 300, 20000, 50, 50, 7000, 900, 10]
    batches = _batches(items, counts, batch_size=3, batch_matches=8000)
    assert sorted(i for b in batches for i in b) == items  # every pair once
    for b in batches:
        assert 1 <= len(b) <= 3 and (len(b) == 1 or sum(counts[i] for i in b) <= 8000)
    assert [4] in batches and [1] not in batches  # 20000 alone; 5000 shares
    assert len(_batches(list(range(100)), [50] * 100, 256, 20000)) == 1
    assert [len(b) for b in _batches(list(range(100)), [50] * 100, 256, 20000, workers=2)] == [25] * 4
    assert [len(b) for b in _batches(list(range(40)), [1300] * 40, 256, 20000)] == [15, 15, 10]
    # the default budget: pairs of 1,304 matches (pycolmap's 24-image scenes) go 46 to a batch,
    # and a 2-worker pool's 276 pairs make 6 even batches (3 a worker)
    from depthguided_torch.sfm.options import VerifyOptions
    default = VerifyOptions().batch_matches
    assert [len(b) for b in _batches(list(range(276)), [1304] * 276, 256, default, workers=2)] == [46] * 6
    with pytest.raises(ValueError, match="batch_matches"):
        _batches(items, counts, 3, 0)


def test_the_command_lines_batch_defaults_are_the_apis():
    """``--batch-size`` / ``--batch-matches`` default to ``VerifyOptions``' values (and so to
    ``plan_hloc``'s): the command line imports no sfm module to build its parser."""
    import argparse
    import inspect

    from depthguided_torch.cli.verify import add_sfm_options
    from depthguided_torch.sfm.drivers import plan_hloc
    from depthguided_torch.sfm.options import VerifyOptions

    p = argparse.ArgumentParser()
    add_sfm_options(p)
    ns = p.parse_args([])
    params = inspect.signature(plan_hloc).parameters
    assert ns.batch_size == VerifyOptions.batch_size == params["batch_size"].default
    assert ns.batch_matches == VerifyOptions.batch_matches == params["batch_matches"].default


@pytest.mark.slow
def test_a_plane_dominated_pair_keeps_its_matches_off_the_plane():
    """Rendered urban pair 2: 98.5 % of its true matches lie on the ground plane. The filter's 2D
    mode takes it as planar and keeps only the plane's matches (``planar_ratio`` 0.95), and the
    relative pose from them falls into the planar ambiguity; verify keeps the matches off the
    plane too (``VERIFY_FILTER_DEFAULTS``: ``planar_ratio=1.0``) and the pose holds."""
    from depthguided_torch.evaluation.datasets import load_synthetic
    from depthguided_torch.evaluation.pose import kept_pose_error, pair_pose

    pair = next(load_synthetic(1, first_seed=2))
    K0, K1, _, _ = pair_pose(pair)
    n = len(pair.kpts0)
    inputs = [PairInput(pair.kpts0, pair.kpts1, np.c_[np.arange(n), np.arange(n)], K0=K0, K1=K1)]
    # COLMAP's rules alone (no calibrated search, whose plane rule would add the matches off the
    # plane that the rigid motion explains: 2 of them here)
    planar = verify_pairs(inputs, device="cpu", seed=0, filter_conf={"planar_ratio": None}, calibrated_search=False)[0]
    kept = verify_pairs(inputs, device="cpu", seed=0)[0]
    assert planar.num_inliers == planar.stats["n_H"]  # the plane's matches only
    assert kept.num_inliers >= kept.stats["n_H"] + 10
    assert (kept.inlier_mask & ~pair.truth).sum() <= 3  # 2 before the plane rule of the calibrated search (session 32), which adds 1
    assert kept_pose_error(pair, kept.inlier_mask)["error"] < 2.0
    assert kept.config == planar.config == "PLANAR_OR_PANORAMIC"


@pytest.mark.slow
def test_the_rendered_scenes_benchmark_runs_and_writes_its_table(tmp_path, capsys):
    import json

    from benchmark_scripts import load_benchmark_script

    bench = load_benchmark_script("bench_verify_scenes.py", "bench_verify_scenes")
    out = tmp_path / "s.json"
    assert bench.main(["--datasets", "synthetic:1", "--colmap-runs", "2", "--out", str(out)]) == 0
    (res,) = json.loads(out.read_text())["results"]
    assert res["pairs"] == 1 and list(res["rows"]) == [bench.COLMAP, *bench.OURS, *bench.COLMAP_RULES]
    for row in res["rows"].values():
        assert 0.9 < row["recall"] <= 1 and 0 <= row["auc10"] <= 100 and sum(row["configs"].values()) == 1
    assert len(res["rows"][bench.COLMAP]["auc10_runs"]) == 2
    # the rendered urban pair has no rival rigid motion: at either ratio the decidable pairs are all
    # pairs, and their figures those of the whole set
    (name,) = res["decidable"]["support"]
    support = res["decidable"]["support"][name]
    assert support["alternative_support"] < 0.9 * support["true_support"]
    assert list(res["decidable"]["ratios"]) == ["1", "0.9"]
    for entry in res["decidable"]["ratios"].values():
        assert entry["pairs"] == 1 and entry["left_out"] == [] and list(entry["rows"]) == list(res["rows"])
        for label, row in entry["rows"].items():
            for key in ("precision", "recall", "auc10", "recall_minus_colmap_points"):
                assert row[key] == pytest.approx(res["rows"][label][key])
    assert len(res["pair_counts"][bench.COLMAP]) == 2 and res["pair_counts"][bench.COLMAP][0][name]["true"] > 0
    printed = capsys.readouterr().out
    assert "AUC@10" in printed and "On the pairs support can decide" in printed and "(< 0.9)" in printed


def test_the_rendered_scenes_benchmark_leaves_out_the_pairs_another_motion_explains(monkeypatch):
    """The decidable subsets: a pair whose rival rigid motion explains at least ``ratio`` times the
    true motion's support is left out, and the figures are those of the others only."""
    from benchmark_scripts import load_benchmark_script

    bench = load_benchmark_script("bench_verify_scenes.py", "bench_verify_scenes")
    support = {"tie": (100, 95), "clear": (100, 40), "lost": (50, 80)}
    monkeypatch.setattr(bench, "rigid_alternative", lambda pair: {"true_support": support[pair.name][0],
                                                                   "alternative_support": support[pair.name][1]})
    pairs = [type("Pair", (), {"name": n}) for n in support]
    counts = {"tie": {"tp": 10, "kept": 20, "true": 10, "pose_error": 90.0},
              "clear": {"tp": 30, "kept": 30, "true": 40, "pose_error": 1.0},
              "lost": {"tp": 0, "kept": 5, "true": 10, "pose_error": 80.0}}
    colmap = {n: {**c, "tp": c["tp"] // 2} for n, c in counts.items()}
    out = bench.decidable(pairs, {bench.COLMAP: [colmap], "ours": [counts]}, [1.0, 0.9])
    assert out["ratios"]["1"]["pairs"] == 2 and out["ratios"]["1"]["left_out"] == ["lost"]
    assert out["ratios"]["0.9"]["pairs"] == 1 and out["ratios"]["0.9"]["left_out"] == ["lost", "tie"]
    ours = out["ratios"]["0.9"]["rows"]["ours"]
    assert ours["precision"] == 1.0 and ours["recall"] == 0.75 and ours["recall_minus_colmap_points"] == pytest.approx(37.5)
    assert out["ratios"]["1"]["rows"]["ours"]["recall"] == pytest.approx(40 / 50)
    table = bench.decidable_table([{"dataset": "d", "pairs": 3, "decidable": out}])
    assert table.count("\n") == 1 + 2 + 2 and "| d | 1 of 3 (< 0.9) | ours | 1.0000 | 0.7500 |" in table
    assert bench.decidable_table([{"dataset": "d", "pairs": 3, "decidable": None}]).count("\n") == 1  # --decidable-ratios ''


@pytest.mark.slow
def test_a_minimal_samples_homography_admits_no_false_matches(tmp_path):
    """pycolmap scene of about 100 true matches a pair and no plane: the global homography is a
    minimal sample's, and its four matches used to join the gate, false ones too (on the 10-image
    scene of this seed precision 0.976, below COLMAP's 0.986); verify's ``plane_support=0.1``
    keeps them out."""
    import shutil

    pytest.importorskip("pycolmap")
    from benchmark_scripts import load_benchmark_script

    import depthguided_torch as dg
    from depthguided_torch.evaluation.colmap_scenes import synthetic_database

    precision_recall = load_benchmark_script("bench_verify.py", "bench_verify").precision_recall
    base = tmp_path / "base.db"
    rec = synthetic_database(base, images=6, points=100, inlier_ratio=0.3, noise=0.7, seed=8)
    got = {}
    for label, conf in (("default", None), ("always", {"plane_support": 0.0})):
        path = tmp_path / f"{label}.db"
        shutil.copy(base, path)
        dg.verify_colmap_database(path, progress=False, processes=1, filter_conf=conf)
        got[label] = precision_recall(str(path), rec)
    assert got["default"]["precision"] >= got["always"]["precision"] + 0.005, got
    assert got["default"]["recall"] >= got["always"]["recall"] - 0.002, got


@pytest.mark.slow
def test_sparse_pairs_with_depth_keep_their_true_matches(tmp_path):
    """pycolmap scene of about 100 true matches a pair, exact depth: neighbours are far apart, and
    a first-order local model errs by a share of their distance; with the filter's
    ``radius_tolerance`` (0.05) the depth-guided check vetoed 1-2 % of the true matches (COLMAP
    keeps them all), with verify's 0.2 it keeps them, precision still far above COLMAP's."""
    import shutil

    pytest.importorskip("pycolmap")
    from benchmark_scripts import load_benchmark_script

    import depthguided_torch as dg
    from depthguided_torch.evaluation.colmap_scenes import (
        exact_depth,
        synthetic_database,
    )

    precision_recall = load_benchmark_script("bench_verify.py", "bench_verify").precision_recall
    base = tmp_path / "base.db"
    rec = synthetic_database(base, images=6, points=100, inlier_ratio=0.55, noise=0.7, seed=5)
    depth = exact_depth(rec)
    got = {}
    for label, conf in (("default", None), ("filter's", {"radius_tolerance": 0.05})):
        path = tmp_path / f"{label}.db"
        shutil.copy(base, path)
        dg.verify_colmap_database(path, progress=False, processes=1, filter_conf=conf, point_depth=lambda n, k, wh: depth[n])
        got[label] = precision_recall(str(path), rec)
    assert got["default"]["recall"] >= 0.995 and got["default"]["recall"] >= got["filter's"]["recall"] + 0.005, got
    assert got["default"]["precision"] >= 0.995, got
