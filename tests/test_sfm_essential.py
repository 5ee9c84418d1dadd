"""The essential matrices of calibrated verification: the refinement of E and the five-point search."""

import numpy as np
import pytest
import torch
from test_sfm_verify import K, _pair

from depthguided_torch.core.epipolar import sampson_distance_sq
from depthguided_torch.sfm import essential as ES
from depthguided_torch.sfm.verify import PairInput, verify_pairs


def test_the_essential_refinement_stops_at_the_minimum_of_a_full_run(monkeypatch):
    """The Levenberg-Marquardt refinement of E runs on the F inliers only (compacted) and stops
    once every pair's step is below ``_LM_STEP_TOL`` or a step gains less than ``_LM_COST_TOL``
    of its cost: the same E (to 1e-5) and Sampson cost (to 1e-9 relative) as all ten iterations
    on every row, whatever the noise."""
    pairs = [_pair(seed, noise=noise) for seed, noise in ((10, 0.3), (11, 1.0), (12, 1.5))]
    n = max(len(p.matches) for p, *_ in pairs)
    pad = lambda rows: torch.from_numpy(np.stack([np.pad(r, ((0, n - len(r)), (0, 0))) for r in rows]))
    x0 = pad([p.kpts0[p.matches[:, 0]] for p, *_ in pairs]).double()
    x1 = pad([p.kpts1[p.matches[:, 1]] for p, *_ in pairs]).double()
    inliers = torch.from_numpy(np.stack([np.pad(t, (0, n - len(t))) for _, t, *_ in pairs]))
    K0 = K1 = torch.from_numpy(np.stack([K] * len(pairs)))
    E, e_in = ES.fit_essential(x0, x1, K0, K1, inliers, 9.0)

    def cost(E):  # the refinement's objective: squared Sampson distances in pixels of the inliers
        F = torch.linalg.inv(K1).transpose(-1, -2) @ E @ torch.linalg.inv(K0)
        return (sampson_distance_sq(F, x0, x1) * inliers).sum(-1)

    monkeypatch.setattr(ES, "_LM_STEP_TOL", 0.0)  # never stops early
    monkeypatch.setattr(ES, "_LM_COST_TOL", 0.0)
    w = inliers.double()
    normalised = lambda x: (torch.cat([x, torch.ones_like(x[..., :1])], -1) @ torch.linalg.inv(K0).transpose(-1, -2))[..., :2]
    E_full = ES._refine_essential(ES._essential_ls(normalised(x0), normalised(x1), w), x0, x1, K0, K1, w, iterations=10)
    sign = torch.sign((E * E_full).sum((-1, -2)))[:, None, None]
    assert torch.allclose(E * sign, E_full, atol=1e-5)
    assert torch.all((cost(E) - cost(E_full)).abs() <= 1e-9 * cost(E_full))
    assert e_in.sum() > 0.95 * inliers.sum()



def test_the_essential_refinement_stops_where_its_steps_gain_nothing(monkeypatch):
    """On UAV pairs over a ground plane the refinement can crawl along a flat valley in steps just
    above ``_LM_STEP_TOL`` (seed 2006: 24 steps, 2035: all 30); the cost tolerance stops it after
    a step that gains less than ``_LM_COST_TOL`` of the cost (fewer than half the steps) at the
    same E (to 1e-5) and cost (to 1e-7 relative)."""
    from scenes import aerial_pair

    steps, tolerance = [], ES._LM_COST_TOL
    solve = torch.linalg.solve
    monkeypatch.setattr(torch.linalg, "solve", lambda *a, **k: (steps.append(1), solve(*a, **k))[1])  # one per step
    for seed in (2006, 2035):
        k0, k1, truth, K_ = aerial_pair(seed, n=1500, noise=0.5)
        x0, x1, inl = torch.from_numpy(k0)[None], torch.from_numpy(k1)[None], torch.from_numpy(truth)[None]
        Ks = torch.from_numpy(K_)[None]
        found = {}
        for tol in (tolerance, 0.0):
            monkeypatch.setattr(ES, "_LM_COST_TOL", tol)
            steps.clear()
            E, _ = ES.fit_essential(x0, x1, Ks, Ks, inl, 4.0)
            cost = (sampson_distance_sq(ES.pixel_fundamental(E, Ks, Ks), x0, x1) * inl).sum().item()
            found[tol] = (len(steps), E, cost)
        (n_tol, E_tol, c_tol), (n_full, E_full, c_full) = found.values()
        assert n_full >= 20 and n_tol <= n_full / 2, seed
        assert min((E_tol - E_full).abs().max(), (E_tol + E_full).abs().max()) < 1e-5
        assert abs(c_tol - c_full) <= 1e-7 * c_full

