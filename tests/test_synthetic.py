"""Tests of the synthetic urban UAV renderer (depthguided_torch.evaluation.synthetic)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.evaluation import synthetic as S
from depthguided_torch.evaluation.synthetic_scene import to_local


# ------------------------------------------------------------------------------ helpers
def _backproject(K, R, t, pts, z):
    ray = np.column_stack([pts, np.ones(len(pts))]) @ np.linalg.inv(K).T
    return (ray * z[:, None] - t) @ R


def _project(K, R, t, X):
    cam = X @ R.T + t
    p = cam @ K.T
    return p[:, :2] / p[:, 2:3], cam[:, 2]


def _surface_distance(scene, X):
    """Distance of world points to the scene surface (ground or a building face)."""
    best = np.abs(X[:, 2])
    for b in range(scene.num_buildings):
        lx, ly = to_local(scene, X[:, 0], X[:, 1], b)
        hx, hy = scene.half_sizes[b]
        h = scene.heights[b]
        # signed distance to the box (negative inside): a surface point has |sd| ~ 0
        q = np.stack([np.abs(lx) - hx, np.abs(ly) - hy, np.abs(X[:, 2] - h / 2) - h / 2], axis=1)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        best = np.minimum(best, np.abs(outside + inside))
    return best


def _pixel_centres(pair, n, seed, view=1):
    w, h = pair.size
    rng = np.random.default_rng(seed)
    cols = rng.integers(0, w, n)
    rows = rng.integers(0, h, n)
    depth = pair.depth0 if view == 0 else pair.depth1
    ok = np.isfinite(depth[rows, cols])
    return np.column_stack([cols[ok], rows[ok]]).astype(np.float64)


def _gray(image):
    import cv2

    return cv2.cvtColor((image * 255).round().astype(np.uint8), cv2.COLOR_RGB2GRAY)


@pytest.fixture(scope="module")
def pair():
    """An oblique pair with many buildings (occlusions), small for speed."""
    return S.render_pair(3, size=(320, 240), oblique=35.0, num_buildings=30)


@pytest.fixture(scope="module")
def full_pair():
    S.render_pair(1, size=(64, 48))  # warm the texture cache before timing
    t0 = time.perf_counter()
    p = S.render_pair(0)
    dt = time.perf_counter() - t0
    print(f"\nrender_pair(0) at 800x600: {dt:.2f} s")
    return p, dt


# ------------------------------------------------------------------------------ geometry
def test_depth_map_equals_raycast_at_pixel_centres(pair):
    for view in (0, 1):
        K, R, t = pair.camera(view)
        depth = pair.depth0 if view == 0 else pair.depth1
        w, h = pair.size
        rng = np.random.default_rng(view)
        pts = np.column_stack([rng.integers(0, w, 3000), rng.integers(0, h, 3000)]).astype(np.float64)
        ray = S.raycast_depth(pair.scene, K, R, t, pts)
        ref = depth[pts[:, 1].astype(int), pts[:, 0].astype(int)]
        assert np.array_equal(np.isnan(ray), np.isnan(ref))
        np.testing.assert_allclose(ref, ray, rtol=1e-6)


def test_nadir_depth_is_analytic():
    scene = S.make_urban_scene(1, num_buildings=1, region=(-15.0, -15.0, 15.0, 15.0), size_range=(16.0, 16.0),
                               height_range=(30.0, 30.0))
    K = S.intrinsics((160, 120), 60.0)
    R, t = S.uav_pose([0.0, 0.0, 100.0], heading=20.0)
    _, depth = S.render_view(scene, K, R, t, (160, 120))
    assert np.isfinite(depth).all()
    np.testing.assert_allclose(np.unique(np.round(depth, 3)), [70.0, 100.0])  # roof, ground; facades hidden
    # the roof centre projects onto a roof pixel of depth altitude - height
    uv, _ = _project(K, R, t, np.array([[*scene.centers[0], 30.0]]))
    u, v = uv[0]
    assert depth[round(float(v)), round(float(u))] == pytest.approx(70.0, rel=1e-6)
    flat = S.make_urban_scene(1, num_buildings=0)
    _, d_flat = S.render_view(flat, K, R, t, (160, 120))
    np.testing.assert_allclose(d_flat, 100.0, rtol=1e-6)


def test_oblique_facade_depth_is_analytic():
    scene = S.make_urban_scene(2, num_buildings=1, region=(-15.0, -15.0, 15.0, 15.0), size_range=(16.0, 16.0),
                               height_range=(40.0, 40.0))
    K = S.intrinsics((200, 150), 60.0)
    # a point 20 m up on the facade facing -x (local), camera 150 m away on that side
    c, s = math.cos(scene.yaws[0]), math.sin(scene.yaws[0])
    hx = scene.half_sizes[0, 0]
    normal = -np.array([c, s, 0.0])
    X = np.array([*scene.centers[0], 20.0]) + hx * normal
    cam_pos = X + 150.0 * normal + np.array([0.0, 0.0, 60.0])
    heading = math.degrees(math.atan2(-normal[1], -normal[0]))
    oblique = math.degrees(math.atan2(150.0, 60.0))
    R, t = S.uav_pose(cam_pos, heading=heading, oblique=oblique)
    uv, z = _project(K, R, t, X[None])
    assert 0 < uv[0, 0] < 199 and 0 < uv[0, 1] < 149
    np.testing.assert_allclose(S.raycast_depth(scene, K, R, t, uv), z, rtol=1e-9)
    # the same point hits nothing closer when the building is absent: ground further away
    flat = S.make_urban_scene(2, num_buildings=0)
    assert S.raycast_depth(flat, K, R, t, uv)[0] > z[0] * 1.05


def test_reprojection_is_exact_between_views(pair):
    K0, R0, t0 = pair.camera(0)
    K1, R1, t1 = pair.camera(1)
    q1 = _pixel_centres(pair, 6000, 0, view=1)
    z1 = S.raycast_depth(pair.scene, K1, R1, t1, q1)
    X = _backproject(K1, R1, t1, q1, z1)
    # the back-projected point lies on the scene surface
    assert np.max(_surface_distance(pair.scene, X) / z1) < 1e-9
    p0, z0 = _project(K0, R0, t0, X)
    inside = (p0[:, 0] >= -0.5) & (p0[:, 0] <= pair.size[0] - 0.5) & (p0[:, 1] >= -0.5) & (p0[:, 1] <= pair.size[1] - 0.5)
    z0_ray = np.full(len(q1), np.nan)
    z0_ray[inside] = S.raycast_depth(pair.scene, K0, R0, t0, p0[inside])
    visible = inside & (np.abs(z0_ray - z0) <= 1e-9 * z0)
    occluded = inside & (z0_ray < z0 * (1 - 1e-3))
    assert visible.mean() > 0.4 and occluded.sum() > 0
    # camera-0 ray through the projected point reaches the same point; back to image 1 exactly
    back, zb = S.project_points(p0[visible], z0_ray[visible], pair)
    assert np.max(np.abs(back - q1[visible])) < 1e-3
    np.testing.assert_allclose(zb, z1[visible], rtol=1e-9)
    # with the rendered depth maps: image-0 pixel centres -> image 1 -> rounded pixel -> depth1
    q0 = _pixel_centres(pair, 6000, 1, view=0)
    d0 = pair.depth0[q0[:, 1].astype(int), q0[:, 0].astype(int)].astype(np.float64)
    p1, _zp = S.project_points(q0, d0, pair)
    lab = S.label_matches(pair, q0, p1)
    r = np.round(p1[lab]).astype(int)
    okr = (r[:, 0] >= 0) & (r[:, 0] < pair.size[0]) & (r[:, 1] >= 0) & (r[:, 1] < pair.size[1])
    X0 = _backproject(K0, R0, t0, q0[lab][okr], d0[lab][okr])
    X1 = _backproject(K1, R1, t1, r[okr].astype(np.float64), pair.depth1[r[okr, 1], r[okr, 0]].astype(np.float64))
    gsd = d0[lab][okr] / K0[0, 0]
    err = np.linalg.norm(X1 - X0, axis=1) / gsd  # in pixel footprints (rounding <= ~0.7 px)
    assert np.median(err) < 1.0 and np.quantile(err, 0.95) < 3.0


# ------------------------------------------------------------------------------ labels
def test_labels_exact_shifted_and_map_lookup(pair):
    w, h = pair.size
    rng = np.random.default_rng(5)
    k0 = rng.uniform([-0.5, -0.5], [w - 0.5, h - 0.5], (4000, 2))
    z0 = S.keypoint_depth(pair, k0)
    ok = np.isfinite(z0)
    k0, z0 = k0[ok], z0[ok]
    k1, z1 = S.project_points(k0, z0, pair)
    lab = S.label_matches(pair, k0, k1)
    # independent visibility check from image 1's rendered depth map, away from depth edges:
    # inverse depth is affine in pixel coordinates on a plane, so its bilinear interpolation is exact
    inside = (k1[:, 0] > 1) & (k1[:, 0] < w - 2) & (k1[:, 1] > 1) & (k1[:, 1] < h - 2) & (z1 > 0)
    ki = np.floor(k1[inside]).astype(int)
    patch = np.stack([pair.depth1[ki[:, 1] + dy, ki[:, 0] + dx] for dy in (-1, 0, 1, 2) for dx in (-1, 0, 1, 2)], 1)
    smooth = patch.max(1) <= patch.min(1) * 1.05
    fx, fy = (k1[inside] - ki).T
    inv = 1.0 / pair.depth1.astype(np.float64)
    q = [inv[ki[:, 1] + dy, ki[:, 0] + dx] for dy in (0, 1) for dx in (0, 1)]
    d_bil = 1.0 / ((1 - fy) * ((1 - fx) * q[0] + fx * q[1]) + fy * ((1 - fx) * q[2] + fx * q[3]))
    d1 = np.full(len(k1), np.nan)
    d1[inside] = np.where(smooth, d_bil, np.nan)
    vis = np.abs(d1 - z1) <= 1e-4 * z1
    occ = d1 < z1 * 0.9
    assert vis.sum() > 500 and occ.sum() > 20
    assert lab[vis].all()
    assert not lab[occ].any()
    assert 0.3 < lab.mean() < 1.0
    # shifted by 10 px in a random direction: all false
    ang = rng.uniform(0, 2 * np.pi, len(k1))
    shifted = k1 + 10.0 * np.column_stack([np.cos(ang), np.sin(ang)])
    assert not S.label_matches(pair, k0, shifted).any()
    # a 2 px shift stays within the 3 px threshold
    assert np.array_equal(S.label_matches(pair, k0, k1 + np.array([2.0, 0.0])), lab)
    # depth-map lookup agrees with exact ray casting on nearly all points; torch input works
    lab_map = S.label_matches(pair, torch.from_numpy(k0), torch.from_numpy(k1), depth_lookup="map")
    assert (lab_map == lab).mean() > 0.97
    # the sampled map depth equals the exact depth where the surface is locally flat in depth
    zm = S.keypoint_depth(pair, k0, method="map")
    assert np.nanmedian(np.abs(zm - z0) / z0) < 1e-3


def test_occluded_point_labelled_false():
    scene = S.make_urban_scene(4, num_buildings=1, region=(-15.0, -15.0, 15.0, 15.0), size_range=(16.0, 16.0),
                               height_range=(60.0, 60.0))
    empty = S.make_urban_scene(4, num_buildings=0)
    cx, cy = scene.centers[0]
    G = np.array([[cx, cy - 25.0, 0.0]])  # on the ground behind the building as seen from camera 1
    K = S.intrinsics((160, 120), 65.0)
    R0, t0 = S.uav_pose([cx, cy - 25.0, 100.0])
    R1, t1 = S.uav_pose([cx, cy + 80.0, 60.0], heading=-90.0, oblique=50.0)
    results = {}
    for name, sc in (("building", scene), ("empty", empty)):
        p = S.make_pair(sc, K, R0, t0, K, R1, t1, (160, 120))
        k0, _ = _project(K, R0, t0, G)
        k1, _ = _project(K, R1, t1, G)
        assert 0 < k1[0, 0] < 159 and 0 < k1[0, 1] < 119
        results[name] = bool(S.label_matches(p, k0, k1)[0])
    assert results == {"building": False, "empty": True}


# ------------------------------------------------------------------------------ pairs
def test_determinism_and_seed_dependence():
    a = S.render_pair(7, size=(120, 90))
    b = S.render_pair(7, size=(120, 90))
    c = S.render_pair(8, size=(120, 90))
    for name in ("image0", "image1", "depth0", "depth1", "K0", "R0", "t0", "R1", "t1"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.scene.centers, b.scene.centers)
    assert not np.array_equal(a.image0, c.image0)
    assert a.seed == 7


def test_sizes_ranges_and_survey_geometry(pair):
    w, h = pair.size
    assert (w, h) == (320, 240)
    for im in (pair.image0, pair.image1):
        assert im.shape == (240, 320, 3) and im.dtype == np.float32
        assert im.min() >= 0.0 and im.max() <= 1.0 and im.std() > 0.05
    for d in (pair.depth0, pair.depth1):
        assert d.shape == (240, 320) and d.dtype == np.float32
        assert (d[np.isfinite(d)] > 0).all()
    for R in (pair.R0, pair.R1):
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    info = pair.info
    assert pair.center(0)[2] == pytest.approx(info["altitude"]) == pytest.approx(pair.center(1)[2])
    assert pair.scene.num_buildings == 30
    for seed in range(6):
        p = S.render_pair(seed, size=(64, 48))
        i = p.info
        assert 60 <= i["altitude"] <= 200 and 0 <= i["oblique"] <= 45 and abs(i["yaw_difference"]) <= 30
        assert 0.6 <= i["overlap"] <= 0.8 and 5 <= p.scene.num_buildings <= 40
        assert (p.scene.heights >= 5).all() and (p.scene.heights <= min(80, i["altitude"] / 2) + 1e-9).all()
        # optical axis tilt from nadir = oblique up to the jitter
        tilt = math.degrees(math.acos(-p.R0[2, 2]))
        assert abs(tilt - i["oblique"]) <= 2.0 + 1e-6
        # realised overlap on the ground plane is close to the requested one
        g = S.ground_points(p.K0, p.R0, p.t0, 64, 48)
        frac = S.in_image(p.K1, p.R1, p.t1, g, 64, 48).mean()
        assert frac >= i["overlap"] - 0.1


def test_render_time_and_full_size(full_pair):
    p, dt = full_pair
    assert p.image0.shape == (600, 800, 3) and p.depth1.shape == (600, 800)
    assert dt < 10.0


@pytest.mark.parametrize("seed", [0, 7])
def test_sift_matches_are_mostly_correct(full_pair, seed):
    cv2 = pytest.importorskip("cv2")
    p = full_pair[0] if seed == 0 else S.render_pair(seed)
    sift = cv2.SIFT_create(nfeatures=2000)
    k0, d0 = sift.detectAndCompute(_gray(p.image0), None)
    k1, d1 = sift.detectAndCompute(_gray(p.image1), None)
    knn = cv2.BFMatcher().knnMatch(d0, d1, k=2)
    good = [m for m, n in knn if m.distance < 0.8 * n.distance]
    p0 = np.array([k0[m.queryIdx].pt for m in good])
    p1 = np.array([k1[m.trainIdx].pt for m in good])
    lab = S.label_matches(p, p0, p1)
    print(f"\nseed {seed}: {len(good)} SIFT matches, {lab.mean():.3f} labelled true")
    assert len(good) >= 200
    assert lab.mean() > 0.5


def test_procedural_textures():
    a = S.render_pair(2, size=(96, 72), texture_source="procedural")
    b = S.render_pair(2, size=(96, 72), texture_source="skimage")
    assert a.scene.texture_source == "procedural" and b.scene.texture_source == "skimage"
    np.testing.assert_array_equal(a.depth0, b.depth0)  # same geometry, different textures
    assert not np.allclose(a.image0, b.image0) and a.image0.std() > 0.05


# ------------------------------------------------------------------------------ monocular
def _discordance(a, b, seed=0, n=200_000):
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, a.size, (2, n))
    a, b = a.reshape(-1), b.reshape(-1)
    keep = np.isfinite(a[i]) & np.isfinite(a[j]) & (a[i] != a[j])
    i, j = i[keep], j[keep]
    return float(np.mean(np.sign(a[i] - a[j]) * np.sign(b[i] - b[j]) < 0))


def test_monocular_simulator(pair):
    depth = pair.depth0.copy()
    depth[:10, :20] = np.nan
    exact = S.simulate_monocular_depth(depth, strength=0.0, seed=3)
    valid = np.isfinite(depth)
    assert np.array_equal(np.isfinite(exact), valid) and (exact[valid] > 0).all()
    order = np.argsort(depth[valid], kind="stable")
    assert (np.diff(exact[valid][order]) >= 0).all()  # ordering preserved exactly
    inv = 1.0 / exact[valid].astype(np.float64)  # affine in inverse depth
    A = np.column_stack([1.0 / depth[valid], np.ones(valid.sum())])
    coef, *_ = np.linalg.lstsq(A, inv, rcond=None)
    np.testing.assert_allclose(A @ coef, inv, rtol=1e-5)
    errors = [_discordance(depth, S.simulate_monocular_depth(depth, strength=s, seed=3)) for s in (0.0, 0.25, 0.5, 1.0)]
    assert errors[0] == 0.0 and errors[0] < errors[1] < errors[2] < errors[3]
    strong = S.simulate_monocular_depth(torch.from_numpy(depth), strength=1.0, seed=3)
    assert np.array_equal(np.isfinite(strong), valid) and (strong[valid] > 0).all()
    np.testing.assert_array_equal(strong, S.simulate_monocular_depth(depth, strength=1.0, seed=3))
    assert not np.array_equal(strong, S.simulate_monocular_depth(depth, strength=1.0, seed=4))
    disp = S.simulate_monocular_depth(depth, strength=0.5, seed=3, output="inverse_depth")
    np.testing.assert_allclose(disp[valid], 1.0 / S.simulate_monocular_depth(depth, strength=0.5, seed=3)[valid], rtol=1e-5)


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    "call, word",
    [
        (lambda p: S.render_pair(-1), "seed"),
        (lambda p: S.render_pair(0, size=(0, 10)), "size"),
        (lambda p: S.render_pair(0, altitude=-5.0), "altitude"),
        (lambda p: S.render_pair(0, oblique=80.0), "oblique"),
        (lambda p: S.render_pair(0, overlap=1.5), "overlap"),
        (lambda p: S.render_pair(0, texture_source="photo"), "texture_source"),
        (lambda p: S.render_pair(0, num_buildings=2.5), "num_buildings"),
        (lambda p: S.render_pair(0, scene="city"), "scene"),
        (lambda p: S.make_urban_scene(0, region=(10, 0, 0, 10)), "region"),
        (lambda p: S.make_urban_scene(0, height_range=(50, 10)), "height_range"),
        (lambda p: S.make_urban_scene(0, num_buildings=5, region=(0, 0, 1, 1)), "num_buildings"),
        (lambda p: S.uav_pose([0, 0], oblique=10.0), "position"),
        (lambda p: S.uav_pose([0, 0, 100], oblique=95.0), "oblique"),
        (lambda p: S.intrinsics((800, 600), hfov=0.0), "hfov"),
        (lambda p: S.render_view(p.scene, p.K0, 2 * p.R0, p.t0, (32, 24)), "R must"),
        (lambda p: S.render_view(p.scene, p.K0, p.R0, p.t0, (32, 24), image_noise=-1.0), "image_noise"),
        (lambda p: S.render_view(p.scene, p.K0, *S.uav_pose([*p.scene.centers[0], 1.0]), (32, 24)), "camera must lie outside"),
        (lambda p: S.raycast_depth(p.scene, p.K0, p.R0, p.t0, np.zeros((3, 3))), "points"),
        (lambda p: S.project_points(np.zeros((4, 2)), np.ones(3), p), "depth0_values"),
        (lambda p: S.project_points(np.zeros((4, 2)), -np.ones(4), p), "depth0_values"),
        (lambda p: S.project_points([[0.0, 0.0]], np.ones(1), p), "kpts0"),
        (lambda p: S.project_points(np.zeros((1, 2)), np.ones(1), "pair"), "pair"),
        (lambda p: S.label_matches(p, np.zeros((4, 3)), np.zeros((4, 3))), "kpts0"),
        (lambda p: S.label_matches(p, np.zeros((4, 2)), np.zeros((5, 2))), "kpts1"),
        (lambda p: S.label_matches(p, np.full((4, 2), np.nan), np.zeros((4, 2))), "kpts0"),
        (lambda p: S.label_matches(p, np.zeros((4, 2)), np.zeros((4, 2)), threshold=0.0), "threshold"),
        (lambda p: S.label_matches(p, np.zeros((4, 2)), np.zeros((4, 2)), depth_lookup="nearest"), "depth_lookup"),
        (lambda p: S.keypoint_depth(p, np.zeros((4, 2)), view=2), "view"),
        (lambda p: S.keypoint_depth(p, np.zeros((4, 2)), method="bicubic"), "method"),
        (lambda p: S.simulate_monocular_depth(np.ones((2, 3, 4))), "depth"),
        (lambda p: S.simulate_monocular_depth(np.zeros((4, 4))), "depth"),
        (lambda p: S.simulate_monocular_depth(np.full((4, 4), np.inf)), "depth"),
        (lambda p: S.simulate_monocular_depth(np.ones((4, 4)), strength=-0.1), "strength"),
        (lambda p: S.simulate_monocular_depth(np.ones((4, 4)), seed=1.5), "seed"),
        (lambda p: S.simulate_monocular_depth(np.ones((4, 4)), output="disparity"), "output"),
    ],
)
def test_bad_input_raises(pair, call, word):
    with pytest.raises(InvalidInputError, match=word):
        call(pair)


def test_unknown_keyword_is_an_error():
    with pytest.raises(TypeError):
        S.render_pair(0, altitdue=100.0)
