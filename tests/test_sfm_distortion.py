"""Lens distortion in database verification: keypoints undistorted before the filter, F / H written in raw pixels."""

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from sfm_scenes import geometries, synthetic_database, true_match_mask

import depthguided_torch as dg
from depthguided_torch.sfm import distortion, drivers
from depthguided_torch.sfm.colmap_db import to_colmap_models
from depthguided_torch.sfm.distortion import distorts, raw_models, undistort_keypoints


def _camera(model, params, width=1024, height=768):
    cam = pycolmap.Camera.create_from_model_name(1, model, 1000.0, width, height)
    cam.params = params
    return cam


def test_which_cameras_distort():
    assert not distorts(_camera("SIMPLE_PINHOLE", [1280, 512, 384]))
    assert not distorts(_camera("PINHOLE", [1280, 1200, 512, 384]))
    assert not distorts(_camera("SIMPLE_RADIAL", [1280, 512, 384, 0.0]))  # hloc's and import_images' cameras
    assert distorts(_camera("SIMPLE_RADIAL", [1280, 512, 384, 0.1]))
    assert distorts(_camera("OPENCV", [1280, 1280, 512, 384, 0.0, 0.0, 1e-3, 0.0]))


@pytest.mark.parametrize("model, params", [
    ("SIMPLE_RADIAL", [900.0, 510.0, 380.0, -0.2]),
    ("OPENCV", [900.0, 880.0, 515.0, 386.0, -0.25, 0.08, 1e-3, -5e-4]),
    ("OPENCV_FISHEYE", [600.0, 610.0, 512.0, 384.0, 0.05, -0.01, 0.0, 0.0]),
])
def test_undistorted_keypoints_are_the_pinhole_projections(model, params):
    """A point's distorted projection (COLMAP's corner convention), undistorted, lands where the
    camera's pinhole part projects it, in the pixel-centre convention."""
    cam = _camera(model, params)
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.5, 0.5, (200, 2)), np.ones(200)] * rng.uniform(2, 10, (200, 1))
    raw = np.asarray(cam.img_from_cam(X)) - 0.5
    K = np.asarray(cam.calibration_matrix())
    pinhole = X[:, :2] / X[:, 2:] @ K[:2, :2].T + K[:2, 2] - 0.5
    assert np.abs(raw - pinhole).max() > 5  # the distortion is visible
    np.testing.assert_allclose(undistort_keypoints(cam, raw), pinhole, atol=1e-6)


def test_keypoints_that_do_not_undistort_keep_their_coordinates():
    cam = _camera("SIMPLE_RADIAL", [1000.0, 400.0, 300.0, -3.0])  # not invertible far from the centre
    kpts = np.array([[399.5, 299.5], [4999.5, 4999.5]])
    out = undistort_keypoints(cam, kpts)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out[1], kpts[1])
    assert undistort_keypoints(cam, np.zeros((0, 2))).shape == (0, 2)


