"""Peer methods (depthguided_torch.evaluation.peers) on cases with a known answer."""

import numpy as np
import pytest
from scenes import two_plane_scene

from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.evaluation import peers
from depthguided_torch.evaluation.datasets import LabelledPair

pytest.importorskip("cv2")

W, H = 640, 480


def _homography_pair(n_in=300, n_out=150, seed=0, noise=0.5):
    """Matches of a known homography plus uniform outliers."""
    rng = np.random.default_rng(seed)
    Hm = np.array([[1.05, 0.08, 12.0], [-0.04, 0.97, -7.0], [2e-5, -1e-5, 1.0]])
    p0 = np.c_[rng.uniform(0, W, n_in + n_out), rng.uniform(0, H, n_in + n_out)]
    q = np.c_[p0, np.ones(len(p0))] @ Hm.T
    p1 = q[:, :2] / q[:, 2:]
    p1[:n_in] += rng.normal(0, noise, (n_in, 2))
    p1[n_in:] = np.c_[rng.uniform(0, W, n_out), rng.uniform(0, H, n_out)]
    truth = np.r_[np.ones(n_in, bool), np.zeros(n_out, bool)]
    return LabelledPair("h", p0.astype(np.float32), p1.astype(np.float32), truth)


def _two_planes():
    s = two_plane_scene(n_inliers=600, seed=1)
    return LabelledPair("planes", s["kpts0"].numpy(), s["kpts1"].numpy(), s["truth"].numpy(), meta={"plane": s["plane"].numpy()})


def _pr(kept, truth):
    tp = (kept & truth).sum()
    return tp / max(kept.sum(), 1), tp / truth.sum()


@pytest.mark.parametrize("method", peers.OPENCV_HOMOGRAPHY_METHODS)
def test_opencv_homography_known_case(method):
    pair = _homography_pair()
    kept = peers.opencv_homography(pair, 3.0, 0, method=method)
    p, r = _pr(kept, pair.truth)
    assert kept.dtype == bool and kept.shape == pair.truth.shape
    assert p > 0.97 and r > 0.95


def test_opencv_homography_is_seeded_and_checks_input():
    pair = _homography_pair()
    np.testing.assert_array_equal(peers.opencv_homography(pair, 3.0, 5), peers.opencv_homography(pair, 3.0, 5))
    with pytest.raises(InvalidInputError, match="method"):
        peers.opencv_homography(pair, 3.0, 0, method="prosac")
    with pytest.raises(InvalidInputError, match="threshold"):
        peers.opencv_homography(pair, -1.0, 0)


def test_too_few_matches_keep_nothing():
    pair = LabelledPair("tiny", np.zeros((3, 2), np.float32), np.ones((3, 2), np.float32), np.ones(3, bool))
    for fn in (peers.opencv_homography, peers.opencv_fundamental, peers.sequential_homographies):
        assert not fn(pair, 3.0, 0).any()


def test_sequential_homographies_finds_both_planes():
    pair = _two_planes()
    single = peers.opencv_homography(pair, 3.0, 0)
    seq = peers.sequential_homographies(pair, 3.0, 0)
    plane = pair.meta["plane"]
    _, r_single = _pr(single, pair.truth)
    p_seq, r_seq = _pr(seq, pair.truth)
    assert r_single < 0.85  # one homography explains one plane only
    assert p_seq > 0.95 and r_seq > 0.95
    assert seq[plane == 0].mean() > 0.95 and seq[plane == 1].mean() > 0.95


def test_sequential_homographies_stops_below_min_inliers():
    pair = _homography_pair(n_in=12, n_out=100)
    assert peers.sequential_homographies(pair, 3.0, 0, min_inliers=15).sum() < 15


def test_fundamental_keeps_both_planes():
    pair = _two_planes()
    for thr in (3.0, 1.5):
        p, r = _pr(peers.opencv_fundamental(pair, thr, 0), pair.truth)
        assert p > 0.85 and r > 0.9


