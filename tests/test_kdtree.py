"""The k-d tree backends (core/kdtree.py): pykdtree and scipy give the filter the same answers.

The neighbour lists of both equal the brute-force definition in tests/test_throughput.py
(``test_grid_knn_equals_brute_force`` runs once per backend); here: the choice of backend,
the query order, and the filter's results with each."""

import numpy as np
import pytest
import torch
from test_throughput import stereo_pair

import depthguided_torch as dg
from depthguided_torch.core import kdtree
from depthguided_torch.core.check import InvalidInputError


def test_backend_choice(monkeypatch):
    monkeypatch.setattr(kdtree, "FORCED_BACKEND", None)
    try:
        import pykdtree  # noqa: F401
        expected = "pykdtree"
    except ImportError:
        expected = "scipy"
    assert kdtree.backend() == expected  # the fastest installed
    monkeypatch.setattr(kdtree, "FORCED_BACKEND", "scipy")
    assert kdtree.backend() == "scipy" and kdtree.KDTree(torch.rand(10, 2, dtype=torch.float64)).kind == "scipy"
    monkeypatch.setattr(kdtree, "FORCED_BACKEND", "annoy")
    with pytest.raises(InvalidInputError, match="FORCED_BACKEND"):
        kdtree.backend()


@pytest.mark.parametrize("D", [1, 2, 3, 4])
def test_morton_order_is_a_permutation_that_keeps_neighbours_together(D):
    g = torch.Generator().manual_seed(D)
    x = torch.rand(4000, D, generator=g, dtype=torch.float64)
    order = torch.from_numpy(kdtree._morton_order(x.numpy()))
    assert torch.equal(torch.sort(order).values, torch.arange(4000))
    y = x[:, :3]  # the order follows the first three coordinates
    step = (y[order[1:]] - y[order[:-1]]).norm(dim=-1).mean()
    shuffled = (y[1:] - y[:-1]).norm(dim=-1).mean()
    assert step < 0.25 * shuffled, (step, shuffled)  # consecutive rows are near each other
    # degenerate extents: all points equal along an axis, or one point
    flat = x.clone()
    flat[:, 0] = 3.0
    assert np.array_equal(np.sort(kdtree._morton_order(flat.numpy())), np.arange(4000))
    assert kdtree._morton_order(x[:1].numpy()).tolist() == [0]


def test_query_shapes_and_order(monkeypatch):
    pytest.importorskip("pykdtree")
    x = torch.rand(50, 3, dtype=torch.float64)
    out = {}
    for name in kdtree.BACKENDS:
        monkeypatch.setattr(kdtree, "FORCED_BACKEND", name)
        tree = kdtree.KDTree(x)
        dist, idx = tree.query(x[:7], 1)
        assert dist.shape == idx.shape == (7, 1) and dist.dtype == torch.float64 and idx.dtype == torch.long
        assert torch.equal(idx[:, 0], torch.arange(7)) and (dist == 0).all()
        out[name] = tree.query(x, 9)
        assert torch.equal(torch.sort(tree.order).values, torch.arange(50))
    assert torch.equal(out["scipy"][1], out["pykdtree"][1])
    torch.testing.assert_close(out["scipy"][0], out["pykdtree"][0], rtol=1e-15, atol=0)


@pytest.mark.parametrize("depth", [True, False])
def test_filter_results_do_not_depend_on_the_backend(depth, monkeypatch):
    pytest.importorskip("pykdtree")
    p = stereo_pair(1500, seed=4)
    k0, k1 = p["kpts0"].clone(), p["kpts1"].clone()
    k0[1000:1200], k1[1000:1200] = k0[:200], k1[200:400]  # matches sharing keypoints (COLMAP databases)
    kw = {"point_depth0": p["depth0"], "point_depth1": p["depth1"]} if depth else {}
    runs = {}
    for name in kdtree.BACKENDS:
        monkeypatch.setattr(kdtree, "FORCED_BACKEND", name)
        runs[name] = dg.depth_guided_filter(k0, k1, **kw, strategy="epipolar_local", method="magsac++", seed=0)
    a, b = runs["scipy"], runs["pykdtree"]
    assert a.inliers.any() and not a.inliers.all()
    assert torch.equal(a.inliers, b.inliers)
    assert torch.equal(a.weights, b.weights)
    assert np.array_equal(a.fundamental.numpy(), b.fundamental.numpy(), equal_nan=True)