def _padded(pairs):
    n = max(len(p.matches) for p, *_ in pairs)
    pad = lambda rows: torch.from_numpy(np.stack([np.pad(r, ((0, n - len(r)), (0, 0))) for r in rows]))
    x0 = pad([p.kpts0[p.matches[:, 0]] for p, *_ in pairs]).double()
    x1 = pad([p.kpts1[p.matches[:, 1]] for p, *_ in pairs]).double()
    mask = torch.from_numpy(np.stack([np.arange(n) < len(p.matches) for p, *_ in pairs]))
    truth = torch.from_numpy(np.stack([np.pad(t, (0, n - len(t))) for _, t, *_ in pairs]))
    Ks = torch.from_numpy(np.stack([K] * len(pairs)))
    return x0, x1, mask, truth, Ks


def _pose_error_deg(E, R, t):
    """The smallest angle between E's four poses and the truth (rotation or translation direction)."""
    from depthguided_torch.evaluation.pose import pose_error

    U, _, Vt = np.linalg.svd(E)
    U *= np.sign(np.linalg.det(U)); Vt *= np.sign(np.linalg.det(Vt))
    W = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    return min(max(pose_error(R, t, Ra, s * U[:, 2])) for Ra in (U @ W @ Vt, U @ W.T @ Vt) for s in (1, -1))


def test_the_five_point_search_finds_the_motion_at_a_low_inlier_ratio():
    """75 % false matches: the search finds the true motion (0.3 px of noise; 0.65 degrees off,
    a least-squares fit on the true matches alone 0.2, OpenCV's five-point RANSAC 1.6 on them and
    41 on all the matches) and its inliers are the true matches (the false ones it keeps lie
    within 1.5 px of their epipolar lines)."""
    pair, truth, (R, t), _ = _pair(3, n=400, outliers=0.75)
    x0, x1, mask, tr, Ks = _padded([(pair, truth)])
    E, inl, ok = ES.search_essentials(x0, x1, mask, Ks, Ks, threshold=1.5, seed=0)
    assert bool(ok[0])
    assert _pose_error_deg(E[0].numpy(), R, t) < 1.0
    inl, tr = inl[0].numpy(), tr[0].numpy()
    assert (inl & tr).sum() >= 0.97 * tr.sum()
    F = np.linalg.inv(K).T @ E[0].numpy() @ np.linalg.inv(K)
    false_kept = inl & ~tr
    d = sampson_distance_sq(torch.from_numpy(F)[None], x0, x1)[0].sqrt().numpy()
    assert np.all(d[false_kept] <= 1.5)


def test_a_pairs_search_does_not_depend_on_its_batch():
    """The sampler's draws depend on the pair's seed and match count only, each pair's rounds
    on its own stop: alone or beside pairs of other sizes (and scored in other slices), the
    same E and inliers."""
    pairs = [_pair(4, n=300, outliers=0.6)[:2], _pair(5, n=120, outliers=0.2)[:2], _pair(6, n=500, outliers=0.5)[:2]]
    x0, x1, mask, _, Ks = _padded(pairs)
    E, inl, ok = ES.search_essentials(x0, x1, mask, Ks, Ks, threshold=1.5, seed=7)
    for b, p in enumerate(pairs):
        a0, a1, am, _, aK = _padded([p])
        Eb, ib, okb = ES.search_essentials(a0, a1, am, aK, aK, threshold=1.5, seed=7)
        n = am.shape[1]
        assert bool(ok[b]) and bool(okb[0])
        assert torch.allclose(E[b], Eb[0], atol=1e-9)
        assert torch.equal(inl[b, :n], ib[0]) and not inl[b, n:].any()


