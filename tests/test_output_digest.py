"""benchmarks/output_digest.py: its digest tells apart what a refactor must not change."""

import numpy as np
import torch
from benchmark_scripts import load_benchmark_script

od = load_benchmark_script("output_digest.py", "output_digest")


def digest(key, value):
    d = od.Digest()
    d.add(key, value)
    return d.hexdigest()


def test_digest_is_stable_and_sees_values_dtypes_and_keys():
    t = torch.arange(6.0).reshape(2, 3)
    assert digest("a", t) == digest("a", t.clone())
    assert digest("a", t) == digest("a", t.t().contiguous().t())  # layout is not content
    assert digest("a", t) != digest("a", t + 1e-7)  # one rounding step
    assert digest("a", t) != digest("a", t.double())
    assert digest("a", t) != digest("b", t)
    assert digest("a", t) != digest("a", t.numpy())  # a tensor is not an array of the same numbers
    assert digest("a", {"x": 1, "y": 2}) != digest("a", {"x": 2, "y": 1})
    assert digest("a", [np.zeros(2), "PLANAR"]) != digest("a", [np.zeros(2), "CALIBRATED"])
