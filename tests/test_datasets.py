"""Dataset loaders (depthguided_torch.evaluation.datasets) on small files written by the tests."""

import json

import numpy as np
import pytest
from scenes import R1, T1, K, two_plane_scene

from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.evaluation import datasets as D


# ----------------------------------------------------------------------------- helpers
def _write_png(path, w, h, seed=0):
    from PIL import Image

    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(path)


@pytest.fixture(scope="module")
def scene():
    return two_plane_scene(n_inliers=300, seed=0)


def _pose_json(folder, scene, **extra):
    """A pairs file of one pair with matches and (by default) depth maps of the two-plane scene."""
    np.savez(folder / "m.npz", kpts0=scene["kpts0"].numpy(), kpts1=scene["kpts1"].numpy())
    np.save(folder / "d0.npy", scene["depth0"].numpy())
    np.save(folder / "d1.npy", scene["depth1"].numpy())
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R1, T1
    entry = {"name": "two_planes", "K0": K.tolist(), "K1": K.tolist(), "T_0to1": T.tolist(),
             "depth0": "d0.npy", "depth1": "d1.npy", "matches": "m.npz"}
    entry.update(extra)
    entry = {k: v for k, v in entry.items() if v is not None}
    (folder / "pairs.json").write_text(json.dumps({"pairs": [entry]}))
    return folder / "pairs.json"


# ----------------------------------------------------------------------------- specs
@pytest.mark.parametrize("spec, expected", [
    ("middlebury", ("middlebury", None)),
    ("synthetic", ("synthetic", 20)),
    ("synthetic:3", ("synthetic", 3)),
    ("suird:/x", ("suird", "/x")),
    ("adelaide:rel/dir", ("adelaide", "rel/dir")),
    ("pairs:a.json", ("pairs", "a.json")),
])
def test_parse_dataset_spec(spec, expected):
    assert D.parse_dataset_spec(spec) == expected


@pytest.mark.parametrize("spec", ["", "kitti", "middlebury:x", "synthetic:0", "synthetic:two", "suird:", "pairs:"])
def test_parse_dataset_spec_errors(spec):
    with pytest.raises(InvalidInputError, match="--dataset"):
        D.parse_dataset_spec(spec)


def test_missing_folders_and_files(tmp_path):
    with pytest.raises(InvalidInputError, match="does not exist"):
        D.load_dataset(f"suird:{tmp_path / 'nope'}")
    with pytest.raises(InvalidInputError, match="does not exist"):
        D.load_dataset(f"pairs:{tmp_path / 'nope.json'}")
    with pytest.raises(InvalidInputError, match="--depth-dir"):
        D.load_dataset("synthetic:1", depth_dir=str(tmp_path))


# ----------------------------------------------------------------------------- SUIRD
@pytest.fixture()
def suird_dir(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "labels").mkdir()
    for name in ("Extreme_1", "Scaling_2"):
        np.savez(tmp_path / "labels" / f"{name}.npz", pts1=rng.uniform(0, 799, (30, 2)).astype(np.float32),
                 pts2=rng.uniform(0, 799, (30, 2)).astype(np.float32), label=(rng.random(30) > 0.5).astype(np.uint8),
                 frame_wh=np.array([800, 600]))
    return tmp_path


def test_suird_loader(suird_dir):
    pairs = list(D.load_suird(str(suird_dir)))
    assert [p.name for p in pairs] == ["Extreme_1", "Scaling_2"]
    with np.load(suird_dir / "labels" / "Extreme_1.npz") as z:
        np.testing.assert_array_equal(pairs[0].kpts0, z["pts1"])
        np.testing.assert_array_equal(pairs[0].truth, z["label"].astype(bool))
    assert pairs[0].depth0 is None and pairs[0].meta["frame_wh"] == (800, 600)


