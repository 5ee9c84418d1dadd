import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scenes import two_plane_scene

from depthguided_torch.cli import main


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    s = two_plane_scene(seed=0, n_inliers=900)
    k0, k1 = s["kpts0"].numpy(), s["kpts1"].numpy()
    np.savez(d / "m.npz", kpts0=k0, kpts1=k1)
    np.savetxt(d / "m.txt", np.c_[k0, k1])
    np.save(d / "d0.npy", s["depth0"].numpy())
    np.save(d / "d1.npy", s["depth1"].numpy())
    np.save(d / "small.npy", s["depth0"].numpy()[:50, :50])
    (d / "bad.npz").write_bytes(b"not a zip file")
    np.savez(d / "wrongkeys.npz", a=k0)
    np.savetxt(d / "three.txt", np.c_[k0, k1][:, :3])
    return d, s


def test_filter_npz_with_depth(files, capsys):
    d, s = files
    out = d / "r.npz"
    rc = main(["filter", str(d / "m.npz"), "--out", str(out), "--depth0", str(d / "d0.npy"), "--depth1", str(d / "d1.npy"), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    with np.load(out) as z:
        inl = z["inliers"]
        assert inl.shape == (len(s["kpts0"]),) and z["labels0"].shape == inl.shape
        assert bool(z["depth_used"])
    truth = s["truth"].numpy()
    assert summary["kept"] == inl.sum() and (inl & truth).sum() / truth.sum() > 0.85
    assert not any(f.startswith(".r.npz") for f in os.listdir(d)), "no temporary file left behind"


def test_filter_text_global_and_no_depth_warning(files, capsys):
    d, _ = files
    assert main(["filter", str(d / "m.txt"), "--out", str(d / "g.npz"), "--global", "--method", "magsac++"]) == 0
    captured = capsys.readouterr()
    assert "global" in captured.out and "no depth given" in captured.err


def test_filter_epipolar_local_summary(files, capsys):
    d, s = files
    out = d / "el.npz"
    assert main(["filter", str(d / "m.npz"), "--out", str(out), "--depth0", str(d / "d0.npy"), "--depth1", str(d / "d1.npy"),
                 "--strategy", "epipolar_local", "--method", "magsac++"]) == 0
    line = capsys.readouterr().out
    assert "(magsac++, epipolar_local, depth-guided) ->" in line and "clusters" not in line
    with np.load(out) as z:
        truth = s["truth"].numpy()
        assert (z["inliers"] & truth).sum() / truth.sum() > 0.9 and (z["labels0"] == -1).all()


@pytest.mark.parametrize(
    "args, message",
    [
        (["missing.npz"], "does not exist"),
        (["bad.npz"], "cannot read matches file"),
        (["wrongkeys.npz"], "must hold arrays 'kpts0' and 'kpts1'"),
        (["three.txt"], "must have 4 columns"),
        (["m.npz", "--depth0", "d0.npy"], "both --depth0 and --depth1"),
        (["m.npz", "--depth0", "d0.npy", "--depth1", "nothere.npy"], "does not exist"),
        (["m.npz", "--depth0", "small.npy", "--depth1", "d1.npy"], "extends beyond depth0"),
        (["m.npz", "--threshold", "-1"], "threshold"),
        (["m.npz", "--strategy", "nope"], "strategy"),
    ],
)
def test_filter_errors_exit_2(files, capsys, args, message):
    d, _ = files
    argv = ["filter"] + [str(d / a) if a.endswith((".npz", ".txt", ".npy")) else a for a in args] + ["--out", str(d / "x.npz")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_console_script_runs_as_module(files):
    d, _ = files
    res = subprocess.run([sys.executable, "-m", "depthguided_torch.cli", "filter", str(d / "nothing.npz"), "--out", str(d / "y.npz")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "does not exist" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    pytest.importorskip("skimage")
    assert main(["demo", "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name in ("RANSAC", "depth-guided RANSAC", "2D-local RANSAC", "LMedS", "depth-guided MAGSAC++",
                 "**epipolar-local MAGSAC++ (recommended)**", "OpenCV F-MAGSAC++ 1.5 px (peer)", "OpenCV H-MAGSAC++ 3 px (peer)"):
        assert f"| {name} |" in out
    last = out.strip().splitlines()[-1]
    assert last.startswith("Recommendation: use strategy='epipolar_local'") and "best peer (OpenCV F-MAGSAC++ 1.5 px" in last
    assert (tmp_path / "motorcycle_tp_fn_fp_tn.png").stat().st_size > 10000


def _row(variant, name, f1):
    return {"method": name, "variant": variant, "f1": f1}


def test_demo_recommendation_follows_the_table():
    from depthguided_torch.evaluation.demo import recommendation

    paper = [_row("depth-guided", "depth-guided RANSAC", 0.88), _row("depth-guided", "depth-guided LMedS", 0.95)]
    wins = recommendation([_row("recommended", "el", 0.975), _row("peer-f", "OpenCV F (peer)", 0.971),
                           _row("peer-h", "OpenCV H (peer)", 0.6), *paper])
    assert wins.startswith("Recommendation: use strategy='epipolar_local'")
    assert "beats the best peer (OpenCV F, 0.971)" in wins and "(depth-guided LMedS, 0.950)" in wins
    ties = recommendation([_row("recommended", "el", 0.971), _row("peer-f", "OpenCV F (peer)", 0.971), *paper])
    assert "ties the best peer" in ties
    loses = recommendation([_row("recommended", "el", 0.90), _row("peer-f", "OpenCV F (peer)", 0.971), *paper])
    assert loses.startswith("Recommendation: on this pair the peer OpenCV F (F1 0.971) beats strategy='epipolar_local' (0.900)")
    alone = recommendation([_row("recommended", "el", 0.975), *paper])
    assert "install OpenCV" in alone and "beats the paper's recipe" in alone
