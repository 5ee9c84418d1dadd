"""Shared generators of homography problems with known ground truth (used by several tests)."""

import torch

from depthguided_torch.core.geometry import project

SIZE = torch.tensor([800.0, 600.0], dtype=torch.float64)


def random_homographies(P, generator, strength=1.0):
    """Plausible image-to-image homographies ``(P, 3, 3)`` in float64."""
    H = torch.eye(3, dtype=torch.float64).repeat(P, 1, 1)
    H[:, :2, :2] += 0.1 * strength * torch.randn(P, 2, 2, dtype=torch.float64, generator=generator)
    H[:, :2, 2] += 20 * strength * torch.randn(P, 2, dtype=torch.float64, generator=generator)
    H[:, 2, :2] += 1e-4 * strength * torch.randn(P, 2, dtype=torch.float64, generator=generator)
    return H


def make_problems(P, K, outliers=0.4, noise=1.0, seed=0, true_threshold=3.0):
    """``src, dst (P, K, 2)`` float64 with a fraction of uniform outliers.

    Returns src, dst, truth (rows generated as inliers, or outliers that happen to land within
    ``true_threshold`` of the true model) and H.
    """
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(P, K, 2, dtype=torch.float64, generator=g) * SIZE
    H = random_homographies(P, g)
    clean = project(H, src)
    dst = clean + noise * torch.randn(P, K, 2, dtype=torch.float64, generator=g)
    is_out = torch.rand(P, K, generator=g) < outliers
    dst = torch.where(is_out[..., None], torch.rand(P, K, 2, dtype=torch.float64, generator=g) * SIZE, dst)
    truth = ~is_out | ((dst - clean).norm(dim=-1) < true_threshold)
    return src, dst, truth, H


def recall_precision(pred, truth):
    tp = (pred & truth).sum().item()
    return tp / max(truth.sum().item(), 1), tp / max(pred.sum().item(), 1)