def test_the_search_fails_cleanly_without_five_matches():
    pair, truth, _, _ = _pair(7, n=60, outliers=0.1)
    x0, x1, mask, _, Ks = _padded([(pair, truth)])
    mask = mask.clone()
    mask[0, 4:] = False
    E, inl, ok = ES.search_essentials(x0, x1, mask, Ks, Ks, threshold=1.5)
    assert E.shape == (1, 3, 3) and inl.shape == mask.shape
    assert not bool(ok[0]) and not inl.any() and not E.any()


def test_calibrated_verification_drops_the_false_matches_a_fundamental_matrix_took_in():
    """A rendered pair of repetitive facades (hard scene 1008, no depth): the filter's F takes in
    a shifted facade's false matches with most true ones (precision about 0.7: no rigid motion
    with the camera's intrinsics explains them, E fitted on them explains 73 of F's 102). With
    ``calibrated_search`` (the default) verification seeks E among all the pair's matches and
    keeps its inliers: every true match and at most two false ones (near the true motion's
    epipolar lines: since session 33 the facade plane's motion, refined, wins over the five-point
    search's model there, 99 matches against 97, pose error 0.16 against 1.02 degrees),
    CALIBRATED; COLMAP's rules alone keep the filter's matches, UNCALIBRATED."""
    from depthguided_torch.evaluation.datasets import load_dataset
    from depthguided_torch.evaluation.pose import pair_pose

    p = load_dataset("synthetic-hard:1@1008")[0]
    K0, K1, _, _ = pair_pose(p)
    n = len(p.kpts0)
    pair = PairInput(p.kpts0, p.kpts1, np.c_[np.arange(n), np.arange(n)], K0=K0, K1=K1, name=p.name)
    truth = p.truth.astype(bool)
    plain, searched = (verify_pairs([pair], calibrated_search=cs)[0] for cs in (False, True))
    precision = lambda r: (r.inlier_mask & truth).sum() / max(r.inlier_mask.sum(), 1)
    recall = lambda r: (r.inlier_mask & truth).sum() / truth.sum()
    assert plain.config == "UNCALIBRATED" and plain.stats["n_E"] < 0.95 * plain.stats["n_F"]
    assert precision(plain) < 0.8
    assert searched.config == "CALIBRATED" and searched.E is not None
    assert (searched.inlier_mask & ~truth).sum() <= 2 and recall(searched) >= 0.98
    assert searched.stats["n_E"] == searched.stats["n_F"] == searched.num_inliers


def test_calibrated_search_leaves_consistent_pairs_alone(monkeypatch):
    """Where E explains the kept matches (the general pair of a volume), neither the search nor
    the plane's motions run and the results are those of COLMAP's rules alone."""
    import depthguided_torch.sfm.verify as V

    pair, _, _, _ = _pair(8, outliers=0.4)
    pair = PairInput(pair.kpts0, pair.kpts1, pair.matches, K0=K, K1=K)
    plain = verify_pairs([pair], calibrated_search=False)[0]

    def never(*args, **kwargs):
        raise AssertionError("searched a consistent pair")

    monkeypatch.setattr(V, "search_essentials", never)
    monkeypatch.setattr(V, "plane_motion_essentials", never)
    searched = verify_pairs([pair])[0]
    assert plain.config == searched.config == "CALIBRATED"
    assert np.array_equal(plain.inlier_mask, searched.inlier_mask) and np.allclose(plain.E, searched.E)


