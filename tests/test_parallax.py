"""Plane and parallax (core.parallax): the completed fundamental matrix and its depth consistency."""

import numpy as np
import pytest
import torch

import depthguided_torch as dg
from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.core.epipolar import sampson_distance_sq
from depthguided_torch.core.parallax import (
    depth_consistent_refit,
    parallax_depth_consistency,
    plane_parallax_fundamentals,
    projective_parallax,
)

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _rot(ax, ay, az):
    cx, cy, cz, sx, sy, sz = np.cos(ax), np.cos(ay), np.cos(az), np.sin(ax), np.sin(ay), np.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _scene(seed=0, n_plane=150, n_off=40, n_out=100, n_shift=0, noise=0.3):
    """A dominant plane Z = 10 (image 0's frame), points off it at depths 6-14, outliers, and
    optionally plane points whose match is shifted 15 px down (repetition). Returns the pixel
    matches, which are true, image 0's depth, the plane's homography and the true F."""
    rng = np.random.default_rng(seed)
    R, t = _rot(0.02, -0.05, 0.03), np.array([1.0, 0.15, 0.1])
    pix = lambda n: np.c_[rng.uniform(20, 620, n), rng.uniform(20, 460, n)]
    x_plane, x_off, x_shift = pix(n_plane), pix(n_off), pix(n_shift)
    Z = np.r_[np.full(n_plane, 10.0), rng.uniform(6.0, 14.0, n_off), np.full(n_shift, 10.0)]
    x0 = np.r_[x_plane, x_off, x_shift]
    X = (np.linalg.inv(K) @ np.c_[x0, np.ones(len(x0))].T).T * Z[:, None]
    p1 = (K @ (R @ X.T + t[:, None])).T
    x1 = p1[:, :2] / p1[:, 2:]
    x1[n_plane + n_off:] += np.array([0.0, 15.0])  # shifted by one period: false
    x0 = x0 + rng.normal(0, noise, x0.shape)
    x1 = x1 + rng.normal(0, noise, x1.shape)
    out0, out1 = pix(n_out), pix(n_out)
    truth = np.r_[np.ones(n_plane + n_off, bool), np.zeros(n_shift + n_out, bool)]
    n = np.array([0.0, 0.0, 1.0])
    H = K @ (R + np.outer(t, n) / 10.0) @ np.linalg.inv(K)  # the plane n . X = 10
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
    depth = np.r_[Z, rng.uniform(6.0, 14.0, n_out)]
    as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a))[None]
    return as_t(np.r_[x0, out0]), as_t(np.r_[x1, out1]), as_t(truth), as_t(depth), as_t(H / H[2, 2]), as_t(F / np.linalg.norm(F))


def test_completion_from_the_true_plane_recovers_the_epipolar_geometry():
    x0, x1, truth, _, H, F_true = _scene()
    mask = torch.ones_like(truth)
    fit, cost = plane_parallax_fundamentals(H, x0, x1, mask, threshold=1.5, plane_threshold=3.0, samples=256, seed=0)
    assert bool(fit.success[0]) and torch.isfinite(cost).all()
    err = sampson_distance_sq(fit.F, x0, x1)[0]
    assert bool((err[truth[0]] <= 1.5**2).float().mean() >= 0.97)  # the matches off the plane too
    assert int((fit.inliers[0] & ~truth[0]).sum()) <= 10  # random outliers stay out
    # the same epipole as the true F (left null vectors, up to sign)
    e_fit = torch.linalg.svd(fit.F[0].T).Vh[-1]
    e_true = torch.linalg.svd(F_true[0].T).Vh[-1]
    assert abs(float(e_fit @ e_true)) > 0.999


def test_completion_fails_cleanly_without_a_plane_or_points_off_it():
    x0, x1, truth, _, H, _ = _scene()
    mask = torch.ones_like(truth)
    few = torch.zeros_like(mask)
    few[0, :151] = True  # the plane and one point off it
    Hs = torch.cat([torch.full_like(H, float("nan")), H])
    fit, cost = plane_parallax_fundamentals(Hs, x0.repeat(2, 1, 1), x1.repeat(2, 1, 1), torch.cat([mask, few]),
                                            threshold=1.5, plane_threshold=3.0, samples=64, seed=0)
    assert fit.F.shape == (2, 3, 3) and fit.inliers.shape == (2, x0.shape[1]) and cost.shape == (2,)
    assert not fit.success.any() and torch.isinf(cost).all()
    assert not fit.inliers.any() and (fit.F == 0).all()


