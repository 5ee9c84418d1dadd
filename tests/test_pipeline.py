"""The image-pair pipeline and `depthguided match` on the real Motorcycle pair."""

import json

import numpy as np
import pytest
import torch

import depthguided_torch as dg
from depthguided_torch.cli import main
from depthguided_torch.evaluation.datasets import (
    disparity_labels,
    disparity_to_depth,
    load_motorcycle,
)
from depthguided_torch.evaluation.metrics import pair_metrics
from depthguided_torch.matching.images import image_to_tensor

pytest.importorskip("skimage")


@pytest.fixture(scope="module")
def moto():
    p = load_motorcycle()
    return {
        "i0": image_to_tensor(p.image0),
        "i1": image_to_tensor(p.image1),
        "d0": torch.from_numpy(disparity_to_depth(p.disparity0)),
        "d1": torch.from_numpy(disparity_to_depth(p.disparity1)),
        "disp": p.disparity0,
        "raw": p,
    }


def _metrics(res, disp, b=0):
    m = res.mask[b]
    k0, k1 = res.kpts0[b][m].numpy(), res.kpts1[b][m].numpy()
    truth, known = disparity_labels(k0, k1, disp)
    return pair_metrics(res.inliers[b][m].numpy()[known], truth[known])


def test_end_to_end_depth_guided_beats_global(moto):
    res = dg.DepthGuidedMatcher(filter=dg.DepthGuidedFilter(seed=0))(moto["i0"], moto["i1"], moto["d0"], moto["d1"])
    glob = dg.DepthGuidedMatcher(filter=dg.DepthGuidedFilter(local=False, seed=0))(moto["i0"], moto["i1"])
    assert res.kpts0.shape[0] == 1 and res.mask.sum() > 500
    m_dg, m_gl = _metrics(res, moto["disp"]), _metrics(glob, moto["disp"])
    assert m_dg.f1 >= m_gl.f1 + 0.15 and m_dg.precision >= m_gl.precision - 0.01
    assert set(res.timings) == {"depth", "features", "matching", "clustering", "fit"}
    assert res.filter.depth_used and not glob.filter.depth_used


def test_depth_estimator_is_used_and_maps_override(moto):
    calls = []

    class FromDisparity(torch.nn.Module):
        """A stand-in depth network: returns a fixed map of the image's size."""

        def forward(self, images):
            calls.append(images.shape)
            return torch.ones(images.shape[0], 1, *images.shape[-2:])

    m = dg.DepthGuidedMatcher(depth=FromDisparity(), filter=dg.DepthGuidedFilter(seed=0))
    small0, small1 = moto["i0"][:, :200, :300], moto["i1"][:, :200, :300]
    res = m(small0, small1)
    assert len(calls) == 2 and res.depth0.shape == (1, 1, 200, 300) and res.filter.depth_used
    m(small0, small1, moto["d0"][:200, :300], moto["d1"][:200, :300])
    assert len(calls) == 2, "explicit maps override the estimator"


def test_batched_pairs_and_no_depth_warning(moto):
    m = dg.DepthGuidedMatcher(num_features=1000, filter=dg.DepthGuidedFilter(seed=0))
    i0, i1 = moto["i0"][:, :240, :320], moto["i1"][:, :240, :320]
    flipped0, flipped1 = i0.flip(-1), i1.flip(-1)
    with pytest.warns(UserWarning, match="no depth source"):
        res = m(torch.stack([i0, flipped0]), torch.stack([i1, flipped1]))
    assert res.kpts0.shape[0] == 2 and res.inliers.shape == res.mask.shape
    assert not (res.inliers & ~res.mask).any()


def test_converters_give_the_same_filter_result(moto):
    f0 = dg.extract_features(moto["i0"], num_features=1500)
    f1 = dg.extract_features(moto["i1"], num_features=1500)
    matches = dg.match_descriptors(f0.descriptors, f1.descriptors, f0.mask, f1.mask)
    lg = dg.matches_from_lightglue(f0.keypoints, f1.keypoints, matches.matches0)
    i0 = torch.nonzero(matches.matches0[0] >= 0)[:, 0]
    idxs = torch.stack([i0, matches.matches0[0, i0]], -1)
    ko = dg.matches_from_kornia(f0.keypoints, f1.keypoints, idxs)
    flt = dg.DepthGuidedFilter(seed=0)
    a = flt(lg.kpts0, lg.kpts1, mask=lg.mask)
    b = flt(ko.kpts0, ko.kpts1, mask=ko.mask)
    assert torch.equal(a.inliers, b.inliers)