def test_the_cli_and_the_options_pass_calibrated_search():
    from depthguided_torch.cli.dispatch import build_parser
    from depthguided_torch.cli.verify import sfm_options_from_args
    from depthguided_torch.sfm.errors import SfmInputError
    from depthguided_torch.sfm.options import VerifyOptions

    parser = build_parser()
    for command in (["verify", "db.db"], ["sfm", "images", "--out", "out"]):
        assert sfm_options_from_args(parser.parse_args(command))["calibrated_search"] is True
        assert sfm_options_from_args(parser.parse_args([*command, "--no-calibrated-search"]))["calibrated_search"] is False
    assert VerifyOptions.parse({"calibrated_search": False}, "t").verify_kwargs()["calibrated_search"] is False
    with pytest.raises(SfmInputError, match="calibrated_search must be a bool"):
        VerifyOptions.parse({"calibrated_search": 1}, "t")


@pytest.mark.parametrize("seed", [1, 3, 6])
def test_calibrated_search_reads_its_inliers_at_the_pairs_noise_adaptive_gate(seed):
    """A UAV pair over a ground plane at 1.2 px of keypoint noise: the filter's F is nearly
    degenerate, E fitted on its inliers explains fewer than 95 % of them, and rule 4 runs (since
    session 33 on the plane's two motions). Its model's inliers are read at the pair's
    noise-adaptive gate; at the filter's fixed 2 px gate (as before session 32) the search kept
    84-89 % of the true matches of these pairs."""
    from scenes import aerial_pair

    k0, k1, truth, K_ = aerial_pair(seed, noise=1.2)
    n = len(k0)
    pair = PairInput(k0, k1, np.c_[np.arange(n), np.arange(n)], K0=K_, K1=K_)
    r = verify_pairs([pair])[0]
    assert (r.inlier_mask & truth).sum() >= 0.99 * truth.sum()
    assert (r.inlier_mask & truth).sum() >= 0.98 * r.inlier_mask.sum()


def test_a_plane_pairs_search_adds_the_matches_off_the_plane_and_drops_none(monkeypatch):
    """Rule 4 on a plane-dominated pair without depth: the kept matches are the plane's (as a
    degenerate F leaves them, its homography explaining all of them); of the plane's two motions
    the matches off the plane pick the rigid motion, without a five-point search, and its inliers
    off the plane join the kept ones; none of the kept is dropped, and the false matches stay out."""
    from scenes import aerial_pair

    import depthguided_torch.sfm.verify as V
    from depthguided_torch.core.geometry import transfer_error_sq
    from depthguided_torch.core.robust import fit_homographies

    k0, k1, truth, K_ = aerial_pair(3, noise=0.5)
    x0, x1 = (torch.from_numpy(k)[None] for k in (k0, k1))
    n = len(k0)
    mask = torch.ones(1, n, dtype=torch.bool)
    Kt = torch.from_numpy(K_)[None]
    H = fit_homographies(x0, x1, mask, method="ransac", threshold=3.0, seed=0).H.double()
    on_plane = (transfer_error_sq(H, x0, x1) <= 1.0)[0] & torch.from_numpy(truth)
    off_plane = torch.from_numpy(truth) & ~on_plane
    assert off_plane.sum() >= 20 and on_plane.sum() >= 2 * off_plane.sum()
    kept = on_plane[None].clone()
    n_f = kept.sum(-1)
    E0, _ = ES.fit_essential(x0, x1, Kt, Kt, kept, 9.0)
    monkeypatch.setattr(V, "search_essentials", lambda *a, **k: pytest.fail("a plane pair needs no five-point search"))
    out_kept, _, _, f_in, n_e = V._calibrated_search(
        x0, x1, mask, Kt, Kt, torch.tensor([0]), kept, E0, torch.zeros(1, 3, 3, dtype=torch.float64), H, torch.tensor([True]),
        kept.clone(), n_f.clone(), n_f.clone(), 0.95, 0.8, {"seed": 0}, False)
    out_kept = out_kept[0]
    assert bool(out_kept[on_plane].all())  # none dropped
    assert out_kept[off_plane].sum() >= 0.97 * off_plane.sum()  # the matches off the plane join
    assert (out_kept & ~torch.from_numpy(truth)).sum() <= 0.01 * out_kept.sum()
    assert int(n_e[0]) == int(f_in[0].sum()) == int(out_kept.sum())