@pytest.mark.parametrize("n", [0, 1, 3])
def test_tiny_problems_give_shaped_failures(n):
    x0, x1, _, depth, H, F_true = _scene()
    x0, x1, depth = x0[:, :n], x1[:, :n], depth[:, :n]
    mask = torch.ones(1, n, dtype=torch.bool)
    fit, cost = plane_parallax_fundamentals(H, x0, x1, mask, threshold=1.5, plane_threshold=3.0, samples=16, seed=0)
    assert fit.F.shape == (1, 3, 3) and fit.inliers.shape == (1, n) and not fit.success.any() and torch.isinf(cost).all()
    share = parallax_depth_consistency(F_true, x0, x1, mask, depth)
    assert share.shape == (1,) and float(share[0]) == 0.0


def test_completion_of_a_problem_does_not_depend_on_its_batch():
    a, b = _scene(seed=1), _scene(seed=2, n_off=60)
    N = max(a[0].shape[1], b[0].shape[1])
    pad = lambda t: torch.cat([t, torch.zeros(1, N - t.shape[1], *t.shape[2:], dtype=t.dtype)], 1)
    x0, x1 = torch.cat([pad(a[0]), pad(b[0])]), torch.cat([pad(a[1]), pad(b[1])])
    mask = torch.cat([pad(torch.ones_like(a[2])), pad(torch.ones_like(b[2]))])
    H = torch.cat([a[4], b[4]])
    kw = {"threshold": 1.5, "plane_threshold": 3.0, "samples": 128, "seed": 3}
    both, cost = plane_parallax_fundamentals(H, x0, x1, mask, **kw)
    for p in range(2):
        alone, cost1 = plane_parallax_fundamentals(H[p:p + 1], x0[p:p + 1], x1[p:p + 1], mask[p:p + 1], **kw)
        assert torch.equal(alone.F[0], both.F[p]) and torch.equal(alone.inliers[0], both.inliers[p])
        assert torch.equal(cost1[0], cost[p])


def test_parallax_follows_inverse_depth_affinely():
    x0, x1, _, depth, _, F_true = _scene(noise=0.0, n_out=0)
    rho = projective_parallax(F_true, x0, x1)[0].numpy()
    X = np.c_[x0[0].numpy(), np.ones(x0.shape[1]), 1.0 / depth[0].numpy()]
    beta = np.linalg.lstsq(X, rho, rcond=None)[0]
    assert np.abs(X @ beta - rho).max() <= 1e-6 * np.abs(rho).max()


def test_depth_consistency_prefers_the_true_model_to_a_repetition_shifted_one():
    x0, x1, _, depth, H, F_true = _scene(n_shift=60, n_out=0)
    d = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)  # the shift's direction: a fake epipole
    Hd = H[0] / H[0].norm()
    F_fake = (torch.linalg.cross(d.expand(3, 3), Hd.T).T)[None]  # [d]_x H, column by column
    share = []
    for F in (F_true, F_fake):
        inl = sampson_distance_sq(F, x0, x1) <= 1.5**2
        share.append(float(parallax_depth_consistency(F, x0, x1, inl, depth)[0]))
    inl_fake = sampson_distance_sq(F_fake, x0, x1)[0] <= 1.5**2
    assert int(inl_fake[-60:].sum()) >= 55  # the fake model fits the shifted plane
    assert share[0] >= 0.9 and share[0] >= share[1] + 0.2


def test_depth_consistency_is_zero_for_too_few_inliers():
    x0, x1, _, depth, _, F_true = _scene(n_out=0)
    few = torch.zeros(1, x0.shape[1], dtype=torch.bool)
    few[0, :11] = True
    assert float(parallax_depth_consistency(F_true, x0, x1, few, depth)[0]) == 0.0


