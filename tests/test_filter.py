import pytest
import torch
from scenes import two_plane_scene

import depthguided_torch as dg


def recall_precision(inliers, truth):
    tp = (inliers & truth).sum().item()
    return tp / max(truth.sum().item(), 1), tp / max(inliers.sum().item(), 1)


@pytest.fixture(scope="module")
def scene():
    return two_plane_scene(seed=0)


@pytest.mark.parametrize("method", ["ransac", "magsac++"])
def test_global_baseline_keeps_only_the_dominant_plane(scene, method):
    out = dg.depth_guided_filter(scene["kpts0"], scene["kpts1"], local=False, method=method, seed=0)
    recall, precision = recall_precision(out.inliers, scene["truth"])
    assert recall <= 0.75 and precision >= 0.98
    assert not out.depth_used
    kept_planes = scene["plane"][out.inliers]
    assert (kept_planes == 0).float().mean() > 0.98  # the background plane


@pytest.mark.parametrize("method", ["ransac", "lmeds", "magsac++"])
def test_depth_guided_filter_keeps_both_planes(scene, method):
    out = dg.depth_guided_filter(scene["kpts0"], scene["kpts1"], scene["depth0"], scene["depth1"], method=method, seed=0)
    recall, precision = recall_precision(out.inliers, scene["truth"])
    assert recall >= 0.9, recall
    assert precision >= 0.98, precision
    assert out.depth_used
    assert out.inliers.shape == scene["truth"].shape
    # both planes are kept
    for plane in (0, 1):
        on = scene["plane"] == plane
        assert out.inliers[on].float().mean() > 0.85


def test_constant_depth_behaves_like_2d_clustering(scene):
    const = torch.ones_like(scene["depth0"])
    a = dg.depth_guided_filter(scene["kpts0"], scene["kpts1"], const, const, seed=3)
    b = dg.depth_guided_filter(scene["kpts0"], scene["kpts1"], seed=3)
    assert a.depth_used and not b.depth_used
    assert torch.equal(a.labels0, b.labels0) and torch.equal(a.labels1, b.labels1)
    assert torch.equal(a.inliers, b.inliers)


def test_intersection_rule_and_label_ranges(scene):
    out = dg.depth_guided_filter(scene["kpts0"], scene["kpts1"], scene["depth0"], scene["depth1"], seed=0)
    assert torch.equal(out.inliers, out.inliers0 & out.inliers1)
    one_sided = out.inliers0 ^ out.inliers1
    assert one_sided.any(), "the scene should contain matches that only one clustering accepts"
    assert not out.inliers[one_sided].any()
    for labels, k in ((out.labels0, out.num_clusters[0]), (out.labels1, out.num_clusters[1])):
        assert labels.min() >= 0 and labels.max() == k - 1
    assert out.homographies.shape == (out.cluster_ids.shape[0], 3, 3)
    assert out.cluster_ids.shape[1] == 3


def test_noise_points_form_their_own_cluster_and_are_verified():
    g = torch.Generator().manual_seed(0)
    dense = torch.rand(400, 2, generator=g) * 100 + 100  # a dense blob DBSCAN clusters
    sparse = torch.rand(60, 2, generator=g) * torch.tensor([600.0, 400.0]) + torch.tensor([0.0, 250.0])
    sparse = sparse[(sparse[:, 1] > 260)]  # away from the blob: DBSCAN noise
    k0 = torch.cat([dense, sparse])
    k1 = k0 + torch.tensor([5.0, -3.0])  # one homography (a translation) explains all matches
    out = dg.depth_guided_filter(k0, k1, seed=0)
    noise_id = out.num_clusters[0] - 1
    sparse_rows = torch.arange(len(k0)) >= len(dense)
    assert (out.labels0[sparse_rows] == noise_id).all()
    assert (out.labels0[~sparse_rows] < noise_id).all()
    assert out.inliers[sparse_rows].all(), "noise points are verified as a cluster, not dropped"


def test_batched_pairs_equal_separate_calls():
    scenes = [two_plane_scene(seed=s, n_inliers=n) for s, n in ((1, 900), (2, 1200), (3, 700))]
    N = max(len(s["kpts0"]) for s in scenes)
    k0 = torch.zeros(3, N, 2)
    k1 = torch.zeros(3, N, 2)
    mask = torch.zeros(3, N, dtype=torch.bool)
    for b, s in enumerate(scenes):
        n = len(s["kpts0"])
        k0[b, :n], k1[b, :n], mask[b, :n] = s["kpts0"], s["kpts1"], True
    d0 = torch.stack([s["depth0"] for s in scenes])[:, None]
    d1 = torch.stack([s["depth1"] for s in scenes])[:, None]
    flt = dg.DepthGuidedFilter(method="magsac++", seed=5)
    batched = flt(k0, k1, d0, d1, mask=mask)
    assert not batched.inliers[~mask].any() and (batched.labels0[~mask] == -1).all()
    for b, s in enumerate(scenes):
        n = len(s["kpts0"])
        single = flt(s["kpts0"], s["kpts1"], s["depth0"], s["depth1"])
        assert torch.equal(single.inliers, batched.inliers[b, :n])
        assert torch.equal(single.labels1, batched.labels1[b, :n])


