"""The Oxford affine-covariant layout (``oxford:DIR``): homography files, labels by transfer error,
the pairs of a folder, and its errors; on a sequence the test renders itself (the real data is
not needed)."""

import os

import numpy as np
import pytest

from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.evaluation.datasets import load_dataset, parse_dataset_spec
from depthguided_torch.evaluation.oxford import (
    homography_labels,
    oxford_items,
    read_homography,
)

cv2 = pytest.importorskip("cv2")
Image = pytest.importorskip("PIL.Image")

#: image 1 -> image k of the rendered sequence: a mild perspective change
H12 = np.array([[0.95, 0.08, 12.0], [-0.05, 1.02, 6.0], [2e-4, -1e-4, 1.0]])
H13 = np.array([[0.90, -0.10, 20.0], [0.07, 0.93, -4.0], [-1e-4, 2e-4, 1.0]])
TEXTURE = (320, 256)  # (W, H)


def _texture(seed=0):
    """A grey image with blobs and strokes at many scales (SIFT finds hundreds of keypoints)."""
    rng = np.random.default_rng(seed)
    w, h = TEXTURE
    img = np.full((h, w), 128, np.uint8)
    for _ in range(260):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        colour = int(rng.integers(0, 256))
        if rng.random() < 0.6:
            cv2.circle(img, c, int(rng.integers(2, 14)), colour, -1)
        else:
            d = (int(rng.integers(-30, 30)), int(rng.integers(-30, 30)))
            cv2.line(img, c, (c[0] + d[0], c[1] + d[1]), colour, int(rng.integers(1, 4)))
    return np.repeat(cv2.GaussianBlur(img, (3, 3), 0)[..., None], 3, axis=2)


def _write_xml(path, H):
    rows = "\n".join("  " + "  ".join(f"{v:.10e}" for v in r) for r in H)
    with open(path, "w") as f:
        f.write('<?xml version="1.0"?>\n<opencv_storage>\n<H13 type_id="opencv-matrix">\n  <rows>3</rows>\n  <cols>3</cols>\n'
                f"  <dt>d</dt>\n  <data>\n{rows}</data></H13>\n</opencv_storage>\n")


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """``img1.ppm``, ``img2.ppm`` with ``H1to2p`` (text), ``img3.png`` with ``H1to3p.xml`` and an
    image without homography (``img4.ppm``)."""
    root = tmp_path_factory.mktemp("oxford")
    img1 = _texture()
    Image.fromarray(img1).save(root / "img1.ppm")
    for k, H, ext in ((2, H12, "ppm"), (3, H13, "png"), (4, H12, "ppm")):
        Image.fromarray(cv2.warpPerspective(img1, H, TEXTURE, flags=cv2.INTER_LINEAR)).save(root / f"img{k}.{ext}")
    np.savetxt(root / "H1to2p", H12)
    _write_xml(root / "H1to3p.xml", H13)
    return root


def test_read_homography_text_and_xml(sequence, tmp_path):
    np.testing.assert_allclose(read_homography(str(sequence / "H1to2p")), H12, rtol=1e-9)
    np.testing.assert_allclose(read_homography(str(sequence / "H1to3p.xml")), H13, rtol=1e-9)
    bad = tmp_path / "H1to2p"
    for text in ("1 2 3\n4 5 6\n", "1 2 3 4 5 6 7 8 nan", "a b c d e f g h i"):
        bad.write_text(text)
        with pytest.raises(InvalidInputError, match="H1to2p"):
            read_homography(str(bad))
    bad.write_text("1 2 3 2 4 6 0 0 1")  # rank 2
    with pytest.raises(InvalidInputError, match="singular"):
        read_homography(str(bad))
    with pytest.raises(InvalidInputError, match="cannot read"):
        read_homography(str(tmp_path / "missing"))


def test_homography_labels_by_transfer_error():
    k0 = np.array([[10.0, 20.0], [100.0, 50.0], [200.0, 10.0]], np.float32)
    x = np.c_[k0, np.ones(3)] @ H12.T
    k1 = (x[:, :2] / x[:, 2:]).astype(np.float32) + np.array([[0.5, 0.0], [0.0, 2.9], [3.1, 0.0]], np.float32)
    truth, err = homography_labels(k0, k1, H12, tolerance=3.0)
    assert truth.tolist() == [True, True, False]
    np.testing.assert_allclose(err, [0.5, 2.9, 3.1], atol=1e-4)