def test_filter_option_parallax_samples():
    x0, x1, truth, depth, _, _ = _scene(seed=4)
    kw = {"strategy": "epipolar_local", "method": "magsac++", "seed": 0, "point_depth0": depth.float(), "point_depth1": depth.float()}
    on = dg.depth_guided_filter(x0.float(), x1.float(), **kw)
    off = dg.depth_guided_filter(x0.float(), x1.float(), parallax_samples=0, **kw)
    for r in (on, off):
        assert r.inliers.shape == truth.shape and bool((r.inliers & truth).sum() >= 0.9 * truth.sum())
    with pytest.raises(InvalidInputError, match="parallax_samples"):
        dg.depth_guided_filter(x0.float(), x1.float(), parallax_samples=-1, **kw)
    with pytest.raises(InvalidInputError, match="parallax_samples"):
        dg.depth_guided_filter(x0.float(), x1.float(), parallax_samples=True, **kw)


def _dominant_plane_pair():
    """A scene where the searched F (seed 0) is plane-degenerate: 200 matches on a plane, 20 off it,
    300 outliers, exact depth."""
    x0, x1, truth, depth, _, _ = _scene(seed=1, n_plane=200, n_off=20, n_out=300)
    kw = {"strategy": "epipolar_local", "method": "magsac++", "seed": 0, "point_depth0": depth.float(), "point_depth1": depth.float()}
    return x0.float(), x1.float(), truth, kw


def test_filter_completes_a_plane_degenerate_fundamental_matrix():
    x0, x1, truth, kw = _dominant_plane_pair()
    off_plane = truth.clone()
    off_plane[0, :200] = False
    on = dg.depth_guided_filter(x0, x1, depth_refits=0, **kw)
    off = dg.depth_guided_filter(x0, x1, parallax_samples=0, depth_refits=0, **kw)
    kept_off_plane = lambda r: int((r.inliers & off_plane).sum())
    # the searched model explains the plane and misses most of the matches off it; the completion
    # from the plane recovers them without letting outliers in (the depth-consistent refit off:
    # it recovers some of them too, 13 of 20 without the completion)
    assert kept_off_plane(off) <= 10
    assert kept_off_plane(on) >= 18
    assert int((on.inliers & ~truth).sum()) <= 3
    assert int((on.inliers & truth).sum()) >= int((off.inliers & truth).sum()) + 8
    F = on.fundamental.double()
    assert bool((sampson_distance_sq(F, x0.double(), x1.double())[0][off_plane[0]] <= 1.5**2).all())


def test_completion_adds_one_host_read_whether_or_not_it_runs():
    from test_host_syncs import HostSyncCounter

    from depthguided_torch.core import parallax

    x0, x1, _, kw = _dominant_plane_pair()
    xr, yr, _, depth_r, _, _ = _scene(seed=5, n_plane=0, n_off=300, n_out=100)  # no plane: nothing to complete
    kw_r = {**kw, "point_depth0": depth_r.float(), "point_depth1": depth_r.float()}
    ran = []
    original = parallax.plane_parallax_fundamentals

    def spy(*args, **kwargs):
        ran.append(args[0].shape[0])
        return original(*args, **kwargs)

    for args, conf, completes in (((x0, x1), kw, True), ((xr.float(), yr.float()), kw_r, False)):
        totals = []
        for samples in (256, 0):
            ran.clear()
            parallax.plane_parallax_fundamentals = spy
            try:
                with HostSyncCounter() as c:
                    dg.depth_guided_filter(*args, **{**conf, "parallax_samples": samples})
            finally:
                parallax.plane_parallax_fundamentals = original
            totals.append(c.total)
            if samples:
                assert bool(ran) == completes  # the completion ran on the plane only
        assert totals[0] == totals[1] + 1  # the one read of the problems to complete


def test_depth_choice_picks_the_more_consistent_fit_beyond_the_margin():
    from depthguided_torch.core.epipolar_local import _depth_choice

    # three pairs: the all-matches fits' shares first, then the seeded fits'
    share2 = torch.tensor([0.2, 0.9, 0.50, 0.9, 0.2, 0.52], dtype=torch.float64)
    by_support = torch.tensor([[False], [True], [True]])
    chosen = _depth_choice(share2, by_support, 0.05, 3)
    # depth overrules support in both directions; within the margin support decides
    assert chosen.tolist() == [[True], [False], [True]]
    assert _depth_choice(share2, by_support, 1.0, 3).tolist() == by_support.tolist()


