"""Shared minimal samples of the five-point problem with known ground truth (the solver's tests and
``benchmarks/bench_five_point.py``)."""

import torch


def rigid_samples(B: int, seed: int):
    """``B`` minimal samples of a random rigid motion (rotation up to 0.5 rad, unit translation,
    five points 4-8 units in front of camera 0), in camera coordinates, with the true E."""
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(B, 3, generator=g, dtype=torch.float64)
    w = axis / axis.norm(dim=1, keepdim=True) * torch.rand(B, 1, generator=g, dtype=torch.float64) * 0.5
    W = torch.zeros(B, 3, 3, dtype=torch.float64)
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    R = torch.matrix_exp(W - W.mT)
    t = torch.randn(B, 3, generator=g, dtype=torch.float64)
    t = t / t.norm(dim=1, keepdim=True)
    X = torch.cat([torch.randn(B, 5, 2, generator=g, dtype=torch.float64), 4 + 4 * torch.rand(B, 5, 1, generator=g, dtype=torch.float64)], -1)
    Y = X @ R.mT + t[:, None]
    T = torch.zeros(B, 3, 3, dtype=torch.float64)
    T[:, 0, 1], T[:, 0, 2], T[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    E = (T - T.mT) @ R
    return X[..., :2] / X[..., 2:], Y[..., :2] / Y[..., 2:], E / E.flatten(1).norm(dim=1)[:, None, None]


def matched_share(A, B, tol):
    """Share of the solutions of ``A`` with one of ``B`` (the same sample) within ``tol``, up to sign."""
    d = torch.minimum((A[:, :, None] - B[:, None]).flatten(3).norm(dim=-1), (A[:, :, None] + B[:, None]).flatten(3).norm(dim=-1))
    near = torch.nan_to_num(d, nan=float("inf")).amin(2) < tol
    real = torch.isfinite(A).flatten(2).all(-1)
    return (near & real).sum().item() / max(real.sum().item(), 1)