def test_suird_depth_dir_resized_to_frame(suird_dir, tmp_path_factory):
    ddir = tmp_path_factory.mktemp("depth")
    for name in ("Extreme_1", "Scaling_2"):
        small = np.arange(300 * 400, dtype=np.float32).reshape(300, 400) + 1
        np.save(ddir / f"{name}_0.npy", small)
        np.save(ddir / f"{name}_r.npy", 2 * small)  # the image stem works too
    pairs = D.load_dataset(f"suird:{suird_dir}", depth_dir=str(ddir))
    assert pairs[0].depth0.shape == (600, 800) and pairs[0].depth1.shape == (600, 800)
    assert pairs[0].depth0[0, 0] == 1 and pairs[0].depth0[-1, -1] == 300 * 400
    np.testing.assert_array_equal(pairs[0].depth1, 2 * pairs[0].depth0)
    (ddir / "Scaling_2_r.npy").unlink()
    with pytest.raises(InvalidInputError, match="Scaling_2_1"):
        D.load_dataset(f"suird:{suird_dir}", depth_dir=str(ddir))


def test_on_error_leaves_out_an_unreadable_pair_without_shifting_the_others(suird_dir, tmp_path_factory):
    ddir = tmp_path_factory.mktemp("depth_on_error")
    for name in ("Broken_0", "Extreme_1", "Scaling_2"):
        for view in (0, 1):
            np.save(ddir / f"{name}_{view}.npy", np.linspace(1, 5, 60 * 80, dtype=np.float32).reshape(60, 80))
    (suird_dir / "labels" / "Broken_0.npz").write_bytes(b"not an npz")
    with pytest.raises(InvalidInputError, match="Broken_0.npz"):
        D.load_dataset(f"suird:{suird_dir}")
    seen = []
    pairs = D.load_dataset(f"suird:{suird_dir}", depth_dir=str(ddir), depth_noise=0.5,
                           on_error=lambda name, exc: seen.append((name, type(exc))))
    assert [p.name for p in pairs] == ["Extreme_1", "Scaling_2"] and seen == [("Broken_0", InvalidInputError)]
    with np.load(suird_dir / "labels" / "Extreme_1.npz") as z:  # repaired: the others keep their depth-noise seeds
        np.savez(suird_dir / "labels" / "Broken_0.npz", **z)
    fixed = D.load_dataset(f"suird:{suird_dir}", depth_dir=str(ddir), depth_noise=0.5)
    assert [p.name for p in fixed] == ["Broken_0", "Extreme_1", "Scaling_2"]
    np.testing.assert_array_equal(fixed[2].depth1, pairs[1].depth1)


def test_adelaide_unreadable_points_file_names_it(adelaide_dir):
    folder, _ = adelaide_dir
    (folder / "bad_pts.txt").write_text("x y z\n")
    with pytest.raises(InvalidInputError, match="cannot read AdelaideRMF points file .*bad_pts.txt"):
        D.load_dataset(f"adelaide:{folder}")
    seen = []
    (pair,) = D.load_dataset(f"adelaide:{folder}", on_error=lambda name, exc: seen.append(name))
    assert pair.name == "hall" and seen == ["bad"]


# ----------------------------------------------------------------------------- AdelaideRMF
@pytest.fixture()
def adelaide_dir(tmp_path):
    rng = np.random.default_rng(1)
    rows = np.c_[rng.uniform(0, 60, (20, 2)), np.ones(20), rng.uniform(0, 60, (20, 2)), np.ones(20), rng.integers(0, 3, 20)]
    np.savetxt(tmp_path / "hall_pts.txt", rows)
    _write_png(tmp_path / "hallA.png", 64, 48)
    _write_png(tmp_path / "hallB.png", 64, 48, seed=1)
    return tmp_path, rows


def test_adelaide_loader(adelaide_dir):
    folder, rows = adelaide_dir
    (pair,) = D.load_dataset(f"adelaide:{folder}", with_images=True)
    np.testing.assert_allclose(pair.kpts0, rows[:, :2].astype(np.float32))
    np.testing.assert_allclose(pair.kpts1, rows[:, 3:5].astype(np.float32))
    np.testing.assert_array_equal(pair.truth, rows[:, 6] > 0)
    assert pair.image0.shape == (48, 64, 3)


