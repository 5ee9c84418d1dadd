"""Scenes whose matches do not share one local motion (points in a volume), and keypoint noise
the fixed gates were not tuned for: the local check must abstain where its neighbourhoods are
not coherent, and the epipolar gate must follow the pair's noise (issue 14)."""

import pytest
import torch
from scenes import volume_scene

import depthguided_torch as dg
from depthguided_torch.core.noise import noise_adaptive_gate
from depthguided_torch.evaluation.metrics import pair_metrics


def _run(s, **kw):
    res = dg.depth_guided_filter(s["kpts0"], s["kpts1"], strategy="epipolar_local", method="magsac++", seed=0, **kw)
    return pair_metrics(res.inliers, s["truth"]), res


@pytest.mark.parametrize("noise", [0.3, 1.2])
def test_volume_scene_without_depth_keeps_the_true_matches(noise):
    s = volume_scene(noise=noise)
    ours, _ = _run(s)
    fixed, _ = _run(s, coherence_ratio=1e9, noise_sigmas=0.0)  # the check before issue 14: never abstains, fixed gate
    assert ours.recall >= 0.99 and ours.precision >= 0.98  # measured: R 1.000 / 0.995, P 0.993 / 0.992
    assert fixed.recall <= 0.85  # measured: 0.807 / 0.744: the local check vetoed true matches
    assert fixed.precision >= ours.precision  # what abstaining costs: measured 0.999 vs 0.993 / 0.992


def test_gate_follows_the_noise_with_exact_depth():
    s = volume_scene(noise=1.2)
    depth = {"point_depth0": s["depth"], "point_depth1": s["depth1"]}
    adaptive, res = _run(s, **depth)
    fixed, _ = _run(s, noise_sigmas=0.0, **depth)
    assert res.depth_used
    assert adaptive.recall >= 0.99 and adaptive.precision >= 0.995  # measured: R 0.999, P 1.0
    assert fixed.recall <= adaptive.recall - 0.05  # measured: 0.773 (1.5 px gate, 4 px tolerance at 1.2 px noise)


def test_coherent_scenes_are_unchanged_by_the_coherence_rule():
    """On a two-plane scene the neighbourhoods predict well: the rule never abstains there."""
    from scenes import two_plane_scene

    s = two_plane_scene(seed=1)
    run = lambda **kw: dg.depth_guided_filter(s["kpts0"], s["kpts1"], strategy="epipolar_local", method="magsac++", seed=0, **kw).inliers
    assert torch.equal(run(), run(coherence_ratio=1e9))


def test_noise_estimate_recovers_sigma_and_respects_floor_and_cap():
    g = torch.Generator().manual_seed(0)
    rows = []
    for sigma in (0.3, 0.7, 1.2):
        inl = (sigma * torch.randn(1400, generator=g)).abs()
        out = torch.rand(600, generator=g) * 300  # outliers: far from the epipolar lines mostly
        rows.append(torch.cat([inl, out]))
    d2 = torch.stack(rows).double().square()
    valid = torch.ones_like(d2, dtype=torch.bool)
    gate, est = noise_adaptive_gate(d2, valid, 1.5, 3.0, 3.5)
    assert torch.allclose(est[:, 0], torch.tensor([0.3, 0.7, 1.2], dtype=torch.float64), rtol=0.05)  # measured: 0.301, 0.692, 1.202
    assert gate[0, 0] == 1.5  # the floor holds at low noise
    assert torch.allclose(gate[1:, 0], 3.5 * est[1:, 0])
    huge, _ = noise_adaptive_gate((5.0 * torch.randn(1, 2000, generator=g)).double().square(), torch.ones(1, 2000, dtype=torch.bool), 1.5, 3.0, 3.5)
    assert huge[0, 0] == pytest.approx(4.5)  # at most 1.5 x the threshold, as COLMAP's 4 px
    fixed, zero = noise_adaptive_gate(d2, valid, 1.5, 3.0, 0.0)
    assert torch.all(fixed == 1.5) and torch.all(zero == 0)
    empty, _ = noise_adaptive_gate(d2, torch.zeros_like(valid), 1.5, 3.0, 3.5)
    assert torch.all(empty >= 1.5) and torch.all(torch.isfinite(empty))


@pytest.mark.parametrize("key,value", [("noise_sigmas", -1.0), ("coherence_ratio", 0.0), ("coherence_ratio", "x"), ("radius_tolerance", -0.1)])
def test_new_options_are_checked(key, value):
    s = volume_scene(n_points=50)
    with pytest.raises(dg.InvalidInputError, match=key):
        dg.depth_guided_filter(s["kpts0"], s["kpts1"], strategy="epipolar_local", **{key: value})