@pytest.mark.slow
def test_the_uav_verification_benchmark_runs_and_writes_its_table(tmp_path):
    import json

    from benchmark_scripts import load_benchmark_script

    bench = load_benchmark_script("bench_verify_aerial.py", "bench_verify_aerial")
    out = tmp_path / "a.json"
    # one process (a pool forked inside the test runner is not something the suite does)
    assert bench.main(["--pairs", "2", "--matches", "400", "--noise", "1.0", "--processes", "1", "--repeats", "2", "--out", str(out)]) == 0
    (level,) = json.loads(out.read_text())["levels"]
    assert level["pairs"] == 2 and set(level["rows"]) == {"pycolmap.verify_matches", "epipolar_local 2D", "epipolar_local 2D, COLMAP's rules only"}
    for row in level["rows"].values():
        assert 0.5 < row["recall"] <= 1 and 0.5 < row["precision"] <= 1 and row["verify_s"] > 0 and len(row["verify_s_runs"]) == 2


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def test_a_planes_homography_holds_its_two_motions_one_of_them_the_cameras():
    """:func:`plane_essentials`: for a homography ``K (R + t n^T) K^-1`` (any scale and sign) one of
    the two essential matrices is ``[t]x R`` (up to scale and sign) and both explain every point of
    the plane exactly (the twofold ambiguity that only matches off the plane resolve); a pure
    rotation has none."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    Kn = np.array([[1200.0, 0, 800], [0, 1200, 600], [0, 0, 1]])
    Hs, truths, planes = [], [], []
    for _ in range(6):
        R = Rotation.from_rotvec(rng.normal(0, 0.25, 3)).as_matrix()
        t, n = rng.normal(size=3), rng.normal(size=3)
        n = n / np.linalg.norm(n) / rng.uniform(3, 30)  # the plane n^T X = 1 in camera 0's frame
        Hs.append(rng.choice([-1, 1]) * rng.uniform(0.1, 10) * Kn @ (R + np.outer(t, n)) @ np.linalg.inv(Kn))
        E = _skew(t) @ R
        truths.append(E / np.linalg.norm(E))
        planes.append((R, t, n))
    Hs.append(Kn @ Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix() @ np.linalg.inv(Kn))  # no translation
    Kt = torch.from_numpy(np.stack([Kn] * len(Hs)))
    E, ok = ES.plane_essentials(torch.from_numpy(np.stack(Hs)), Kt, Kt)
    assert E.shape == (7, 2, 3, 3) and ok.shape == (7, 2)
    assert ok[:6].all() and not ok[6].any() and (E[6] == 0).all()
    for i, (Et, (R, t, n)) in enumerate(zip(truths, planes)):
        err = [min(np.abs(E[i, j].numpy() - Et).max(), np.abs(E[i, j].numpy() + Et).max()) for j in range(2)]
        assert min(err) < 1e-9, err
        # points on the plane: X = depth * ray with n^T X = 1
        rays = np.c_[rng.uniform(-0.5, 0.5, (20, 2)), np.ones(20)]
        X0 = rays / (rays @ n)[:, None]
        X1 = X0 @ R.T + t
        x0, x1 = X0 / X0[:, 2:], X1 / X1[:, 2:]
        for j in range(2):
            assert np.abs(np.einsum("ki,ij,kj->k", x1, E[i, j].numpy(), x0)).max() < 1e-9


def test_the_matches_off_the_plane_pick_the_plane_motion_that_is_the_cameras():
    """:func:`plane_motion_essentials` on UAV pairs over a ground plane, its prior the plane's
    *other* motion (what a fit on the plane's matches can land on): the winner explains the true
    matches off the plane too, and keeps the false ones out."""
    from scenes import aerial_pair

    from depthguided_torch.core.robust import fit_homographies

    for seed in (1, 5, 7, 13):  # the plane's other motion misses 5-29 % of their true matches
        k0, k1, truth, K_ = aerial_pair(seed, noise=0.5)
        x0, x1 = (torch.from_numpy(k)[None] for k in (k0, k1))
        mask = torch.ones(1, len(k0), dtype=torch.bool)
        Kt = torch.from_numpy(K_)[None]
        H = fit_homographies(x0, x1, mask, method="ransac", threshold=3.0, seed=0).H.double()
        twins, _ = ES.plane_essentials(H, Kt, Kt)
        truth_t = torch.from_numpy(truth)[None]
        count = lambda E_, x0=x0, x1=x1, Kt=Kt, truth_t=truth_t: int(
            ((sampson_distance_sq(ES.pixel_fundamental(E_, Kt, Kt), x0, x1) <= 4.0) & truth_t).sum())
        wrong = min((twins[:, 0], twins[:, 1]), key=count)
        assert count(wrong) < 0.95 * truth.sum()  # the other motion misses the matches off the plane
        _, inl, ok = ES.plane_motion_essentials(x0, x1, mask, Kt, Kt, H, wrong, threshold=2.0)
        assert bool(ok[0])
        assert int((inl & truth_t).sum()) >= 0.99 * truth.sum()
        assert int((inl & ~truth_t).sum()) <= 0.01 * int(inl.sum())


def test_the_searchs_pretest_keeps_its_answer(monkeypatch):
    """At 80 % false matches (600 matches: the pre-test scores every model on 128 of them and
    only the 128 best of a slice on all), the search ends at the model it finds scoring every
    model on every match; fewer of them are scored in full."""
    from depthguided_torch.core import epipolar as EP

    scored, original = [], EP.sampson_distance_sq_many  # (models x matches) scored, summed over the calls
    monkeypatch.setattr(EP, "sampson_distance_sq_many", lambda F, *a: scored.append(F.shape[1] * a[-1].shape[1]) or original(F, *a))
    results = []
    for keep in (ES._PRETEST_KEEP, 10**9):
        monkeypatch.setattr(ES, "_PRETEST_KEEP", keep)
        scored.clear()
        for seed in (100, 101, 102):
            pair, truth, _, _ = _pair(seed, n=600, outliers=0.8, noise=0.5)
            x0, x1, mask, _, Ks = _padded([(pair, truth)])
            results.append(ES.search_essentials(x0, x1, mask, Ks, Ks, threshold=1.5, seed=0))
        results.append(sum(scored))
    with_pretest, without = results[:4], results[4:]
    for (E, inl, ok), (E2, inl2, ok2) in zip(with_pretest[:3], without[:3]):
        assert bool(ok) and bool(ok2) and torch.equal(inl, inl2)
    assert with_pretest[3] < 0.4 * without[3]


def test_the_unrelated_pairs_benchmark_runs_and_writes_its_table(tmp_path):
    import json

    from benchmark_scripts import load_benchmark_script

    bench = load_benchmark_script("bench_verify_unrelated.py", "bench_verify_unrelated")
    out = tmp_path / "u.json"
    # one process (a pool forked inside the test runner is not something the suite does)
    assert bench.main(["--pairs", "2", "--matches", "300", "--processes", "1", "--repeats", "2", "--out", str(out)]) == 0
    (size,) = json.loads(out.read_text())["sizes"]
    assert size["pairs"] == 2 and size["matches_per_pair"] == 300
    assert set(size["rows"]) == {"pycolmap.verify_matches", "epipolar_local 2D"}
    for row in size["rows"].values():
        assert 0 <= row["accepted_pairs"] <= 2 and row["kept_matches"] <= 2 * 300 and len(row["verify_s_runs"]) == 2
    assert size["rows"]["pycolmap.verify_matches"]["time_ratio_vs_colmap"] == 1.0