def test_adelaide_depth_dir_and_noise(adelaide_dir, tmp_path_factory):
    folder, _ = adelaide_dir
    ddir = tmp_path_factory.mktemp("adepth")
    np.save(ddir / "hallA.npy", np.full((24, 32), 5.0, np.float32))
    np.save(ddir / "hall_1.npy", np.linspace(1, 2, 48 * 64, dtype=np.float32).reshape(48, 64))
    (pair,) = D.load_dataset(f"adelaide:{folder}", depth_dir=str(ddir))
    assert pair.depth0.shape == (48, 64) and np.all(pair.depth0 == 5.0)
    (noisy,) = D.load_dataset(f"adelaide:{folder}", depth_dir=str(ddir), depth_noise=0.5)
    assert noisy.meta["depth_noise"] == 0.5 and not np.allclose(noisy.depth1, pair.depth1)
    with pytest.raises(InvalidInputError, match="--depth-noise needs depth"):
        D.load_dataset(f"adelaide:{folder}", depth_noise=0.5)


def test_adelaide_bad_columns(tmp_path):
    np.savetxt(tmp_path / "x_pts.txt", np.zeros((3, 5)))
    with pytest.raises(InvalidInputError, match="7 columns"):
        D.load_dataset(f"adelaide:{tmp_path}")


# ----------------------------------------------------------------------------- posed pairs
def test_pairs_json_labels_from_depth(tmp_path, scene):
    (pair,) = D.load_dataset(f"pairs:{_pose_json(tmp_path, scene)}")
    assert pair.name == "two_planes" and pair.depth0.shape == scene["depth0"].shape
    np.testing.assert_array_equal(pair.truth, scene["truth"].numpy())
    assert np.all(pair.meta["label_source"] == 0)


def test_pairs_json_pose0_pose1_equals_relative_pose(tmp_path, scene):
    P0 = np.eye(4)
    P0[:3, 3] = [0.3, -0.2, 1.0]  # world-to-camera 0
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R1, T1
    P1 = T @ P0
    path = _pose_json(tmp_path, scene, T_0to1=None, pose0=P0.tolist(), pose1=P1.tolist())
    (entry,) = json.loads(path.read_text())["pairs"]
    assert "T_0to1" not in entry
    (pair,) = D.load_dataset(f"pairs:{path}")
    np.testing.assert_array_equal(pair.truth, scene["truth"].numpy())


def test_pairs_json_sampson_without_depth(tmp_path, scene):
    (pair,) = D.load_dataset(f"pairs:{_pose_json(tmp_path, scene, depth0=None, depth1=None)}")
    assert np.all(pair.meta["label_source"] == 2)
    truth = scene["truth"].numpy()
    assert pair.truth[truth].all()  # true matches lie on their epipolar lines
    assert pair.truth[~truth].mean() < 0.05  # random outliers rarely do


def test_label_by_pose_depth_consistency_rejects_occluded():
    # a point whose reprojection lands on a nearer surface in image 1 is occluded: false
    k0 = np.array([[320.0, 240.0]])
    d0 = np.full((480, 640), 10.0)
    z1 = np.full((480, 640), 10.0)
    R, t = np.eye(3), np.array([0.5, 0.0, 0.0])
    k1 = k0 + [K[0, 0] * 0.5 / 10.0, 0.0]
    ok, src = D.label_by_pose(k0, k1, K, K, R, t, d0, z1)
    assert ok[0] and src[0] == 0
    ok, _ = D.label_by_pose(k0, k1, K, K, R, t, d0, np.full((480, 640), 5.0))
    assert not ok[0]


@pytest.mark.parametrize("change, message", [
    ({"K0": None}, "K0"),
    ({"K1": [[1, 0], [0, 1]]}, "K1"),
    ({"T_0to1": None}, "T_0to1"),
    ({"matches": None}, "matches"),
    ({"depth1": None}, "both depth0 and depth1"),
    ({"matches": "missing.npz"}, "does not exist"),
])
def test_pairs_json_errors(tmp_path, scene, change, message):
    with pytest.raises(InvalidInputError, match=message):
        D.load_dataset(f"pairs:{_pose_json(tmp_path, scene, **change)}")


def test_pairs_json_not_json(tmp_path):
    (tmp_path / "p.json").write_text("{not json")
    with pytest.raises(InvalidInputError, match="JSON"):
        D.load_dataset(f"pairs:{tmp_path / 'p.json'}")


