"""benchmarks/search_spread.py: the true model's support, the summary, and one small run end to end."""

import json

import numpy as np
from benchmark_scripts import load_benchmark_script

from depthguided_torch.evaluation.datasets import LabelledPair

spread = load_benchmark_script("search_spread.py", "search_spread")


def _pair(n_true=120, n_false=60, seed=0):
    """Two pinhole views of random points 8-14 m away, plus matches to random pixels."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    X = np.stack([rng.uniform(-4, 4, n_true), rng.uniform(-3, 3, n_true), rng.uniform(8, 14, n_true)], 1)
    a = 0.1
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([1.0, 0.1, 0.05])
    project = lambda P: (P @ K.T)[:, :2] / (P @ K.T)[:, 2:]
    k0 = np.concatenate([project(X), rng.uniform(0, [640, 480], (n_false, 2))])
    k1 = np.concatenate([project(X @ R.T + t), rng.uniform(0, [640, 480], (n_false, 2))])
    truth = np.arange(n_true + n_false) < n_true
    return LabelledPair("tiny", k0.astype(np.float32), k1.astype(np.float32), truth, meta={"K0": K, "K1": K, "R": R, "t": t})


def test_true_model_supports_the_true_matches():
    pair = _pair()
    n, true = spread.support(spread.true_fundamental(pair), pair, 1.0)
    assert true == 120  # every exact match lies on its epipolar line (float32 keypoints: well under 1 px)
    assert n - true < 30  # and only some of the random ones do


def test_summary_counts_runs_at_the_true_support():
    s = spread.summary("x", [(10, 9), (12, 12), (8, 1)], reference=10)
    assert (s["median_support"], s["min_support"], s["max_support"], s["runs_at_true_support"], s["runs"]) == (10, 8, 12, 2, 3)
    assert s["median_true"] == 9


def test_main_writes_a_row_per_scene_and_searcher(tmp_path, monkeypatch):
    pair = _pair(seed=1)
    monkeypatch.setattr(spread, "load_dataset", lambda spec: [pair])
    out = tmp_path / "spread.json"
    assert spread.main(["--scenes", "5", "--runs", "2", "--budgets", "200", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    (scene,) = data["scenes"]
    assert scene["scene"] == 5 and scene["true_model_true"] == 120
    names = [s["searcher"] for s in scene["searchers"]]
    assert names[0] == "fit_fundamentals 200"
    for s in scene["searchers"]:
        assert s["runs"] == 2 and len(s["supports"]) == 2
        assert s["median_true"] >= 100  # an easy pair (67 % inliers): every searcher finds the model
