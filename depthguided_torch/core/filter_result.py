"""The filter's result: :class:`FilterResult`, the one output type of both strategies
(:mod:`.filter`, :mod:`.epipolar_local`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional

import torch

__all__ = ["FilterResult"]


@dataclass
class FilterResult:
    """Output of :class:`DepthGuidedFilter`; leading shape ``(B, N)`` (or ``(N,)`` for unbatched input).

    Attributes:
        inliers: bool, the kept matches.
        labels0, labels1: long, cluster id of every match in image 0's / image 1's clustering
            (the extra "unassigned" cluster has id ``num_clusters - 1`` when present), -1 on padding.
        weights: soft inlier scores in ``[0, 1]``, differentiable w.r.t. the keypoints. ``"paper"``:
            the product of the two images' cluster-model weights. ``"epipolar_local"``: the
            product of a gate score and a local score, each ``1 / (1 + r^8)`` of a ratio ``r`` of
            error to tolerance (0.5 at the tolerance): the gate's ``r`` is the smaller of the
            Sampson distance over the pair's gate (``f_threshold`` or wider, see ``noise_sigmas``) and the global homography's transfer error over
            ``threshold``, the local ``r`` the smaller over the two views of the error to the
            neighbours' prediction over its limit (image 0's alone where it agrees, outside the
            pair's sample of at most 256 candidates: image 1's is fitted only where image
            0's disagrees); 0 on padding and where no local check ran (matches outside the epipolar gate).
            ``weights > 0.5`` agrees with ``inliers`` except within a few per cent of a tolerance.
        inliers0, inliers1: bool, inlier of its cluster's model in image 0's / image 1's clustering.
        depth_used: whether depth guided the clustering.
        homographies: ``(P, 3, 3)`` per-cluster homographies (image 0 -> image 1).
        cluster_ids: ``(P, 3)`` long ``(pair, image, label)`` of each homography.
        cluster_success: ``(P,)`` bool.
        num_clusters: ``(B, 2)`` long, clusters per image including the unassigned one.
        timings: seconds spent in ``clustering`` (depth sampling, DBSCAN, packing) and ``fit``
            (the batched robust fit and scattering back).
        fundamental: ``"epipolar_local"`` only (None with ``"paper"``): ``(B, 3, 3)`` (``(3, 3)``
            unbatched) each pair's global fundamental matrix of its step 1 (``x1^T F x0 = 0`` in the
            keypoints' pixel coordinates; the seeded or the all-matches fit, whichever won), NaN
            where the fit failed (fewer than 8 matches) or the kept matches determine no model
            (within a line or on one point of an image: nothing is kept there, see
            :mod:`~depthguided_torch.core.degeneracy`). Not differentiable. The SfM verification
            (:mod:`depthguided_torch.sfm.verify`) reports it instead of fitting F again.
        homography: likewise each pair's global homography of step 1 (``x1 ~ H x0``), NaN where
            the fit failed or the pair is degenerate.

    With ``strategy="epipolar_local"`` and ``return_clusters=False`` (the default) the recipe's
    clustering does not run: ``labels0``/``labels1`` are -1 everywhere, ``homographies`` is
    ``(0, 3, 3)``, ``cluster_ids`` ``(0, 3)``, ``cluster_success`` ``(0,)``, ``num_clusters``
    zeros ``(B, 2)``, ``inliers0``/``inliers1`` equal ``inliers`` and ``timings["clustering"]`` is
    0. With ``return_clusters=True`` those fields (and ``inliers0``/``inliers1``) are the
    ``"paper"`` strategy's for the same input; ``inliers`` and ``weights`` are the same either way.
    """

    inliers: torch.Tensor
    labels0: torch.Tensor
    labels1: torch.Tensor
    weights: torch.Tensor
    inliers0: torch.Tensor
    inliers1: torch.Tensor
    depth_used: bool
    homographies: torch.Tensor
    cluster_ids: torch.Tensor
    cluster_success: torch.Tensor
    num_clusters: torch.Tensor
    timings: Dict[str, float] = field(default_factory=dict)
    fundamental: Optional[torch.Tensor] = None
    homography: Optional[torch.Tensor] = None