def test_pairs_json_with_images_and_sift_matches_synthetic_labels(tmp_path):
    from PIL import Image

    from depthguided_torch.evaluation.synthetic import label_matches, render_pair

    sp = render_pair(2, size=(240, 180))
    for i, (im, d) in enumerate(((sp.image0, sp.depth0), (sp.image1, sp.depth1))):
        Image.fromarray((im * 255).round().astype(np.uint8)).save(tmp_path / f"im{i}.png")
        np.save(tmp_path / f"d{i}.npy", d)
    R = sp.R1 @ sp.R0.T
    t = sp.t1 - R @ sp.t0
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    entry = {"image0": "im0.png", "image1": "im1.png", "depth0": "d0.npy", "depth1": "d1.npy",
             "K0": sp.K0.tolist(), "K1": sp.K1.tolist(), "T_0to1": T.tolist()}
    (tmp_path / "p.json").write_text(json.dumps([entry]))
    (pair,) = D.load_dataset(f"pairs:{tmp_path / 'p.json'}", sift="opencv", num_features=500)
    assert pair.name == "pair_0" and len(pair.kpts0) > 50 and "sift" in pair.meta
    exact = label_matches(sp, pair.kpts0, pair.kpts1)
    assert (pair.truth == exact).mean() > 0.97


# ----------------------------------------------------------------------------- synthetic
@pytest.fixture(scope="module")
def synthetic_pair():
    return next(D.load_synthetic(1, first_seed=4, size=(240, 180), sift="opencv", num_features=500))


def test_synthetic_labels_and_depth(synthetic_pair):
    from depthguided_torch.evaluation.synthetic import label_matches, render_pair

    p = synthetic_pair
    sp = render_pair(4, size=(240, 180))
    assert p.name == "urban_004" and p.image0.dtype == np.uint8 and p.image0.shape == (180, 240, 3)
    np.testing.assert_array_equal(p.truth, label_matches(sp, p.kpts0, p.kpts1))
    np.testing.assert_array_equal(p.depth0, sp.depth0)
    assert len(p.kpts0) > 30 and p.truth.mean() > 0.5
    assert p.meta["sift"]["orientation0"].shape == (len(p.kpts0),)


def test_synthetic_monocular_depth_keeps_labels(synthetic_pair):
    noisy = D.with_monocular_depth(synthetic_pair, 0.5, seed=4)
    np.testing.assert_array_equal(noisy.truth, synthetic_pair.truth)
    np.testing.assert_array_equal(np.isnan(noisy.depth0), np.isnan(synthetic_pair.depth0))
    assert not np.allclose(noisy.depth0, synthetic_pair.depth0, equal_nan=True)
    with pytest.raises(InvalidInputError, match="depth noise needs depth"):
        D.with_monocular_depth(D.LabelledPair("x", np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool)), 0.5)


@pytest.mark.slow
def test_kornia_sift_matches_equal_extract_and_match():
    import torch

    from depthguided_torch.evaluation.synthetic import render_pair
    from depthguided_torch.matching.features import extract_and_match

    sp = render_pair(3, size=(160, 120))
    sm = D.sift_matches(sp.image0, sp.image1, num_features=300)
    to_t = lambda im: torch.from_numpy(im).permute(2, 0, 1).float()
    res = extract_and_match(to_t(sp.image0), to_t(sp.image1), num_features=300)
    m = res.mask[0]
    np.testing.assert_array_equal(sm.kpts0, res.kpts0_m[0][m].numpy())
    np.testing.assert_array_equal(sm.kpts1, res.kpts1_m[0][m].numpy())


def test_pairs_json_unreadable_image(tmp_path, scene):
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(InvalidInputError, match="cannot read image"):
        D.load_dataset(f"pairs:{_pose_json(tmp_path, scene, image0='bad.png')}")


def test_pairs_json_bad_matches_file(tmp_path, scene):
    path = _pose_json(tmp_path, scene)
    (tmp_path / "m.npz").write_bytes(b"not a zip")
    with pytest.raises(InvalidInputError, match="cannot read matches"):
        D.load_dataset(f"pairs:{path}")
    np.savez(tmp_path / "m.npz", a=np.zeros(3))
    with pytest.raises(InvalidInputError, match="kpts0"):
        D.load_dataset(f"pairs:{path}")
