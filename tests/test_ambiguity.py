"""evaluation.ambiguity: pairs where a rigid motion other than the true one explains as many matches."""

import numpy as np
import pytest

from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.evaluation.ambiguity import rigid_alternative
from depthguided_torch.evaluation.datasets import LabelledPair

K = np.array([[700.0, 0, 399.5], [0, 700.0, 299.5], [0, 0, 1]])


def _rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _views(X, R, t, rng, noise=0.3):
    project = lambda P: (P @ K.T)[:, :2] / (P @ K.T)[:, 2:]
    return project(X) + rng.normal(0, noise, (len(X), 2)), project(X @ R.T + t) + rng.normal(0, noise, (len(X), 2))


def _pair(n_true, n_shifted, n_random, seed=0):
    """True matches of one camera motion, a group of false matches that follow another rigid
    motion (a repeated structure's shift), and scattered false matches."""
    rng = np.random.default_rng(seed)
    R, t = _rot(0.05), np.array([1.0, 0.0, 0.1])
    volume = lambda n: np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(8, 14, n)]
    a0, a1 = _views(volume(n_true), R, t, rng)
    b0, b1 = _views(volume(n_shifted), _rot(-0.1), np.array([-0.6, 0.4, 0.0]), rng)
    c0 = rng.uniform([0, 0], [800, 600], (n_random, 2))
    c1 = rng.uniform([0, 0], [800, 600], (n_random, 2))
    truth = np.r_[np.ones(n_true, bool), np.zeros(n_shifted + n_random, bool)]
    meta = {"K0": K, "K1": K, "R0": np.eye(3), "t0": np.zeros(3), "R1": R, "t1": t}
    return LabelledPair("p", np.r_[a0, b0, c0], np.r_[a1, b1, c1], truth, meta=meta)


def test_a_stronger_false_rigid_motion_makes_the_pair_ambiguous():
    r = rigid_alternative(_pair(60, 90, 50))
    assert r["ambiguous"] and r["num_true"] == 60
    assert 60 <= r["true_support"] <= 66  # the true matches, and random ones that happen to lie on their lines
    assert r["alternative_support"] >= 88 and r["alternative_error"] > 5.0


def test_a_weaker_one_does_not():
    r = rigid_alternative(_pair(90, 40, 50, seed=1))
    assert not r["ambiguous"]
    assert r["true_support"] >= 90 and 38 <= r["alternative_support"] < r["true_support"]


def test_without_false_matches_to_spare_there_is_no_alternative():
    r = rigid_alternative(_pair(50, 0, 3))
    assert r["alternative_support"] == 0 and r["alternative_error"] is None and not r["ambiguous"]


def test_a_pair_without_poses_and_bad_options_are_errors():
    p = _pair(20, 0, 10)
    with pytest.raises(InvalidInputError, match="no intrinsics"):
        rigid_alternative(LabelledPair("q", p.kpts0, p.kpts1, p.truth))
    with pytest.raises(InvalidInputError, match="threshold"):
        rigid_alternative(p, threshold=0)
    with pytest.raises(InvalidInputError, match="runs"):
        rigid_alternative(p, runs=0)


def test_the_benchmark_script_writes_its_verdicts(tmp_path, monkeypatch, capsys):
    import json

    from benchmark_scripts import load_benchmark_script

    bench = load_benchmark_script("hard_ambiguity.py", "hard_ambiguity")
    made = {"a": _pair(60, 90, 50), "b": _pair(90, 40, 50, seed=1)}
    monkeypatch.setattr(bench, "load_dataset", lambda spec: [
        type(p)(name, p.kpts0, p.kpts1, p.truth, meta=p.meta) for name, p in made.items()])
    out = tmp_path / "a.json"
    assert bench.main(["toy:2", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["datasets"]["toy:2"]
    assert rows["a"]["ambiguous"] and not rows["b"]["ambiguous"]
    text = capsys.readouterr().out
    assert "| toy:2 | a | 60 |" in text and "toy:2: 1 of 2 pairs ambiguous" in text