def test_filter_option_depth_choice_margin():
    x0, x1, truth, depth, _, _ = _scene(seed=3, n_shift=120, n_out=150)
    kw = {"strategy": "epipolar_local", "method": "magsac++", "seed": 0, "point_depth0": depth.float(), "point_depth1": depth.float()}
    support = dg.depth_guided_filter(x0.float(), x1.float(), depth_choice_margin=None, **kw)
    # shares lie in [0, 1]: a margin of 1 never lets depth decide, so support does, as with None
    assert torch.equal(dg.depth_guided_filter(x0.float(), x1.float(), depth_choice_margin=1.0, **kw).inliers, support.inliers)
    # on this scene the two fits differ and depth picks the other one (two false matches fewer)
    chosen = dg.depth_guided_filter(x0.float(), x1.float(), **kw)
    assert not torch.equal(chosen.fundamental, support.fundamental)
    assert int((chosen.inliers & truth).sum()) == int((support.inliers & truth).sum())
    assert int((chosen.inliers & ~truth).sum()) < int((support.inliers & ~truth).sum())
    for bad in (-0.1, 1.5, True, "0.05"):
        with pytest.raises(InvalidInputError, match="depth_choice_margin"):
            dg.depth_guided_filter(x0.float(), x1.float(), **{**kw, "depth_choice_margin": bad})


def _fake_model_scene(seed):
    """_scene with a shifted plane of false matches and the fake model ``[d]_x H`` that fits the
    plane and the shifted copy (d: the shift's direction), missing the points off the plane."""
    x0, x1, truth, depth, H, F_true = _scene(seed=seed, n_plane=150, n_off=60, n_shift=40, n_out=50)
    shifted = torch.zeros_like(truth)
    shifted[0, 210:250] = True
    d = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    F_fake = torch.linalg.cross(d.expand(3, 3), (H[0] / H[0].norm()).T).T[None]
    return x0, x1, truth, shifted, depth, F_fake, F_true


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_depth_consistent_refit_drops_a_shifted_plane_of_false_matches(seed):
    x0, x1, truth, shifted, depth, F_fake, _ = _fake_model_scene(seed)
    mask = torch.ones_like(truth)
    before = sampson_distance_sq(F_fake, x0, x1) <= 1.5**2
    assert int((before & shifted).sum()) == 40 and int((before & truth).sum()) <= 160  # the fake model's inliers
    share_before = float(parallax_depth_consistency(F_fake, x0, x1, before, depth)[0])
    F, err2, share = depth_consistent_refit(F_fake, x0, x1, mask, depth, threshold=1.5, iters=1)
    after = err2 <= 1.5**2
    assert torch.allclose(err2, sampson_distance_sq(F, x0, x1))
    assert int((after & shifted).sum()) <= 2  # the false matches along the fake epipolar lines are out
    assert int((after & truth).sum()) >= 165  # and true matches off the plane come in
    assert float(share[0]) >= share_before + 0.1 and float(share[0]) >= 0.9


def test_depth_consistent_refit_leaves_a_right_model_where_it_is():
    x0, x1, truth, _, depth, _, F_true = _fake_model_scene(0)
    mask = torch.ones_like(truth)
    _, err2, share = depth_consistent_refit(F_true, x0, x1, mask, depth, threshold=1.5, iters=3)
    before, after = sampson_distance_sq(F_true, x0, x1)[0] <= 1.5**2, err2[0] <= 1.5**2
    assert int((before ^ after).sum()) <= 3 and int((after & ~truth[0]).sum()) <= 3
    assert float(share[0]) >= 0.9


def test_depth_consistent_refit_of_a_problem_does_not_depend_on_its_batch():
    x0, x1, truth, _, depth, F_fake, F_true = _fake_model_scene(1)
    mask = torch.ones_like(truth)
    no_depth = torch.full_like(depth, float("nan"))  # nothing follows a law: the model stays
    F2, err2, share2 = depth_consistent_refit(torch.cat([F_fake, F_true, F_fake]), x0.repeat(3, 1, 1), x1.repeat(3, 1, 1),
                                              mask.repeat(3, 1), torch.cat([depth, depth, no_depth]), threshold=1.5, iters=2)
    for j, (F0, d) in enumerate(((F_fake, depth), (F_true, depth))):
        F1, err1, share1 = depth_consistent_refit(F0, x0, x1, mask, d, threshold=1.5, iters=2)
        # the same model up to the rounding of batched LAPACK, the same inliers and share
        assert torch.allclose(F2[j], F1[0], rtol=0, atol=1e-12) and torch.equal(err2[j] <= 1.5**2, err1[0] <= 1.5**2)
        assert torch.allclose(share2[j], share1[0], rtol=0, atol=1e-12)
    assert torch.equal(F2[2], F_fake[0]) and float(share2[2]) == 0.0