def _sampson(F, x0, x1):
    h0, h1 = np.c_[x0, np.ones(len(x0))], np.c_[x1, np.ones(len(x1))]
    l0, l1 = h0 @ F.T, h1 @ F
    return np.abs((h1 * l0).sum(1)) / np.sqrt(l0[:, 0] ** 2 + l0[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2)


def test_raw_models_fit_the_raw_coordinates_of_the_models_inliers():
    """Where raw and undistorted coordinates coincide, the raw models are the true F (a scene in
    depth) and H (a plane), fitted on the matches within the threshold only: a wild match does
    not pull them."""
    rng = np.random.default_rng(1)
    K = np.array([[800.0, 0, 500], [0, 800.0, 400], [0, 0, 1]])
    a = 0.2
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([-1.0, 0.1, 0.2])
    X = np.c_[rng.uniform(-2, 2, (80, 2)), rng.uniform(4, 9, 80)]
    x0h, x1h = X @ K.T, (X @ R.T + t) @ K.T
    x0, x1 = x0h[:, :2] / x0h[:, 2:], x1h[:, :2] / x1h[:, 2:]
    x1[0] += [0.0, 150.0]  # off its epipolar line
    Ki = np.linalg.inv(K)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = Ki.T @ tx @ R @ Ki
    m = np.c_[np.arange(80), np.arange(80)]
    assert _sampson(F, x0, x1)[0] > 10
    F_raw, _ = raw_models((x0, x1), (x0, x1), m, F, None, threshold=3.0)
    assert _sampson(F_raw, x0, x1)[1:].max() < 1e-6
    np.testing.assert_allclose(F_raw * np.sign(F_raw.flat[np.abs(F_raw).argmax()]), F / np.abs(F).max()
                               * np.sign(F.flat[np.abs(F).argmax()]), atol=1e-6)
    H = np.array([[1.02, 0.03, 12.0], [-0.02, 0.98, -7.0], [1e-5, 2e-5, 1.0]])
    y0 = rng.uniform(0, 1000, (60, 2))
    h = np.c_[y0, np.ones(60)] @ H.T
    y1 = h[:, :2] / h[:, 2:]
    y1[0] += 200.0
    _, H_raw = raw_models((y0, y1), (y0, y1), m[:60], None, H, threshold=3.0)
    np.testing.assert_allclose(H_raw, H, rtol=1e-6, atol=1e-9)
    assert raw_models((x0, x1), (x0, x1), m[:3], F, H, threshold=3.0) == (None, None)  # too few matches


@pytest.fixture(scope="module")
def distorted(tmp_path_factory):
    """A 6-image scene of a SIMPLE_RADIAL camera, k = 1 (keypoints moved by 7 px, 11 px at most)."""
    path = tmp_path_factory.mktemp("distorted") / "base.db"
    rec = synthetic_database(path, images=6, points=300, inlier_ratio=0.55, noise=0.7, radial=1.0)
    return path, rec


def _recall_precision(path, rec):
    kept = true = hits = 0
    with pycolmap.Database.open(str(path)) as db:
        for (a, b), tvg in geometries(path).items():
            m = np.asarray(db.read_matches(a, b), dtype=np.int64).reshape(-1, 2)
            t = true_match_mask(rec, a, b, m)
            inl = {tuple(r) for r in np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)}
            k = np.array([tuple(r) in inl for r in m])
            kept, true, hits = kept + k.sum(), true + t.sum(), hits + (k & t).sum()
    return hits / true, hits / kept


@pytest.mark.slow
def test_distortion_costs_no_recall_and_models_are_written_raw(distorted, tmp_path, monkeypatch):
    """On a distorting camera the verification keeps the recall of an undistorted one (0.998 here,
    0.982 when it fitted the raw keypoints), E holds on the undistorted camera
    coordinates, and F / H are the raw-pixel fits of :func:`raw_models`, in COLMAP's convention."""
    import shutil

    base, rec = distorted
    fixed, ignored = tmp_path / "fixed.db", tmp_path / "ignored.db"
    shutil.copy(base, fixed)
    shutil.copy(base, ignored)
    written = {}

    def spy(raw, undistorted, inlier_matches, F, H, threshold):
        out = raw_models(raw, undistorted, inlier_matches, F, H, threshold)
        written[len(written)] = (np.asarray(inlier_matches).copy(), out)
        return out

    with monkeypatch.context() as m:
        m.setattr(drivers, "raw_models", spy)
        dg.verify_colmap_database(fixed, progress=False, processes=1)
    dg.verify_colmap_database(ignored, progress=False, processes=1, undistort=False)  # as before distortion was handled
    r_fixed, p_fixed = _recall_precision(fixed, rec)
    r_ignored, _ = _recall_precision(ignored, rec)
    assert r_fixed > 0.99 and p_fixed > 0.98, (r_fixed, p_fixed)
    assert r_fixed > r_ignored + 0.01, (r_fixed, r_ignored)
    by_inliers = {m.tobytes(): out for m, out in written.values()}
    tvgs = geometries(fixed)
    assert len(written) == sum(len(t.inlier_matches) > 0 for t in tvgs.values()) == 15
    with pycolmap.Database.open(str(fixed)) as db:
        cam = db.read_all_cameras()[0]
        Ki = np.linalg.inv(np.asarray(cam.calibration_matrix()))
        for (a, b), tvg in tvgs.items():
            inl = np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)
            F_raw, H_raw = by_inliers[inl.tobytes()]
            Fc, Hc = to_colmap_models(F_raw, H_raw)
            np.testing.assert_allclose(np.asarray(tvg.F), Fc, atol=1e-12)
            if H_raw is not None:  # None where fewer than 4 kept matches follow H: no H written
                np.testing.assert_allclose(np.asarray(tvg.H), Hc, atol=1e-9)
            # E: the epipolar constraint on the undistorted camera coordinates of the inliers
            raw0, raw1 = (db.read_keypoints(i)[:, :2].astype(np.float64) - 0.5 for i in (a, b))
            n0 = np.c_[undistort_keypoints(cam, raw0)[inl[:, 0]] + 0.5, np.ones(len(inl))] @ Ki.T
            n1 = np.c_[undistort_keypoints(cam, raw1)[inl[:, 1]] + 0.5, np.ones(len(inl))] @ Ki.T
            line = n0 @ np.asarray(tvg.E).T
            assert np.median(np.abs((n1 * line).sum(1)) / np.hypot(line[:, 0], line[:, 1])) * 1280 < 1.0


