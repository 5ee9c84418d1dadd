"""The batched five-point solver of verification's essential-matrix search (``sfm/five_point.py``),
against kornia's ``run_5point`` (companion-matrix eigenvalues), which it replaced."""

import numpy as np
import pytest
import torch
from five_point_cases import matched_share, rigid_samples
from kornia.geometry.epipolar.essential import run_5point

from depthguided_torch.sfm import five_point as FP
from depthguided_torch.sfm.five_point import five_point_essentials


def _distance_to(Es, E):
    """Distance ``(B, 10)`` of every slot of ``Es`` to ``E (B, 3, 3)`` up to sign (inf where empty)."""
    d = torch.minimum((Es - E[:, None]).flatten(2).norm(dim=-1), (Es + E[:, None]).flatten(2).norm(dim=-1))
    return torch.nan_to_num(d, nan=float("inf"))


def test_the_solver_finds_the_true_motion_as_often_as_kornias():
    y0, y1, E = rigid_samples(4000, seed=0)
    ours, theirs = _distance_to(five_point_essentials(y0, y1), E).amin(1), _distance_to(run_5point(y0, y1), E).amin(1)
    for tol in (1e-4, 1e-2):
        assert (ours < tol).float().mean() >= 0.995
        assert (ours < tol).float().mean() >= (theirs < tol).float().mean() - 0.001


@pytest.mark.parametrize("kind", ["rigid", "random"])
def test_the_solver_returns_kornias_solutions(kind):
    """The same number of real solutions, and (all but a few ill-conditioned ones) the same
    matrices, on exact rigid samples and on samples of random correspondences."""
    if kind == "rigid":
        y0, y1, _ = rigid_samples(3000, seed=1)
    else:
        g = torch.Generator().manual_seed(2)
        y0, y1 = (0.5 * torch.randn(3000, 5, 2, generator=g, dtype=torch.float64) for _ in range(2))
    ours, theirs = five_point_essentials(y0, y1), run_5point(y0, y1)
    n_ours, n_theirs = torch.isfinite(ours).flatten(2).all(-1).sum(), torch.isfinite(theirs).flatten(2).all(-1).sum()
    assert abs(int(n_ours) - int(n_theirs)) <= 0.001 * int(n_theirs)
    assert matched_share(theirs, ours, 1e-5) >= 0.995 and matched_share(ours, theirs, 1e-5) >= 0.995


def test_every_solution_is_an_essential_matrix_of_its_sample():
    g = torch.Generator().manual_seed(3)
    y0, y1 = (0.5 * torch.randn(2000, 5, 2, generator=g, dtype=torch.float64) for _ in range(2))
    Es = five_point_essentials(y0, y1)
    real = torch.isfinite(Es).flatten(2).all(-1)
    assert real.float().mean() > 0.3  # about four real solutions a sample
    h0, h1 = (torch.cat([y, torch.ones_like(y[..., :1])], -1) for y in (y0, y1))
    epipolar = torch.einsum("bni,bsij,bnj->bsn", h1, Es, h0).abs().amax(-1)
    EEt = Es @ Es.mT
    cubic = (2 * EEt @ Es - EEt.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] * Es).flatten(2).abs().amax(-1)
    norm = Es.flatten(2).norm(dim=-1)
    assert (epipolar[real] < 1e-9).all()
    assert (cubic[real] < 1e-3).float().mean() > 0.999 and (cubic[real] < 1e-7).float().mean() > 0.99
    assert torch.allclose(norm[real], torch.ones_like(norm[real]))


def test_clustered_roots_are_all_found(monkeypatch):
    """Ten real roots, three of them within 1e-3 and two beyond |z| = 1 within 0.1: more roots in
    a grid cell than sign changes, caught by the Sturm counts and solved on the companion matrix;
    a polynomial whose roots lie one to a cell takes the grid alone."""
    calls = []
    companion = FP._companion_roots
    monkeypatch.setattr(FP, "_companion_roots", lambda c: calls.append(len(c)) or companion(c))
    clustered = [-40.0, -39.9, -3.0, -0.5, 0.1, 0.1004, 0.1009, 0.7, 2.0, 7.5]
    spread = [-40.0, -6.0, -3.0, -0.5, 0.1, 0.4, 0.7, 1.5, 2.0, 7.5]
    for roots, fallback in ((clustered, [1]), (spread, [])):
        calls.clear()
        c = torch.from_numpy(np.poly(roots)[::-1].copy())[None]  # ascending powers
        row, slot, z = FP._real_roots(c)
        assert calls == fallback
        assert row.tolist() == [0] * 10 and sorted(slot.tolist()) == list(range(10))
        np.testing.assert_allclose(np.sort(z.numpy()), roots, rtol=1e-6, atol=1e-9)
        inside, outside, generic = FP._sturm_counts(c / c.abs().max())
        inner = sum(abs(r) <= 1 for r in roots)
        assert (int(inside), int(outside), bool(generic)) == (inner, 10 - inner, True)


def test_degenerate_and_empty_samples():
    y0, y1, _ = rigid_samples(3, seed=4)
    y0[1, 4], y1[1, 4] = y0[1, 3], y1[1, 3]  # a repeated correspondence: no unique solution
    Es = five_point_essentials(y0, y1)
    assert Es.shape == (3, 10, 3, 3)
    assert torch.isnan(Es[1]).all() and torch.isfinite(Es[0]).flatten(1).all(-1).any()
    assert five_point_essentials(y0[:0], y1[:0]).shape == (0, 10, 3, 3)
    assert five_point_essentials(y0.float(), y1.float()).dtype == torch.float32


def test_the_solver_benchmark_runs_and_writes_its_table(tmp_path):
    import json

    from benchmark_scripts import load_benchmark_script

    bench = load_benchmark_script("bench_five_point.py", "bench_five_point")
    out = tmp_path / "f.json"
    assert bench.main(["--sizes", "32", "--repeats", "2", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert [(r["samples"], r["kind"]) for r in rows] == [(32, "rigid"), (32, "random")]
    for r in rows:
        assert r["solutions_ours"] == r["solutions_kornia"] > 0 and r["kornia_matched_by_ours"] > 0.9 and r["ours_ms"] > 0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_the_solver_on_cuda_returns_the_cpus_solutions():
    y0, y1, E = rigid_samples(2000, seed=5)
    on_cpu = five_point_essentials(y0, y1)
    on_gpu = five_point_essentials(y0.cuda(), y1.cuda())
    assert on_gpu.device.type == "cuda"
    on_gpu = on_gpu.cpu()
    assert int(torch.isfinite(on_gpu).flatten(2).all(-1).sum()) == int(torch.isfinite(on_cpu).flatten(2).all(-1).sum())
    assert matched_share(on_cpu, on_gpu, 1e-6) >= 0.999
    assert (_distance_to(on_gpu, E).amin(1) < 1e-4).float().mean() >= 0.995