def test_bad_pipeline_input(moto):
    m = dg.DepthGuidedMatcher()
    with pytest.raises(dg.InvalidInputError, match="image0"):
        m(moto["i0"][0], moto["i1"])
    with pytest.raises(dg.InvalidInputError, match="same number"):
        m(torch.stack([moto["i0"]] * 2), moto["i1"])
    with pytest.raises(dg.InvalidInputError, match="both depth0 and depth1"):
        m(moto["i0"], moto["i1"], moto["d0"])
    with pytest.raises(dg.InvalidInputError, match="depth0 must be"):
        m(moto["i0"], moto["i1"], moto["d0"][:10], moto["d1"])
    with pytest.raises(dg.InvalidInputError, match="features"):
        dg.DepthGuidedMatcher(features="orb")
    with pytest.raises(dg.InvalidInputError, match="ratio"):
        dg.DepthGuidedMatcher(ratio=1.5)


@pytest.fixture(scope="module")
def image_files(tmp_path_factory, moto):
    from PIL import Image

    d = tmp_path_factory.mktemp("match")
    raw = moto["raw"]
    Image.fromarray(raw.image0[:240, :320]).save(d / "l.png")
    Image.fromarray(raw.image1[:240, :320]).save(d / "r.png")
    Image.fromarray(raw.image0[240:480, :320]).save(d / "l2.png")
    Image.fromarray(raw.image1[240:480, :320]).save(d / "r2.png")
    np.save(d / "d0.npy", moto["d0"][:240, :320].numpy())
    np.save(d / "d1.npy", moto["d1"][:240, :320].numpy())
    (d / "broken.png").write_bytes(b"\x89PNG not really")
    return d


def test_match_cli_single_pair(image_files, capsys):
    d = image_files
    rc = main(["match", str(d / "l.png"), str(d / "r.png"), "--depth0", str(d / "d0.npy"), "--depth1", str(d / "d1.npy"),
               "--out", str(d / "res.npz"), "--plot", str(d / "res.png"), "--num-features", "1500", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    with np.load(d / "res.npz") as z:
        assert z["kpts0"].shape == z["kpts1"].shape and z["inliers"].shape == (len(z["kpts0"]),)
        assert bool(z["depth_used"]) and z["inliers"].sum() == summary["kept"] > 50
        assert set(json.loads(str(z["timings"]))) == {"depth", "features", "matching", "clustering", "fit"}
    assert (d / "res.png").stat().st_size > 5000


def test_match_cli_pairs_resume_keep_going(image_files, capsys):
    d = image_files
    (d / "pairs.txt").write_text("# two good pairs and a broken one\nl.png r.png d0.npy d1.npy\nl2.png r2.png\nbroken.png r.png\n")
    out = d / "out"
    rc = main(["match", "--pairs", str(d / "pairs.txt"), "--out-dir", str(out), "--num-features", "800", "--json"])
    assert rc == 2 and "broken" in capsys.readouterr().err  # stops with the bad pair's name
    rc = main(["match", "--pairs", str(d / "pairs.txt"), "--out-dir", str(out), "--num-features", "800", "--keep-going", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 1 and summary["succeeded"] == 2 and summary["failed"] == 1
    rc = main(["match", "--pairs", str(d / "pairs.txt"), "--out-dir", str(out), "--num-features", "800", "--keep-going", "--resume", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert summary["skipped"] == 2 and summary["succeeded"] == 0
    assert sorted(p.name for p in out.iterdir()) == ["l2__r2.npz", "l__r.npz"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["missing.png", "r.png", "--out", "x.npz"], "does not exist"),
        (["broken.png", "r.png", "--out", "x.npz"], "cannot read image"),
        (["l.png", "--out", "x.npz"], "give IMAGE0 IMAGE1"),
        (["l.png", "r.png", "--out", "x.npz", "--depth0", "d0.npy"], "both --depth0 and --depth1"),
        (["l.png", "r.png", "--out", "x.npz", "--device", "cuda"], "CUDA"),
        (["--pairs", "nothere.txt", "--out-dir", "o"], "does not exist"),
    ],
)
def test_match_cli_errors(image_files, capsys, args, message):
    if "--device" in args and torch.cuda.is_available():
        pytest.skip("CUDA is available")
    d = image_files
    argv = ["match"] + [str(d / a) if a.endswith((".png", ".npz", ".npy", ".txt")) or a == "o" else a for a in args]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