def test_the_pairs_of_a_sequence_are_labelled_by_their_homographies(sequence):
    items = oxford_items(str(sequence), sift="opencv", num_features=1500)
    assert [name for name, _ in items] == ["img1-2", "img1-3"]  # img4 has no homography
    for (name, read), H in zip(items, (H12, H13)):
        pair = read()
        assert pair.name == name and len(pair.kpts0) > 100
        np.testing.assert_allclose(pair.meta["H"], H, rtol=1e-9)
        truth, err = homography_labels(pair.kpts0, pair.kpts1, H)
        assert np.array_equal(pair.truth, truth)
        # the rendered warp is exact: nearly every match is true, and within a pixel
        assert pair.truth.mean() > 0.9 and np.median(err[pair.truth]) < 1.0, (pair.truth.mean(), np.median(err))
        assert pair.image0.shape == (TEXTURE[1], TEXTURE[0], 3) and "sift" in pair.meta


def test_load_dataset_reads_an_oxford_folder(sequence):
    assert parse_dataset_spec(f"oxford:{sequence}") == ("oxford", str(sequence))
    pairs = load_dataset(f"oxford:{sequence}", sift="opencv", num_features=800)
    assert [p.name for p in pairs] == ["img1-2", "img1-3"]
    kornia_pairs = load_dataset(f"oxford:{sequence}", num_features=500)  # the command line's default SIFT
    assert kornia_pairs[0].meta["sift"]["backend"] == "kornia" and kornia_pairs[0].truth.mean() > 0.9
    with pytest.raises(InvalidInputError, match="oxford:DIR"):
        parse_dataset_spec("nonsense:x")
    with pytest.raises(InvalidInputError, match="needs a path"):
        parse_dataset_spec("oxford")


def test_bad_oxford_folders_are_clear_errors(sequence, tmp_path):
    with pytest.raises(InvalidInputError, match="does not exist"):
        oxford_items(str(tmp_path / "missing"))
    (tmp_path / "H1to2p").write_text(" ".join(map(str, H12.ravel())))
    with pytest.raises(InvalidInputError, match="one reference image"):
        oxford_items(str(tmp_path))
    Image.fromarray(_texture()).save(tmp_path / "a1.png")
    Image.fromarray(_texture()).save(tmp_path / "b1.png")
    with pytest.raises(InvalidInputError, match="a1.png, b1.png"):
        oxford_items(str(tmp_path))
    os.remove(tmp_path / "b1.png")
    with pytest.raises(InvalidInputError, match="no pair"):
        oxford_items(str(tmp_path))  # H1to2p without a2.<ext>
    with pytest.raises(InvalidInputError, match="tolerance"):
        oxford_items(str(sequence), tolerance=0)


GRAF = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "oxford_graf")


@pytest.mark.skipif(not os.path.isdir(GRAF), reason="the shared Oxford graf data is not on this machine")
def test_graf_homographies_take_the_projects_pixel_convention():
    """On the real graf1-2 the true matches lie about half a pixel from their transfer (the data's
    README measures 0.51 px with OpenCV's SIFT); a 0.5 or 1 px shift of the convention would
    show as more."""
    items = oxford_items(GRAF, sift="opencv", num_features=2000)
    assert [name for name, _ in items] == ["graf1-2", "graf1-3"]
    pair = items[0][1]()
    _, err = homography_labels(pair.kpts0, pair.kpts1, pair.meta["H"])
    shifted = homography_labels(pair.kpts0 + 1.0, pair.kpts1 + 1.0, pair.meta["H"])[1]
    assert np.median(err[err < 3]) < 0.6 and np.median(err[err < 3]) < np.median(shifted[shifted < 3])


def test_the_command_line_evaluates_an_oxford_folder(sequence, tmp_path, capsys):
    """``depthguided eval --dataset oxford:DIR``: the result names the pairs and holds the project's
    and a peer's rows; a missing folder is exit code 2 with one line naming it."""
    import json

    from depthguided_torch.cli import main

    out = tmp_path / "r.json"
    rc = main(["eval", "--dataset", f"oxford:{sequence}", "--sift", "opencv", "--num-features", "800",
               "--methods", "el-magsac++", "cv2-ransac", "--out", str(out), "--quiet"])
    assert rc == 0
    result = json.loads(out.read_text())
    assert [p["name"] for p in result["pairs"]] == ["img1-2", "img1-3"] and result["config"]["sift"] == "opencv"
    for method in ("el-magsac++", "cv2-ransac"):
        assert result["methods"][method]["summary"]["f1"] > 0.8  # an exact warp: nearly every match is true and kept
    capsys.readouterr()
    assert main(["eval", "--dataset", f"oxford:{tmp_path / 'missing'}", "--quiet"]) == 2
    assert "missing" in capsys.readouterr().err