def test_invalid_depth_joins_the_unassigned_cluster(scene):
    d0 = scene["depth0"].clone()
    d0[:, :100] = float("nan")  # a hole on the left
    out = dg.depth_guided_filter(scene["kpts0"], scene["kpts1"], d0, scene["depth1"], seed=0)
    in_hole = scene["kpts0"][:, 0] < 99
    assert in_hole.any()
    assert (out.labels0[in_hole] == out.num_clusters[0] - 1).all()


def test_point_depth_and_unbatched_shapes(scene):
    z = torch.where(scene["plane"] == 1, 8.0, 20.0)
    out = dg.depth_guided_filter(scene["kpts0"], scene["kpts1"], point_depth0=z, point_depth1=z, seed=0)
    assert out.depth_used and out.inliers.shape == (len(z),) and out.num_clusters.shape == (2,)
    recall, precision = recall_precision(out.inliers, scene["truth"])
    assert recall > 0.85 and precision > 0.97


def test_weights_are_differentiable(scene):
    k0 = scene["kpts0"][:500].clone().double().requires_grad_(True)
    k1 = scene["kpts1"][:500].clone().double()
    out = dg.depth_guided_filter(k0, k1, seed=0)
    assert out.weights.shape == (500,)
    assert ((out.weights >= 0) & (out.weights <= 1)).all()
    out.weights.sum().backward()
    assert k0.grad is not None and torch.isfinite(k0.grad).all() and k0.grad.abs().sum() > 0


def test_empty_and_tiny_match_sets():
    out = dg.depth_guided_filter(torch.zeros(0, 2), torch.zeros(0, 2))
    assert out.inliers.shape == (0,) and out.inliers.dtype == torch.bool
    out = dg.depth_guided_filter(torch.zeros(2, 0, 2), torch.zeros(2, 0, 2), local=False)
    assert out.inliers.shape == (2, 0)
    three = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    out = dg.depth_guided_filter(three, three + 1)
    assert not out.inliers.any() and out.labels0.shape == (3,)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"method": "prosac"}, "method"),
        ({"strategy": "magic"}, "strategy"),
        ({"threshold": 0}, "threshold"),
        ({"threshold": -1.0}, "threshold"),
        ({"min_samples": 0}, "min_samples"),
        ({"depth_range": 0.0}, "depth_range"),
        ({"eps": -3.0}, "eps"),
        ({"epsilon": 3.0}, "unknown options"),
        ({"local": "yes"}, "local"),
    ],
)
def test_bad_options_raise_when_built(kwargs, match):
    with pytest.raises(dg.InvalidInputError, match=match):
        dg.DepthGuidedFilter(**kwargs)
    with pytest.raises(dg.InvalidInputError, match=match):
        dg.depth_guided_filter(torch.zeros(5, 2), torch.zeros(5, 2), **kwargs)


def test_bad_inputs_raise_typed_errors(scene):
    k0, k1, d0, d1 = scene["kpts0"], scene["kpts1"], scene["depth0"], scene["depth1"]
    flt = dg.DepthGuidedFilter()
    with pytest.raises(dg.InvalidInputError, match="same shape"):
        flt(k0, k1[:-1])
    with pytest.raises(dg.InvalidInputError, match=r"kpts0 must be a tensor of shape"):
        flt(k0[:, :1], k1[:, :1])
    bad = k0.clone()
    bad[3, 0] = float("nan")
    with pytest.raises(dg.InvalidInputError, match="finite"):
        flt(bad, k1)
    with pytest.raises(dg.InvalidInputError, match="depth0 must have shape"):
        flt(k0, k1, d0[None, None, None], d1)
    with pytest.raises(dg.InvalidInputError, match="one map per pair"):
        flt(k0, k1, torch.stack([d0, d0]), d1)
    with pytest.raises(dg.InvalidInputError, match="both images"):
        flt(k0, k1, d0, None)
    with pytest.raises(dg.InvalidInputError, match="extends beyond depth0"):
        flt(k0, k1, d0[:100, :100], d1)
    with pytest.raises(dg.InvalidInputError, match="mask must be a bool tensor"):
        flt(k0[None], k1[None], mask=torch.ones(1, 3, dtype=torch.bool))
    with pytest.raises(dg.InvalidInputError, match="not both"):
        flt(k0, k1, d0, d1, point_depth0=torch.ones(len(k0)), point_depth1=torch.ones(len(k0)))
    with pytest.raises(dg.InvalidInputError, match="point_depth0 must have shape"):
        flt(k0, k1, point_depth0=torch.ones(3), point_depth1=torch.ones(len(k0)))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_filter_stays_on_device(scene):
    out = dg.depth_guided_filter(*(scene[k].cuda() for k in ("kpts0", "kpts1", "depth0", "depth1")), seed=0)
    assert out.inliers.device.type == "cuda" and out.weights.device.type == "cuda"
    recall, precision = recall_precision(out.inliers.cpu(), scene["truth"])
    assert recall >= 0.9 and precision >= 0.98
