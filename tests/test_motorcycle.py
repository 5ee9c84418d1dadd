"""The real Middlebury Motorcycle pair (scikit-image) with ground-truth depth."""

import numpy as np
import pytest
import torch

import depthguided_torch as dg
from depthguided_torch.evaluation.datasets import (
    disparity_labels,
    motorcycle_pair,
    warp_disparity_to_right,
)
from depthguided_torch.evaluation.metrics import pair_metrics

pytest.importorskip("skimage")


@pytest.fixture(scope="module")
def pair():
    return motorcycle_pair()


def test_putative_matches_are_mostly_correct(pair):
    assert len(pair.kpts0) > 500
    assert pair.truth.mean() > 0.8


@pytest.mark.parametrize("method", ["ransac", "magsac++"])
def test_depth_guided_beats_global_on_f1(pair, method):
    k0, k1 = torch.from_numpy(pair.kpts0), torch.from_numpy(pair.kpts1)
    glob = pair_metrics(dg.depth_guided_filter(k0, k1, local=False, method=method, seed=0).inliers, pair.truth)
    local = dg.depth_guided_filter(k0, k1, torch.from_numpy(pair.depth0), torch.from_numpy(pair.depth1), method=method, seed=0)
    dgm = pair_metrics(local.inliers, pair.truth)
    assert local.depth_used
    assert dgm.f1 >= glob.f1 + 0.15, (glob, dgm)
    assert dgm.precision >= glob.precision - 0.01, (glob, dgm)


def test_disparity_as_depth_value_also_helps():
    p = motorcycle_pair(depth="disparity")
    k0, k1 = torch.from_numpy(p.kpts0), torch.from_numpy(p.kpts1)
    glob = pair_metrics(dg.depth_guided_filter(k0, k1, local=False, seed=0).inliers, p.truth)
    dgm = pair_metrics(dg.depth_guided_filter(k0, k1, torch.from_numpy(p.depth0), torch.from_numpy(p.depth1), seed=0).inliers, p.truth)
    assert dgm.f1 >= glob.f1 + 0.15


def test_disparity_labels_and_warp():
    disp = np.full((4, 10), np.nan, np.float32)
    disp[:, 5:] = 2.0
    right = warp_disparity_to_right(disp)
    assert np.isfinite(right[:, 3:8]).all() and np.isnan(right[:, 8:]).all()
    k0 = np.array([[6.0, 1.0], [6.0, 1.0], [1.0, 1.0]], np.float32)
    k1 = np.array([[4.2, 1.5], [1.0, 1.0], [1.0, 1.0]], np.float32)
    truth, known = disparity_labels(k0, k1, disp)
    assert truth.tolist() == [True, False, False] and known.tolist() == [True, True, False]