def _similarity_pair(n_in=300, n_out=150, seed=0):
    """Matches of a similarity (20 deg, scale 1.2) with consistent orientations and scales, plus
    outliers with random ones: what AdaLAM's local affine checks are built for."""
    rng = np.random.default_rng(seed)
    n = n_in + n_out
    p0 = np.c_[rng.uniform(0, W, n), rng.uniform(0, H, n)]
    a = np.deg2rad(20.0)
    A = 1.2 * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    c = np.array([W / 2, H / 2])
    p1 = (p0 - c) @ A.T + c + [10.0, -5.0]
    p1[:n_in] += rng.normal(0, 0.5, (n_in, 2))
    p1[n_in:] = np.c_[rng.uniform(0, W, n_out), rng.uniform(0, H, n_out)]
    o0 = rng.uniform(-180, 180, n)
    o1 = np.r_[o0[:n_in] + 20.0, rng.uniform(-180, 180, n_out)]
    s0 = rng.uniform(2, 10, n)
    s1 = np.r_[1.2 * s0[:n_in], rng.uniform(2, 10, n_out)]
    ratio = np.r_[rng.uniform(0.3, 0.7, n_in), rng.uniform(0.6, 0.8, n_out)]
    sift = {"orientation0": o0, "orientation1": o1, "scale0": s0, "scale1": s1, "ratio": ratio,
            "hw0": (H, W), "hw1": (H, W), "backend": "test"}
    truth = np.r_[np.ones(n_in, bool), np.zeros(n_out, bool)]
    return LabelledPair("sim", p0.astype(np.float32), p1.astype(np.float32), truth, meta={"sift": sift})


def test_adalam_known_similarity():
    pair = _similarity_pair()
    kept = peers.adalam(pair, 3.0, 0)
    p, r = _pr(kept, pair.truth)
    assert p > 0.97 and r > 0.9
    np.testing.assert_array_equal(kept, peers.adalam(pair, 3.0, 0))


def test_adalam_unavailable_without_features():
    pair = _homography_pair()
    with pytest.raises(peers.MethodUnavailable, match="cannot run"):
        peers.adalam(pair, 3.0, 0)


def test_adalam_checks_feature_shapes():
    pair = _similarity_pair()
    pair.meta["sift"]["scale1"] = pair.meta["sift"]["scale1"][:5]
    with pytest.raises(InvalidInputError, match="scale1"):
        peers.adalam(pair, 3.0, 0)


# ----------------------------------------------------------------------------- PoseLib, DEGENSAC, SupeRANSAC
NEW_F_PEERS = [("poselib", "poselib_fundamental"), ("pydegensac", "degensac_fundamental"),
               ("pysuperansac", "superansac_fundamental")]


@pytest.mark.parametrize("module, fn", NEW_F_PEERS)
def test_new_fundamental_peers_keep_both_planes(module, fn):
    pytest.importorskip(module)
    pair = _two_planes()
    for thr in (1.5, 3.0):
        kept = getattr(peers, fn)(pair, thr, 0)
        p, r = _pr(kept, pair.truth)
        assert kept.dtype == bool and kept.shape == pair.truth.shape
        assert p > 0.97 and r > 0.97, (fn, thr, p, r)


def test_superansac_homography_known_case():
    pytest.importorskip("pysuperansac")
    pair = _homography_pair()
    p, r = _pr(peers.superansac_homography(pair, 3.0, 0), pair.truth)
    assert p > 0.97 and r > 0.95
    # the fundamental peer's other path: PROSAC on ratio-ordered matches (pairs with SIFT metadata)
    sim = _similarity_pair()
    p, r = _pr(peers.superansac_fundamental(sim, 3.0, 0), sim.truth)
    assert p > 0.9 and r > 0.95