def test_cameras_without_distortion_are_not_touched(tmp_path, monkeypatch):
    """A SIMPLE_RADIAL camera with k = 0 (as hloc imports them) verifies as before: the
    undistortion never runs."""
    path = tmp_path / "k0.db"
    synthetic_database(path, images=3, points=80, noise=0.3)
    with pycolmap.Database.open(str(path)) as db:
        cam = db.read_all_cameras()[0]
        radial = pycolmap.Camera.create_from_model_name(cam.camera_id, "SIMPLE_RADIAL", 1280.0, cam.width, cam.height)
        radial.params = [*cam.params, 0.0]
        radial.has_prior_focal_length = True
        db.update_camera(radial)

    def refuse(*args, **kwargs):
        raise AssertionError("undistort_keypoints ran on a camera without distortion")

    monkeypatch.setattr(drivers, "undistort_keypoints", refuse)
    monkeypatch.setattr(distortion, "undistort_keypoints", refuse)
    s = dg.verify_colmap_database(path, progress=False, processes=1)
    assert s.verified == 3 and s.degenerate == 0


def test_the_cli_passes_no_undistort():
    from depthguided_torch.cli.dispatch import build_parser
    from depthguided_torch.cli.verify import sfm_options_from_args

    parser = build_parser()
    for command in (["verify", "db.db"], ["sfm", "images", "--out", "out"]):
        assert sfm_options_from_args(parser.parse_args(command))["undistort"] is True
        assert sfm_options_from_args(parser.parse_args([*command, "--no-undistort"]))["undistort"] is False


def test_the_distortion_benchmark_runs_and_writes_its_table(tmp_path, capsys):
    import json

    from benchmark_scripts import load_benchmark_script

    bench = load_benchmark_script("bench_verify_distortion.py", "bench_verify_distortion")
    out = tmp_path / "d.json"
    assert bench.main(["--radial", "1.0", "--images", "3", "--points", "60", "--no-mapping", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["verifier"] for r in rows] == list(bench.RUNS)
    assert all(0 < r["recall"] <= 1 and r["verify_s"] > 0 for r in rows)
    assert "radial k" in capsys.readouterr().out


def test_depth_maps_are_sampled_at_the_raw_keypoints():
    """A depth map (a ``point_depth`` callable may return one) describes the raw image: where the
    keypoints are undistorted, the cache samples it at the raw ones."""
    import torch

    from depthguided_torch.sfm.image_depth import depth_at_keypoints

    depth_map = np.add.outer(np.arange(60.0), 2 * np.arange(80.0)).astype(np.float32) + 1  # (H, W), linear
    raw = np.array([[10.0, 20.0], [40.5, 30.25], [70.0, 5.0]])
    cache = drivers.ImageCache(lambda name: (raw, (80, 60)), lambda name, k, wh: depth_map,
                               undistort=lambda name, k: k + 3.0)
    kpts, d = cache("a")
    np.testing.assert_array_equal(kpts, raw + 3.0)
    np.testing.assert_allclose(d, depth_at_keypoints(torch.from_numpy(depth_map), raw, None))
    np.testing.assert_allclose(d, raw[:, 1] + 2 * raw[:, 0] + 1, rtol=1e-6)
    np.testing.assert_array_equal(cache.raw("a"), raw)
    plain = drivers.ImageCache(lambda name: (raw, (80, 60)), lambda name, k, wh: depth_map)
    assert plain("a")[1] is depth_map  # no undistortion: the map goes on to verify_pairs as before

