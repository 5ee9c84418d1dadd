"""The evaluation harness's registry of named methods (:data:`METHODS`).

Each :class:`Method` is a callable ``(pair, threshold, seed) -> kept`` (``(N,)`` bool numpy): the
project's global baselines, their depth-guided and no-depth 2D-local variants, ``epipolar_local``,
the verification as ``depthguided verify`` runs it, and the peers of
:mod:`depthguided_torch.evaluation.peers` (the thresholded ones at each of :data:`PEER_THRESHOLDS`).
:func:`resolve_methods` turns ``--methods`` names into methods. Running them is
:mod:`~depthguided_torch.evaluation.harness`'s job, writing their tables
:mod:`~depthguided_torch.evaluation.reports`'.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from ..core.check import InvalidInputError
from .peers import MethodUnavailable

__all__ = [
    "Method",
    "METHODS",
    "MethodUnavailable",
    "register_method",
    "PEER_THRESHOLDS",
    "UNSEEDED_RUNS",
    "resolve_methods",
    "project_filter",
    "project_verify",
    "project_filter_fn",
    "ESTIMATORS",
    "ESTIMATOR_LABELS",
    "VARIANT_PREFIXES",
]

#: the project's robust estimators, in the order of the paper's tables
ESTIMATORS = ("ransac", "lmeds", "magsac++")
#: each estimator's name in the tables
ESTIMATOR_LABELS = {"ransac": "RANSAC", "lmeds": "LMedS", "magsac++": "MAGSAC++"}
#: the registry name's prefix of each variant of a project estimator (``dg-ransac``, ...)
VARIANT_PREFIXES = {"global": "", "depth-guided": "dg-", "2D-local": "2d-"}


@dataclass(frozen=True)
class Method:
    """A named method: ``method(pair, threshold, seed)`` returns the kept matches ``(N,)`` bool.

    Attributes:
        name: registry key (``--methods`` name).
        fn: ``(pair, threshold, seed) -> (N,) bool``; may raise :class:`MethodUnavailable`.
        label: name in the tables.
        group: ``"project"`` or ``"peer"``.
        estimator, variant: for project methods, ``ransac``/``lmeds``/``magsac++`` and
            ``global``/``depth-guided``/``2D-local``.
        baseline: the registry name of the global baseline a variant is t-tested against.
        note: a remark printed under the tables.
        threshold: a fixed inlier threshold in pixels the method always runs at (peers registered
            at 1.0, 1.5 and 3.0 px); None: the run's common ``--threshold``.
        runs: how many times the harness runs it per pair (seeds ``seed .. seed + runs - 1``);
            its per-pair metrics are the means over the runs (for peers that take no seed).
        family: the peer a thresholded registration belongs to (``benchmarks/goal.py`` picks each
            family's best threshold); default: the label.
    """

    name: str
    fn: Callable
    label: str
    group: str
    estimator: Optional[str] = None
    variant: Optional[str] = None
    baseline: Optional[str] = None
    note: str = ""
    threshold: float | None = None
    runs: int = 1
    family: str = ""

    def __call__(self, pair, threshold: float, seed: int) -> np.ndarray:
        if len(pair.kpts0) == 0:
            return np.zeros(0, dtype=bool)
        threshold = self.threshold if self.threshold is not None else threshold
        kept = np.asarray(self.fn(pair, threshold, seed)).reshape(-1).astype(bool)
        if kept.shape != (len(pair.kpts0),):
            raise RuntimeError(f"method {self.name!r} returned {kept.shape[0]} flags for {len(pair.kpts0)} matches")
        return kept


#: name -> :class:`Method`; see :func:`register_method`.
METHODS: Dict[str, Method] = {}


def register_method(method: Method) -> Method:
    """Add (or replace) a method in :data:`METHODS`; returns it."""
    METHODS[method.name] = method
    return method


def project_filter(pair, threshold: float, seed: int, *, estimator: str, variant: str,
                   depth_range: float = 100.0, eps: Optional[float] = None, strategy: str = "paper") -> np.ndarray:
    """The project's filter (:func:`~depthguided_torch.core.filter.depth_guided_filter`) on one pair.

    ``variant``: ``"global"`` (``local=False``), ``"depth-guided"`` (the pair's depth maps; the
    2D-local mode where the pair has none) or ``"2D-local"`` (no depth). Returns ``(N,)`` bool.
    """
    import torch

    from ..core.filter import depth_guided_filter

    k0 = torch.from_numpy(np.ascontiguousarray(pair.kpts0, dtype=np.float32))
    k1 = torch.from_numpy(np.ascontiguousarray(pair.kpts1, dtype=np.float32))
    kw = dict(method=estimator, threshold=float(threshold), seed=int(seed), depth_range=depth_range, eps=eps, strategy=strategy)
    if variant == "global":
        kw["local"] = False
    elif variant == "depth-guided" and pair.depth0 is not None and pair.depth1 is not None:
        kw["depth0"] = torch.from_numpy(np.ascontiguousarray(pair.depth0, dtype=np.float32))
        kw["depth1"] = torch.from_numpy(np.ascontiguousarray(pair.depth1, dtype=np.float32))
    return depth_guided_filter(k0, k1, **kw).inliers.numpy()


def project_verify(pair, threshold: float, seed: int, *, with_depth: bool = True) -> np.ndarray:
    """The project's verification (:func:`~depthguided_torch.sfm.verify.verify_pairs`) on one
    pair, as ``depthguided verify`` verifies a database pair: the filter (``epipolar_local``,
    MAGSAC++, verification's defaults), then, where the pair has intrinsics (``meta["K0"]``,
    ``meta["K1"]``), COLMAP's configuration rules and the calibrated search of E; the pair's
    depth maps where ``with_depth`` and it has them. Returns the inlier mask ``(N,)`` bool
    (all False for a DEGENERATE pair)."""
    from ..sfm.verify import PairInput, verify_pairs

    n = len(pair.kpts0)
    depth = ({"depth0": pair.depth0, "depth1": pair.depth1}
             if with_depth and pair.depth0 is not None and pair.depth1 is not None else {})
    K = {"K0": pair.meta["K0"], "K1": pair.meta["K1"]} if "K0" in pair.meta and "K1" in pair.meta else {}
    inputs = PairInput(np.asarray(pair.kpts0, np.float64), np.asarray(pair.kpts1, np.float64), np.stack([np.arange(n)] * 2, -1),
                       name=pair.name, **depth, **K)
    return verify_pairs([inputs], threshold=float(threshold), seed=int(seed), device="cpu")[0].inlier_mask


def project_filter_fn(estimator: str, variant: str, **conf) -> Callable:
    """:func:`project_filter` with its estimator, variant and options bound: a :class:`Method`'s ``fn``."""

    def fn(pair, threshold, seed):
        return project_filter(pair, threshold, seed, estimator=estimator, variant=variant, **conf)

    return fn


def _register_defaults() -> None:
    from . import peers

    for est in ESTIMATORS:
        for variant, prefix in VARIANT_PREFIXES.items():
            label = ESTIMATOR_LABELS[est] if variant == "global" else f"{variant} {ESTIMATOR_LABELS[est]}"
            register_method(Method(
                prefix + est, project_filter_fn(est, variant), label, "project", est, variant,
                baseline=None if variant == "global" else est,
                note="the project's LMedS ignores the threshold (inliers by the LMedS sigma rule, as OpenCV 4 documents it)" if est == "lmeds" and variant == "global" else "",
            ))
    for est in ("ransac", "magsac++"):
        register_method(Method(
            "el-" + est, project_filter_fn(est, "depth-guided", strategy="epipolar_local"), f"epipolar-local {ESTIMATOR_LABELS[est]}",
            "project", est, "depth-guided", baseline=est,
            note="strategy='epipolar_local': consensus-seeded fundamental-matrix gate + depth-guided local plane-plus-parallax consistency",
        ))
    register_method(Method(
        "el-2d-magsac++", project_filter_fn("magsac++", "2D-local", strategy="epipolar_local"), "epipolar-local 2D MAGSAC++",
        "project", "magsac++", "2D-local", baseline="magsac++",
        note="strategy='epipolar_local' without depth (its 2D mode), the same pairs",
    ))
    for name, with_depth, label, variant in (("verify", True, "depthguided verify", "depth-guided"),
                                             ("verify-2d", False, "depthguided verify 2D", "2D-local")):
        register_method(Method(
            name, lambda p, t, s, d=with_depth: project_verify(p, t, s, with_depth=d), label, "project", "magsac++", variant,
            baseline="magsac++",
            note=("sfm.verify_pairs as depthguided verify runs it: epipolar_local with verification's defaults, then with the "
                  "pair's intrinsics COLMAP's rules and the calibrated search of E" + ("" if with_depth else "; no depth")),
        ))
    cv_h = {"cv2-ransac": ("ransac", "OpenCV RANSAC (H)", "cv2.findHomography, confidence 0.999, maxIters 2000"),
            "cv2-lmeds": ("lmeds", "OpenCV LMedS (H)", "the mask OpenCV returns counts the matches within the threshold "
                          "of its refined model (checked on the Motorcycle pair), not the LMedS sigma rule"),
            "cv2-magsac": ("usac_magsac", "OpenCV MAGSAC++ (H)", "USAC_MAGSAC flag (OpenCV's own fixed random state)")}
    for name, (flag, label, note) in cv_h.items():
        register_method(Method(name, lambda p, t, s, f=flag: peers.opencv_homography(p, t, s, method=f), label, "peer",
                               note=note, family=label))
    register_method(Method("seq-ransac", peers.sequential_homographies, "Sequential RANSAC (multi-H)", "peer",
                           note="fit, remove inliers, repeat while a model has >= 15 inliers (at most 10 models); project engine"))
    register_method(Method("cv2-f-magsac", peers.opencv_fundamental, "OpenCV MAGSAC++ (F)", "peer",
                           note="cv2.findFundamentalMat USAC_MAGSAC at the common threshold", family="OpenCV MAGSAC++ (F)"))
    register_method(Method("cv2-f-magsac@1.5", lambda p, t, s: peers.opencv_fundamental(p, 1.5, s),
                           "OpenCV MAGSAC++ (F, 1.5 px)", "peer",
                           note="the same at 1.5 px, the issue 8 reference table's threshold", threshold=1.5,
                           family="OpenCV MAGSAC++ (F)"))
    register_method(Method("adalam", peers.adalam, "AdaLAM (kornia)", "peer",
                           note="kornia AdaLAM on the same putative matches; its own thresholds (the pixel threshold is unused)"))
    _register_thresholded_peers(peers)


#: the fixed thresholds (pixels) every thresholded peer is registered at, as ``<name>@<t>``.
PEER_THRESHOLDS = (1.0, 1.5, 3.0)

#: how many runs a peer without a seed (SupeRANSAC) is averaged over, per pair.
UNSEEDED_RUNS = 5


def _register_thresholded_peers(peers) -> None:
    """OpenCV F / H / E MAGSAC++, PoseLib, DEGENSAC and SupeRANSAC F / H at each of :data:`PEER_THRESHOLDS`
    (``cv2-f-magsac@1.5`` is registered above; the others keep their common-threshold names too)."""
    table = [
        ("cv2-f-magsac", peers.opencv_fundamental, "OpenCV MAGSAC++ (F)", 1, "cv2.findFundamentalMat USAC_MAGSAC"),
        ("cv2-magsac", lambda p, t, s: peers.opencv_homography(p, t, s, method="usac_magsac"), "OpenCV MAGSAC++ (H)", 1,
         "cv2.findHomography USAC_MAGSAC"),
        ("cv2-e-magsac", peers.opencv_essential, "OpenCV MAGSAC++ (E)", 1,
         ("cv2.findEssentialMat USAC_MAGSAC on camera coordinates (the pair's intrinsics), threshold / mean focal; "
          "unavailable without intrinsics")),
        ("poselib-f", peers.poselib_fundamental, "PoseLib LO-RANSAC (F)", 1,
         "poselib.estimate_fundamental: LO-RANSAC + bundle refinement, Sampson threshold, seeded"),
        ("degensac-f", peers.degensac_fundamental, "DEGENSAC (F)", 1,
         "pydegensac.findFundamentalMatrix, Sampson threshold, confidence 0.9999, seeded"),
        ("superansac-f", peers.superansac_fundamental, "SupeRANSAC (F)", UNSEEDED_RUNS,
         f"pysuperansac.estimateFundamentalMatrix, default pipeline; no seed: mean of {UNSEEDED_RUNS} runs per pair"),
        ("superansac-h", peers.superansac_homography, "SupeRANSAC (H)", UNSEEDED_RUNS,
         f"pysuperansac.estimateHomography, default pipeline; no seed: mean of {UNSEEDED_RUNS} runs per pair"),
    ]
    for base, fn, label, runs, note in table:
        for t in PEER_THRESHOLDS:
            name = f"{base}@{t:g}"
            if name in METHODS:
                continue
            register_method(Method(name, fn, f"{label[:-1]}, {t:g} px)", "peer", note=note, threshold=float(t),
                                   runs=runs, family=label))


_register_defaults()


def resolve_methods(names: Optional[Sequence[str]] = None) -> List[Method]:
    """Methods by name, in the order given; ``None`` or ``["all"]`` = all; ``"project"`` / ``"peers"``
    select a group. Commas split names (``"ransac,dg-ransac"``).

    Raises:
        InvalidInputError: an unknown name (the message lists the valid ones).
    """
    if names is None:
        names = ["all"]
    flat = [n.strip() for item in names for n in str(item).split(",") if n.strip()]
    if not flat:
        raise InvalidInputError("--methods must name at least one method")
    out: List[Method] = []
    for n in flat:
        if n == "all":
            picked = list(METHODS.values())
        elif n in ("project", "peers"):
            picked = [m for m in METHODS.values() if m.group == ("project" if n == "project" else "peer")]
        elif n in METHODS:
            picked = [METHODS[n]]
        else:
            raise InvalidInputError(f"--methods: unknown method {n!r}; valid: all, project, peers, {', '.join(METHODS)}")
        out.extend(m for m in picked if m not in out)
    return out