def test_depth_consistent_refit_of_no_rows_is_shaped():
    F = torch.eye(3, dtype=torch.float64)[None].repeat(2, 1, 1)
    empty = torch.zeros(2, 0, 2, dtype=torch.float64)
    F2, err2, share = depth_consistent_refit(F, empty, empty, torch.zeros(2, 0, dtype=torch.bool), torch.zeros(2, 0), threshold=1.5)
    assert F2.shape == (2, 3, 3) and err2.shape == (2, 0) and share.shape == (2,) and (share == 0).all()
    with pytest.raises(InvalidInputError, match="threshold"):
        depth_consistent_refit(F, empty, empty, torch.zeros(2, 0, dtype=torch.bool), torch.zeros(2, 0), threshold=0.0)


def test_depth_refit_rule_takes_the_refit_only_where_depth_follows_it_no_worse():
    from depthguided_torch.core.epipolar_local import _depth_refit

    x0, x1, truth, _, depth, F_fake, F_true = _fake_model_scene(0)
    mask = torch.ones_like(truth).repeat(3, 1)
    Fs = torch.cat([F_fake, F_true, F_fake])
    depths = torch.cat([depth, depth, torch.full_like(depth, float("nan"))])
    X0, X1 = x0.repeat(3, 1, 1), x1.repeat(3, 1, 1)
    f_err = sampson_distance_sq(Fs, X0, X1)
    F, err = _depth_refit(Fs, f_err, mask, X0, X1, depths, 1.5, 1)
    refit, refit_err, share = depth_consistent_refit(Fs, X0, X1, mask, depths, threshold=1.5, iters=1)
    before = parallax_depth_consistency(Fs, X0, X1, (f_err <= 1.5**2) & mask, depths)
    take = (share >= 0.5) & (share >= before)
    assert take.tolist()[0] and not take.tolist()[2]  # the fake model is replaced; without depth nothing is
    for j in range(3):
        assert torch.equal(F[j], refit[j] if take[j] else Fs[j]) and torch.equal(err[j], refit_err[j] if take[j] else f_err[j])
    # a share the caller already knows is used instead of measured: the same shares, the same result;
    # a known share at or above _REFIT_BELOW leaves the model alone
    F_k, err_k = _depth_refit(Fs, f_err, mask, X0, X1, depths, 1.5, 1, before, torch.ones(3, dtype=torch.bool))
    assert torch.allclose(F_k, F, rtol=0, atol=1e-12) and torch.equal(err_k <= 1.5**2, err <= 1.5**2)
    F_k, err_k = _depth_refit(Fs, f_err, mask, X0, X1, depths, 1.5, 1, torch.ones(3, dtype=torch.float64), torch.tensor([True, False, True]))
    assert torch.equal(F_k[0], Fs[0]) and torch.equal(err_k[0], f_err[0])  # known to follow depth: not refitted


def test_filter_option_depth_refits():
    x0, x1, truth, depth, _, _ = _scene(seed=3, n_shift=120, n_out=150)
    kw = {"strategy": "epipolar_local", "method": "magsac++", "seed": 0, "point_depth0": depth.float(), "point_depth1": depth.float()}
    off = dg.depth_guided_filter(x0.float(), x1.float(), depth_refits=0, **kw)
    on = dg.depth_guided_filter(x0.float(), x1.float(), **kw)
    # a right model stays right: as many true matches kept, no more false ones
    assert int((on.inliers & truth).sum()) >= int((off.inliers & truth).sum()) - 2
    assert int((on.inliers & ~truth).sum()) <= int((off.inliers & ~truth).sum())
    # without depth the option changes nothing
    kw2 = {k: v for k, v in kw.items() if not k.startswith("point_depth")}
    assert torch.equal(dg.depth_guided_filter(x0.float(), x1.float(), depth_refits=0, **kw2).inliers,
                       dg.depth_guided_filter(x0.float(), x1.float(), depth_refits=3, **kw2).inliers)
    for bad in (-1, 1.5, True, "1"):
        with pytest.raises(InvalidInputError, match="depth_refits"):
            dg.depth_guided_filter(x0.float(), x1.float(), **{**kw, "depth_refits": bad})