def _masks_in_a_fresh_process(fn: str, seeds) -> list:
    """``peers.<fn>(pair, 3.0, s)`` for each seed, run in a new interpreter, as hex strings."""
    import os
    import subprocess
    import sys

    code = (f"import sys, numpy as np; sys.path.insert(0, {os.path.dirname(__file__)!r}); "
            "from test_peers import _homography_pair; from depthguided_torch.evaluation import peers; "
            "pair = _homography_pair(n_in=60, n_out=140, seed=3); "  # low inlier ratio: runs differ by seed
            f"print(' '.join(np.packbits(peers.{fn}(pair, 3.0, s)).tobytes().hex() for s in {list(seeds)!r}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return out.stdout.split()


@pytest.mark.slow
@pytest.mark.parametrize("module, fn", [("poselib", "poselib_fundamental"), ("pydegensac", "degensac_fundamental")])
def test_seeded_peers_use_the_seed(module, fn):
    """The same seed gives the same inliers in a new process (as a rerun of an evaluation), and
    other seeds other inliers. In fresh interpreters: pydegensac draws from the C library's
    ``rand()`` after ``srand(seed)``, and once in a full test run (session 27's CI, 20 of 200
    matches) its seed-0 result differed from an earlier seed-0 call in the same process."""
    pytest.importorskip(module)
    runs = _masks_in_a_fresh_process(fn, range(6))
    assert _masks_in_a_fresh_process(fn, [0]) == runs[:1]
    assert any(r != runs[0] for r in runs[1:]), "the seed changes nothing"


@pytest.mark.parametrize("module, fn", NEW_F_PEERS + [("pysuperansac", "superansac_homography")])
def test_new_peers_without_their_package_are_unavailable(monkeypatch, module, fn):
    import sys

    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` raise ImportError
    with pytest.raises(peers.MethodUnavailable, match=r"depthguided_torch\[eval\]"):
        getattr(peers, fn)(_homography_pair(), 3.0, 0)


@pytest.mark.parametrize("module, fn", NEW_F_PEERS)
def test_new_peers_too_few_matches_and_bad_threshold(module, fn):
    pytest.importorskip(module)
    tiny = LabelledPair("tiny", np.zeros((5, 2), np.float32), np.ones((5, 2), np.float32), np.ones(5, bool))
    assert not getattr(peers, fn)(tiny, 3.0, 0).any()
    with pytest.raises(InvalidInputError, match="threshold"):
        getattr(peers, fn)(_homography_pair(), 0.0, 0)


def _posed_pair(n_in=150, n_out=150, seed=3):
    """Two calibrated views of points in a volume plus uniform false matches."""
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    c, s = np.cos(0.05), np.sin(0.05)
    R, t = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array([1.0, 0.1, 0.05])
    X = np.c_[rng.uniform(-3, 3, (n_in, 2)), rng.uniform(8, 14, n_in)]
    project = lambda P: (P @ K.T)[:, :2] / (P @ K.T)[:, 2:]
    p0 = np.r_[project(X) + rng.normal(0, 0.3, (n_in, 2)), rng.uniform([0, 0], [W, H], (n_out, 2))]
    p1 = np.r_[project(X @ R.T + t) + rng.normal(0, 0.3, (n_in, 2)), rng.uniform([0, 0], [W, H], (n_out, 2))]
    truth = np.r_[np.ones(n_in, bool), np.zeros(n_out, bool)]
    meta = {"K0": K, "K1": K, "R0": np.eye(3), "t0": np.zeros(3), "R1": R, "t1": t}
    return LabelledPair("posed", p0.astype(np.float32), p1.astype(np.float32), truth, meta=meta)


def test_opencv_essential_keeps_the_rigid_motion_and_needs_intrinsics():
    pair = _posed_pair()
    p, r = _pr(peers.opencv_essential(pair, 1.5, 0), pair.truth)
    assert p > 0.95 and r > 0.95
    with pytest.raises(peers.MethodUnavailable, match="intrinsics"):
        peers.opencv_essential(LabelledPair("x", pair.kpts0, pair.kpts1, pair.truth), 1.5, 0)
    assert not peers.opencv_essential(LabelledPair("few", pair.kpts0[:4], pair.kpts1[:4], pair.truth[:4], meta=pair.meta)).any()


def test_the_verification_runs_in_the_harness():
    """``verify`` / ``verify-2d``: sfm.verify_pairs on the pair, with its intrinsics (calibrated)."""
    from depthguided_torch.evaluation.harness import evaluate

    pair = _posed_pair(seed=4)
    res = evaluate([pair], ["verify", "verify-2d", "cv2-e-magsac@1.5"], seed=0)
    for name in ("verify", "verify-2d"):
        s = res["methods"][name]["summary"]
        assert s["precision"] > 0.95 and s["recall"] > 0.95, (name, s)
        assert res["methods"][name]["pose"]["per_pair"][0]["error"] < 2.0
