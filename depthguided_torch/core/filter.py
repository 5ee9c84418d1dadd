"""The depth-guided local outlier rejection filter (Lee, Youn, Choi, Drones 2025).

Recipe (``strategy="paper"``), for every pair of a batch:

1. each image's depth is min-max normalised to ``[0, depth_range]`` over its valid values
   (finite and > 0 for maps, finite for per-point values);
2. pseudo-3D points ``(x, y, d)`` of the matches are clustered per image with DBSCAN
   (``eps``, ``min_samples``); DBSCAN's noise, and matches without valid depth, form one extra
   cluster per image;
3. a robust homography is fitted inside every cluster of every image of every pair, all in one
   call of :func:`~depthguided_torch.core.robust.fit_homographies`; clusters with fewer than 4
   matches cannot be verified and their matches are rejected;
4. a match is kept iff it is an inlier of its image-0 cluster's model AND of its image-1
   cluster's model.

``local=False`` is the paper's conventional baseline (the same estimator once on all matches);
``local=True`` without depth clusters on ``(x, y)`` alone and reports ``depth_used=False``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Dict, Optional, Tuple

import torch
from torch import nn

from .check import InvalidInputError, check_choice, check_positive, describe
from .clustering import ClusterPack, dbscan_labels, pack_clusters
from .epipolar_local import run_epipolar_local
from .filter_result import FilterResult
from .lifting import (
    as_depth_batch,
    depth_range_of_maps,
    lift_points,
    normalize_depth,
    sample_depth,
)
from .robust import METHODS, fit_homographies

__all__ = ["STRATEGIES", "FilterResult", "DepthGuidedFilter", "depth_guided_filter", "default_conf"]

#: Available strategies of :class:`DepthGuidedFilter`:
#:
#: - ``"paper"``: the published recipe (per-image clusters, per-cluster models, intersection).
#: - ``"epipolar_local"``: a global epipolar gate (batched robust fundamental matrix and
#:   homography, seeded by neighbourhood consensus) whose candidates must also agree with the
#:   local plane-plus-parallax motion of their depth-guided pseudo-3D neighbours (see
#:   :func:`~.epipolar_local.run_epipolar_local`).
STRATEGIES: Tuple[str, ...] = ("paper", "epipolar_local")

#: Defaults of :class:`DepthGuidedFilter` (the paper's settings).
default_conf = {
    "method": "ransac",  # robust estimator inside each cluster: "ransac", "lmeds" or "magsac++"
    "threshold": 3.0,  # inlier threshold in pixels (MAGSAC++: maximum sigma), as OpenCV's
    "depth_range": 100.0,  # depth is normalised to [0, depth_range] (the paper: 0-100)
    "eps": None,  # DBSCAN radius on (x, y, d); None = 0.3 * depth_range (30 at the default)
    "min_samples": 10,  # DBSCAN core-point neighbourhood size
    "local": True,  # False: the conventional baseline, one model on all matches
    "strategy": "paper",  # one of STRATEGIES
    "seed": None,  # int for reproducible masks
    "confidence": 0.999,  # RANSAC confidence of the per-cluster fits
    "max_iters": 2000,  # hypotheses per cluster at most
    "min_cluster_size": 4,  # clusters smaller than this are rejected (a homography needs 4)
    "chunk_budget": 2**23,  # memory bound of the per-cluster fits (fit_homographies' chunk_budget)
    # --- "epipolar_local" only
    "f_threshold": None,  # Sampson-distance gate in px; None = threshold / 2 with depth, 2/3 threshold without
    "neighbors": 12,  # neighbours in pseudo-3D that vote on a match's local motion
    "local_tolerance": None,  # px a match may deviate from its neighbours' local motion; None = 4/3 threshold with depth, 8/3 without
    "depth_weight": 5.0,  # stretch of the normalised depth axis in the neighbour search (pixels per depth unit)
    "planar_ratio": None,  # a pair whose global homography explains this share of the epipolar candidates is planar; None = 0.95 without depth, off (1.0) with depth
    "parallax_gain": 1.2,  # with depth: the depth term must cut a pair's median local prediction error by this factor, else depth is blunt there
    "extrapolation_ratio": 0.5,  # where depth is blunt, a rejected match also deviates by more than this share of its neighbourhood radius
    "consensus_k": 20,  # neighbours per image whose overlap makes a match a seed of the global fits
    "seed_shared": 2,  # shared neighbours that make a seed
    "seed_cover": 0.9,  # the seeded global fits run only for pairs whose all-matches fundamental matrix explains less than this share of the seeds within the pair's noise-adaptive gate (see noise_sigmas; the seeded search samples and scores the seeds only: it would find that model again); above 1: every pair
    "noise_sigmas": None,  # the epipolar gate widens to this many times the pair's keypoint noise, estimated from its Sampson distances; None = 4 with depth, 3 without (the gate alone decides more there); 0: fixed f_threshold
    "search_noise_bound": False,  # the fundamental matrix's search stops by its first model's inliers within the pair's noise-adaptive gate (noise_sigmas) instead of within f_threshold, which noisy keypoints undercount (core.epipolar.fit_fundamentals' bound_sigmas; models are still scored at f_threshold), and the global homography's plane_share counts F's inliers within that gate too: fewer hypotheses where keypoints are noisy (verify at 1.2 px 0.79x the time, with depth 0.90x more for the homography) at a small cost in recall at 1.5 px of noise and more (about 1 point at 2-3 px); verify turns it on
    "radius_tolerance": 0.05,  # the local tolerance is at least this share of the neighbourhood's radius: a first-order local model errs more the farther its neighbours (sparse matches)
    "plane_iters": None,  # hypotheses at most of the global homography; None = max_iters. 1000 halves its search where no plane dominates (it runs all max_iters there): the 6 goal datasets keep their masks, the hard scenes move within their seed noise (F1 -0.003 / +0.002 on seeds 1000- / 3000-, 3 seeds)
    "plane_share": 0.5,  # the global homography's search stops once a plane explaining this share of the fundamental matrix's inliers would have been found (with confidence); a plane explaining less makes no pair planar (planar_ratio, COLMAP's 0.8 for PLANAR); 0 = search up to plane_iters
    "depth_choice_margin": 0.05,  # with depth: where the all-matches and the seeded fundamental matrix differ by more than this in the share of inliers whose parallax follows depth (core.parallax), the larger share wins; else (and without depth) the one with 10 % more inliers; None = support only
    "parallax_samples": 256,  # with depth: two-point samples completing each global fundamental matrix from its pair's global homography and two matches off the plane (DEGENSAC's plane and parallax); the completion replaces the searched model where its inliers' parallax follows their depth clearly better (core.parallax); 0 = off
    "coherence_ratio": 1.0,  # the local check abstains in a pair whose median candidate misses its neighbours' prediction by more than this times local_tolerance
    "depth_refits": 1,  # with depth: refits of the chosen fundamental matrix on its inliers that follow its law of parallax in depth (core.parallax.depth_consistent_refit: repetition's false matches along its epipolar lines do not), where fewer than 80 % of its inliers follow it; the refit replaces it where its depth consistency is at least 0.5 and no lower; 0 = off
    "plane_support": 0.0,  # the global homography's inliers join the epipolar gate's candidates only where it explains at least this share of the fundamental matrix's inliers (0: always; sfm.verify sets 0.1: a minimal sample's homography in a scene without a dominant plane admits its own four matches)
    "local_without_depth": True,  # the local check runs on pairs without depth too; False: there the epipolar gate decides alone (a neighbour-motion veto cannot tell parallax from error without depth; sfm.verify sets it, see VERIFY_FILTER_DEFAULTS)
    "return_clusters": False,  # also run the paper recipe's clustering to fill labels0/1, homographies, cluster_ids, ... (unused by the kept matches)
    "parallax_depth": "auto",  # with depth: the form of depth in the local model's parallax term, exact in inverse depth: "given" (the values as passed: right for inverse depth or disparity), "inverse" (their reciprocal: right for depth), "auto" (per pair, the form whose local fits predict the pair's sample better; the reciprocal only where every valid value is positive)
}

#: choices of ``parallax_depth``
PARALLAX_DEPTH_FORMS: Tuple[str, ...] = ("auto", "given", "inverse")


def _check_conf(conf: dict) -> dict:
    unknown = set(conf) - set(default_conf)
    if unknown:
        raise InvalidInputError(f"unknown options {sorted(unknown)}; valid options are {sorted(default_conf)}")
    conf = {**default_conf, **conf}
    check_choice("method", conf["method"], METHODS)
    check_choice("strategy", conf["strategy"], STRATEGIES)
    check_choice("parallax_depth", conf["parallax_depth"], PARALLAX_DEPTH_FORMS)
    check_positive("threshold", conf["threshold"])
    check_positive("depth_range", conf["depth_range"])
    if conf["depth_range"] > 1e30:
        raise InvalidInputError(f"depth_range must be at most 1e30, got {conf['depth_range']!r}")
    if conf["eps"] is not None:
        check_positive("eps", conf["eps"])
    check_positive("min_samples", conf["min_samples"], integer=True)
    check_positive("max_iters", conf["max_iters"], integer=True)
    for key in ("plane_share", "plane_support"):
        if isinstance(conf[key], bool) or not isinstance(conf[key], (int, float)) or not 0.0 <= conf[key] <= 1.0:
            raise InvalidInputError(f"{key} must be a number in [0, 1], got {conf[key]!r}")
    if conf["plane_iters"] is not None:
        check_positive("plane_iters", conf["plane_iters"], integer=True)
    check_positive("min_cluster_size", conf["min_cluster_size"], integer=True)
    check_positive("chunk_budget", conf["chunk_budget"], integer=True)
    for key in ("f_threshold", "local_tolerance"):
        if conf[key] is not None:
            check_positive(key, conf[key])
    check_positive("neighbors", conf["neighbors"], integer=True)
    check_positive("consensus_k", conf["consensus_k"], integer=True)
    check_positive("seed_shared", conf["seed_shared"], integer=True, allow_zero=True)
    check_positive("seed_cover", conf["seed_cover"], allow_zero=True)
    check_positive("depth_weight", conf["depth_weight"], allow_zero=True)
    check_positive("parallax_gain", conf["parallax_gain"])
    check_positive("extrapolation_ratio", conf["extrapolation_ratio"], allow_zero=True)
    check_positive("coherence_ratio", conf["coherence_ratio"])
    check_positive("parallax_samples", conf["parallax_samples"], integer=True, allow_zero=True)
    check_positive("depth_refits", conf["depth_refits"], integer=True, allow_zero=True)
    check_positive("radius_tolerance", conf["radius_tolerance"], allow_zero=True)
    if conf["noise_sigmas"] is not None:
        check_positive("noise_sigmas", conf["noise_sigmas"], allow_zero=True)
    margin = conf["depth_choice_margin"]
    if margin is not None and (isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0.0 <= margin <= 1.0):
        raise InvalidInputError(f"depth_choice_margin must be None or a number in [0, 1], got {margin!r}")
    pr = conf["planar_ratio"]
    if pr is not None and (isinstance(pr, bool) or not isinstance(pr, (int, float)) or not 0 < pr <= 1):
        raise InvalidInputError(f"planar_ratio must be None or a number in (0, 1], got {pr!r}")
    for key in ("search_noise_bound", "local_without_depth"):
        if not isinstance(conf[key], bool):
            raise InvalidInputError(f"{key} must be a bool, got {describe(conf[key])}")
    if not isinstance(conf["return_clusters"], bool):
        raise InvalidInputError(f"return_clusters must be a bool, got {describe(conf['return_clusters'])}")
    if not isinstance(conf["local"], bool):
        raise InvalidInputError(f"local must be a bool, got {describe(conf['local'])}")
    c = conf["confidence"]
    if isinstance(c, bool) or not isinstance(c, (int, float)) or not 0 < c < 1:
        raise InvalidInputError(f"confidence must be a number in (0, 1), got {c!r}")
    seed = conf["seed"]
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, torch.Generator))):
        raise InvalidInputError(f"seed must be None, an int or a torch.Generator, got {describe(seed)}")
    return conf


def _check_kpts(kpts0, kpts1, mask):
    for name, k in (("kpts0", kpts0), ("kpts1", kpts1)):
        if not isinstance(k, torch.Tensor) or k.ndim not in (2, 3) or k.shape[-1] != 2:
            raise InvalidInputError(f"{name} must be a tensor of shape (B, N, 2) or (N, 2), got {describe(k)}")
        if not k.is_floating_point():
            raise InvalidInputError(f"{name} must be a floating-point tensor, got {describe(k)}")
    if kpts0.shape != kpts1.shape:
        raise InvalidInputError(f"kpts0 and kpts1 must have the same shape, got {tuple(kpts0.shape)} and {tuple(kpts1.shape)}")
    if kpts0.device != kpts1.device:
        raise InvalidInputError(f"kpts1 must be on {kpts0.device}, got {describe(kpts1)}")
    unbatched = kpts0.ndim == 2
    if unbatched:
        kpts0, kpts1 = kpts0[None], kpts1[None]
        mask = mask[None] if isinstance(mask, torch.Tensor) and mask.ndim == 1 else mask
    B, N, _ = kpts0.shape
    if mask is None:
        mask = torch.ones(B, N, dtype=torch.bool, device=kpts0.device)
    elif not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != (B, N):
        raise InvalidInputError(f"mask must be a bool tensor of shape {(B, N)}, got {describe(mask)}")
    elif mask.device != kpts0.device:
        raise InvalidInputError(f"mask must be on {kpts0.device}, got {describe(mask)}")
    finite = torch.isfinite(kpts0).all(-1) & torch.isfinite(kpts1).all(-1)
    if bool((mask & ~finite).any()):
        raise InvalidInputError("kpts0 and kpts1 must be finite on real rows; found NaN or inf")
    return kpts0, kpts1, mask, unbatched


def _point_depth(name, map_name, kpts, mask, depth, point_depth, depth_range):
    """Normalised depth ``(B, N)``, validity and the sampled values of one image's matches
    (None if no depth)."""
    B, N, _ = kpts.shape
    if depth is not None and point_depth is not None:
        raise InvalidInputError(f"give either {map_name} or {name}, not both")
    if depth is not None:
        maps = as_depth_batch(map_name, depth, B)
        if maps.device != kpts.device:
            raise InvalidInputError(f"{map_name} must be on {kpts.device}, got {describe(depth)}")
        H, W = maps.shape[-2:]
        real = kpts[mask]
        if real.numel():
            over_x = bool((real[:, 0] < -0.5 - 1e-3).any() | (real[:, 0] > W - 0.5 + 1e-3).any())
            over_y = bool((real[:, 1] < -0.5 - 1e-3).any() | (real[:, 1] > H - 0.5 + 1e-3).any())
            if over_x or over_y:
                kname = "kpts0" if map_name == "depth0" else "kpts1"
                raise InvalidInputError(
                    f"{kname} extends beyond {map_name} ({W}x{H}): x in [{real[:, 0].min():.1f}, {real[:, 0].max():.1f}], "
                    f"y in [{real[:, 1].min():.1f}, {real[:, 1].max():.1f}]; the map must cover the image"
                )
        values, valid = sample_depth(maps, kpts)
        lo, hi = depth_range_of_maps(maps)
        valid = valid & mask
        return normalize_depth(values, valid, depth_range, lo, hi), valid, values
    if point_depth is not None:
        if not isinstance(point_depth, torch.Tensor):
            raise InvalidInputError(f"{name} must be a tensor of shape (B, N) or (N,), got {describe(point_depth)}")
        if point_depth.is_complex():
            raise InvalidInputError(f"{name} must be real-valued, got {describe(point_depth)}")
        pd = point_depth[None] if point_depth.ndim == 1 else point_depth
        if tuple(pd.shape) != (B, N):
            raise InvalidInputError(f"{name} must have shape {(B, N)} or {(N,)}, got {describe(point_depth)}")
        if pd.device != kpts.device:
            raise InvalidInputError(f"{name} must be on {kpts.device}, got {describe(point_depth)}")
        pd = pd.to(kpts.dtype if kpts.dtype == torch.float64 else torch.float32)
        valid = torch.isfinite(pd) & mask
        values = torch.where(valid, pd, torch.zeros_like(pd))
        return normalize_depth(values, valid, depth_range), valid, values
    return None, None, None


def _reciprocal_depth(values, valid, depth_range):
    """The reciprocal of one image's sampled depth ``values (B, N)``, normalised to ``[0,
    depth_range]`` over each pair's valid matches (0 elsewhere), and ``(B,)`` whether a pair
    has it: every valid value positive (a reciprocal of signed values means nothing)."""
    positive = valid & (values > 0)
    usable = ~(valid & ~positive).any(-1)
    inverse = torch.where(positive, 1.0 / torch.where(positive, values, torch.ones_like(values)), torch.zeros_like(values))
    return normalize_depth(inverse, positive, depth_range), usable


def _scatter(pack: ClusterPack, values: torch.Tensor, groups: int, n: int, fill) -> torch.Tensor:
    """Scatter per-member values ``(P, K)`` back to ``(groups, n)`` rows (differentiable)."""
    out = torch.full((groups * n,), fill, dtype=values.dtype, device=values.device)
    flat = (pack.group[:, None] * n + pack.index)[pack.mask]
    return out.index_put((flat,), values[pack.mask]).reshape(groups, n)


def depth_guided_filter(
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    depth0: Optional[torch.Tensor] = None,
    depth1: Optional[torch.Tensor] = None,
    mask: Optional[torch.Tensor] = None,
    point_depth0: Optional[torch.Tensor] = None,
    point_depth1: Optional[torch.Tensor] = None,
    **conf,
) -> FilterResult:
    """Keep the matches that are inliers of their local models in both images (see module doc).

    Args:
        kpts0, kpts1: ``(B, N, 2)`` or ``(N, 2)`` matched pixel coordinates; row ``i`` of each is
            one match.
        depth0, depth1: dense depth maps ``(B, 1, H, W)``, ``(B, H, W)`` or ``(H, W)``, sampled
            bilinearly at the keypoints (pixel centres at integer coordinates). Depth, inverse
            depth or disparity all work: the recipe's clustering reads only the ordering and
            spread within an image, and ``"epipolar_local"``'s local parallax term, exact in
            inverse depth, takes per pair the form that fits (``parallax_depth="auto"``).
        mask: ``(B, N)`` bool for padded batches (True = real match).
        point_depth0, point_depth1: per-match depth ``(B, N)`` or ``(N,)`` instead of maps.
        **conf: options of :data:`default_conf` (unknown options are errors).

    Returns:
        :class:`FilterResult`.
    """
    conf = _check_conf(conf)
    return _run(conf, kpts0, kpts1, depth0, depth1, mask, point_depth0, point_depth1)


def _run(conf, kpts0, kpts1, depth0, depth1, mask, point_depth0, point_depth1) -> FilterResult:
    """:func:`_filter`, in ``torch.inference_mode`` where no input needs a gradient (less per-op
    overhead, the same arithmetic; up to 9 % of a pair's time on the CPU), with normal tensors
    returned."""
    inputs = (kpts0, kpts1, depth0, depth1, point_depth0, point_depth1)
    if torch.is_inference_mode_enabled() or (torch.is_grad_enabled() and any(
            isinstance(t, torch.Tensor) and t.requires_grad for t in inputs)):
        return _filter(conf, kpts0, kpts1, depth0, depth1, mask, point_depth0, point_depth1)
    with torch.inference_mode():
        result = _filter(conf, kpts0, kpts1, depth0, depth1, mask, point_depth0, point_depth1)
    tensors = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    return dataclasses.replace(result, **{k: v.clone() for k, v in tensors.items() if isinstance(v, torch.Tensor)})


def _filter(conf, kpts0, kpts1, depth0, depth1, mask, point_depth0, point_depth1) -> FilterResult:
    t_start = time.perf_counter()
    kpts0, kpts1, mask, unbatched = _check_kpts(kpts0, kpts1, mask)
    B, N, _ = kpts0.shape
    device = kpts0.device
    d0, v0, raw0 = _point_depth("point_depth0", "depth0", kpts0, mask, depth0, point_depth0, conf["depth_range"])
    d1, v1, raw1 = _point_depth("point_depth1", "depth1", kpts1, mask, depth1, point_depth1, conf["depth_range"])
    if (d0 is None) != (d1 is None):
        raise InvalidInputError("give depth for both images (depth0 and depth1, or point_depth0 and point_depth1) or for neither")
    depth_used = d0 is not None and conf["local"]
    if conf["strategy"] == "epipolar_local" and conf["local"]:
        paper = None
        if conf["return_clusters"]:
            paper = _run({**conf, "strategy": "paper"}, kpts0, kpts1, depth0, depth1, mask, point_depth0, point_depth1)
        reciprocal = None
        if d0 is not None and conf["parallax_depth"] != "given":  # the local model's parallax term in inverse depth
            (r0, ok0), (r1, ok1) = _reciprocal_depth(raw0, v0, conf["depth_range"]), _reciprocal_depth(raw1, v1, conf["depth_range"])
            reciprocal = (r0, r1, ok0 & ok1)
        result = run_epipolar_local(conf, kpts0, kpts1, mask, d0, d1, v0, v1, paper, reciprocal)
        return _unbatch(result) if unbatched else result
    fit_kw = dict(
        method=conf["method"], threshold=conf["threshold"], confidence=conf["confidence"], max_iters=conf["max_iters"], seed=conf["seed"],
        chunk_budget=conf["chunk_budget"],
    )

    if not conf["local"]:
        labels = torch.where(mask, torch.zeros_like(mask, dtype=torch.long), torch.full_like(mask, -1, dtype=torch.long))
        pack = pack_clusters(labels, min_size=conf["min_cluster_size"])
        t_cluster = time.perf_counter()
        src, dst = _gather_pairs(kpts0, kpts1, pack, pair_of_group=pack.group)
        fit = fit_homographies(src, dst, pack.mask, **fit_kw)
        inl = _scatter(pack, fit.inliers, B, N, False)
        w = _scatter(pack, fit.weights, B, N, 0.0)
        ids = torch.stack([pack.group, torch.zeros_like(pack.group), pack.label], -1)
        result = FilterResult(inl & mask, labels, labels.clone(), w, inl & mask, inl & mask, False, fit.H, ids, fit.success,
                              torch.stack([_count(labels), _count(labels)], -1), _timings(device, t_start, t_cluster))
        return _unbatch(result) if unbatched else result

    eps = conf["eps"] if conf["eps"] is not None else 0.3 * conf["depth_range"]
    pts0, pts1 = lift_points(kpts0, d0), lift_points(kpts1, d1)
    points = torch.stack([pts0, pts1], 1).reshape(B * 2, N, pts0.shape[-1])
    assignable = torch.stack([v0, v1], 1).reshape(B * 2, N) if depth_used else mask.repeat_interleave(2, 0)
    group_mask = mask.repeat_interleave(2, 0)
    labels = dbscan_labels(points, assignable, group_mask, eps=eps, min_samples=conf["min_samples"])
    pack = pack_clusters(labels, min_size=conf["min_cluster_size"])
    t_cluster = time.perf_counter()
    src, dst = _gather_pairs(kpts0, kpts1, pack, pair_of_group=pack.group // 2)
    fit = fit_homographies(src, dst, pack.mask, **fit_kw)
    inl = _scatter(pack, fit.inliers, B * 2, N, False).reshape(B, 2, N)
    w = _scatter(pack, fit.weights, B * 2, N, 0.0).reshape(B, 2, N)
    labels = labels.reshape(B, 2, N)
    ids = torch.stack([pack.group // 2, pack.group % 2, pack.label], -1)
    result = FilterResult(
        inliers=inl[:, 0] & inl[:, 1] & mask,
        labels0=labels[:, 0],
        labels1=labels[:, 1],
        weights=w[:, 0] * w[:, 1],
        inliers0=inl[:, 0] & mask,
        inliers1=inl[:, 1] & mask,
        depth_used=depth_used,
        homographies=fit.H,
        cluster_ids=ids,
        cluster_success=fit.success,
        num_clusters=torch.stack([_count(labels[:, 0]), _count(labels[:, 1])], -1),
        timings=_timings(device, t_start, t_cluster),
    )
    return _unbatch(result) if unbatched else result


def _timings(device: torch.device, t_start: float, t_cluster: float) -> Dict[str, float]:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return {"clustering": t_cluster - t_start, "fit": time.perf_counter() - t_cluster}


def _count(labels: torch.Tensor) -> torch.Tensor:
    """Clusters per row of labels ``(B, N)`` (ids are contiguous from 0)."""
    return (labels.amax(-1) + 1).clamp_min(0) if labels.shape[-1] else torch.zeros(labels.shape[0], dtype=torch.long, device=labels.device)


def _gather_pairs(kpts0, kpts1, pack: ClusterPack, pair_of_group):
    pair = pair_of_group[:, None].expand_as(pack.index)
    return kpts0[pair, pack.index], kpts1[pair, pack.index]


def _unbatch(r: FilterResult) -> FilterResult:
    return FilterResult(
        r.inliers[0], r.labels0[0], r.labels1[0], r.weights[0], r.inliers0[0], r.inliers1[0], r.depth_used,
        r.homographies, r.cluster_ids, r.cluster_success, r.num_clusters[0], r.timings,
        None if r.fundamental is None else r.fundamental[0], None if r.homography is None else r.homography[0],
    )


class DepthGuidedFilter(nn.Module):
    """``nn.Module`` form of :func:`depth_guided_filter`; options are checked when it is built.

    Example::

        flt = DepthGuidedFilter(method="magsac++", seed=0)
        out = flt(kpts0, kpts1, depth0=d0, depth1=d1)
        kept0, kept1 = kpts0[out.inliers], kpts1[out.inliers]
    """

    def __init__(
        self,
        method: str = "ransac",
        threshold: float = 3.0,
        depth_range: float = 100.0,
        eps: Optional[float] = None,
        min_samples: int = 10,
        local: bool = True,
        strategy: str = "paper",
        seed: Optional[int] = None,
        **conf,
    ):
        super().__init__()
        self.conf = _check_conf(
            dict(method=method, threshold=threshold, depth_range=depth_range, eps=eps, min_samples=min_samples,
                 local=local, strategy=strategy, seed=seed, **conf)
        )

    def forward(
        self,
        kpts0: torch.Tensor,
        kpts1: torch.Tensor,
        depth0: Optional[torch.Tensor] = None,
        depth1: Optional[torch.Tensor] = None,
        mask: Optional[torch.Tensor] = None,
        point_depth0: Optional[torch.Tensor] = None,
        point_depth1: Optional[torch.Tensor] = None,
    ) -> FilterResult:
        return _run(self.conf, kpts0, kpts1, depth0, depth1, mask, point_depth0, point_depth1)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.conf.items())
