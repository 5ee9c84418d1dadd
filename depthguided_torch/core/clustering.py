"""Per-image DBSCAN clustering of pseudo-3D points, and packing clusters into one fit batch.

DBSCAN runs in scikit-learn on the CPU: this is the package's one documented device hop (the
points go to the host, the integer labels come back to the input's device). Everything else
stays on the input's device.

Label convention: DBSCAN's clusters of an image get ids ``0 .. k-1``; the points DBSCAN leaves
unassigned (noise) and the points without valid depth form one extra cluster with id ``k``
(they are verified like any other cluster, not dropped). Padding rows get ``-1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["dbscan_labels", "ClusterPack", "pack_clusters"]


def dbscan_labels(
    points: torch.Tensor,
    assignable: torch.Tensor,
    mask: torch.Tensor,
    *,
    eps: float,
    min_samples: int,
) -> torch.Tensor:
    """Cluster every group's points with DBSCAN.

    Args:
        points: ``(G, N, D)`` points (``D`` = 3 for ``(x, y, d)``, 2 for ``(x, y)``).
        assignable: ``(G, N)`` bool, rows DBSCAN may cluster (real and with valid depth); other
            real rows go straight to the extra cluster.
        mask: ``(G, N)`` bool, real rows.

    Returns:
        ``(G, N)`` long labels on ``points.device`` (see the module's label convention).
    """
    from sklearn.cluster import DBSCAN

    G, N = mask.shape
    pts = points.detach().to("cpu", torch.float64).numpy()
    use = (assignable & mask).cpu().numpy()
    real = mask.cpu().numpy()
    labels = np.full((G, N), -1, dtype=np.int64)
    for g in range(G):
        found = np.zeros(0, dtype=np.int64)
        rows = np.flatnonzero(use[g])
        if rows.size:
            found = DBSCAN(eps=eps, min_samples=min_samples).fit(pts[g, rows]).labels_
        k = int(found.max()) + 1 if found.size else 0
        labels[g, real[g]] = k  # unassigned cluster by default
        labels[g, rows[found >= 0]] = found[found >= 0]
    return torch.from_numpy(labels).to(points.device)


@dataclass
class ClusterPack:
    """Clusters of several groups packed as one ``(P, K)`` problem batch.

    Attributes:
        index: ``(P, K)`` long, row of each member in its group (0 on padding).
        mask: ``(P, K)`` bool, True = member.
        group: ``(P,)`` long, the group (e.g. ``pair * 2 + image``) of each cluster.
        label: ``(P,)`` long, the cluster's label within its group.
    """

    index: torch.Tensor
    mask: torch.Tensor
    group: torch.Tensor
    label: torch.Tensor

    @property
    def num_problems(self) -> int:
        return self.index.shape[0]


def pack_clusters(labels: torch.Tensor, min_size: int = 4) -> ClusterPack:
    """Pack every cluster with at least ``min_size`` members into one padded batch.

    Args:
        labels: ``(G, N)`` long, ``-1`` on padding.

    Returns:
        :class:`ClusterPack`; members keep their row order within a cluster. Clusters smaller
        than ``min_size`` are left out (they cannot be verified; their matches are rejected).
    """
    G, N = labels.shape
    device = labels.device
    real = labels >= 0
    group_of = torch.arange(G, device=device)[:, None].expand(G, N)
    row_of = torch.arange(N, device=device)[None, :].expand(G, N)
    g, r, lab = group_of[real], row_of[real], labels[real]
    if lab.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return ClusterPack(torch.zeros(0, 0, dtype=torch.long, device=device), torch.zeros(0, 0, dtype=torch.bool, device=device), empty, empty)
    key = g * (int(lab.max()) + 1) + lab
    key_sorted, order = torch.sort(key, stable=True)  # stable: members keep their row order
    uniq, counts = torch.unique_consecutive(key_sorted, return_counts=True)
    cluster = torch.repeat_interleave(torch.arange(uniq.numel(), device=device), counts)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(key_sorted.numel(), device=device) - starts[cluster]
    keep_cluster = counts >= min_size
    new_id = torch.cumsum(keep_cluster.long(), 0) - 1
    keep = keep_cluster[cluster]
    P = int(keep_cluster.sum())
    K = int(counts[keep_cluster].max()) if P else 0
    index = torch.zeros(P, K, dtype=torch.long, device=device)
    mask = torch.zeros(P, K, dtype=torch.bool, device=device)
    pid, sl = new_id[cluster[keep]], slot[keep]
    index[pid, sl] = r[order][keep]
    mask[pid, sl] = True
    first = starts[keep_cluster]
    return ClusterPack(index, mask, g[order][first], lab[order][first])
