"""benchmarks/match_ratio_probe.py: its separation (AUC) is the pairwise probability it names."""

import numpy as np
from benchmark_scripts import load_benchmark_script

probe = load_benchmark_script("match_ratio_probe.py", "match_ratio_probe")


def test_separation_bounds_and_ties():
    assert probe.separation(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 1.0
    assert probe.separation(np.array([0.0, 1.0]), np.array([2.0, 3.0])) == 0.0
    assert probe.separation(np.array([1.0, 1.0]), np.array([1.0])) == 0.5


def test_separation_is_the_pairwise_probability():
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 6, 40).astype(float), rng.integers(0, 6, 30).astype(float)  # many ties
    pairwise = ((a[:, None] > b[None]) + 0.5 * (a[:, None] == b[None])).mean()
    assert abs(probe.separation(a, b) - pairwise) < 1e-12
