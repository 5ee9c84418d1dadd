"""The evaluation harness: every method on every pair of a labelled dataset, the paper's tables.

- a registry :data:`METHODS` of named methods, each a callable ``(pair, threshold, seed) -> kept``
  (``(N,)`` bool numpy): the project's global baselines, their depth-guided and no-depth 2D-local
  variants, and the peers of :mod:`depthguided_torch.evaluation.peers`;
- :func:`evaluate` runs them on a list of :class:`~depthguided_torch.evaluation.datasets.LabelledPair` and
  returns per-pair metrics, macro averages (Table 2) and paired t-tests on F1;
- :func:`sweep_depth_range` is the paper's Table 1 (depth range 0-R with DBSCAN eps = R / 3);
- :func:`to_markdown` / :func:`to_json` write the tables; :func:`save_figures` the Figure 8
  comparison per pair;
- on datasets with intrinsics and ground-truth poses (the synthetic renderers, pairs files), the
  pose accuracy of every method's kept matches (:mod:`depthguided_torch.evaluation.pose`: one
  essential-matrix estimator for all, AUC at 5 / 10 / 20 degrees) beside P / R / F1;
- the ``depthguided eval`` command around it is :mod:`depthguided_torch.cli.evaluate`.

Depth-guided variants on a pair without depth maps run the 2D-local mode (the filter's behaviour
without depth); the tables say so.

Long runs (:class:`EvalBatch`, the CLI's ``--work-dir``, ``--resume``, ``--keep-going``): every
(pair, method) result (kept mask, metrics, seconds) is written atomically to the work folder as
soon as it is computed (``DIR/<method>/<pair>.npz``, a :class:`~depthguided_torch.batch.PartStore`,
with the run's options and a fingerprint of the pair's matches, labels and depth); a resumed run
reads them back instead of recomputing, refuses parts made with other options, and recomputes a
part whose pair changed. A pair whose loading or method raises either stops the run with its name
or, with ``keep_going``, is reported and left out of every table.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Set, Tuple

import numpy as np

from ..batch import BatchSummary, PartStore, atomic_write
from ..core.check import InvalidInputError, check_positive
from .metrics import format_value, macro_average, pair_metrics, paired_ttest
from .peers import MethodUnavailable
from .pose import POSE_THRESHOLDS, kept_pose_error, pair_pose, pose_auc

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
    "EvalBatch",
    "evaluate",
    "sweep_depth_range",
    "SWEEP_RANGES",
    "to_markdown",
    "to_json",
    "save_figures",
]

#: Table 1's depth ranges ``0-R``; DBSCAN eps is ``R / 3`` for each, as in the paper.
SWEEP_RANGES = (10.0, 50.0, 100.0, 200.0, 1000.0)

_ESTIMATORS = ("ransac", "lmeds", "magsac++")
_EST_LABEL = {"ransac": "RANSAC", "lmeds": "LMedS", "magsac++": "MAGSAC++"}
_VARIANT_PREFIX = {"global": "", "depth-guided": "dg-", "2D-local": "2d-"}


# ----------------------------------------------------------------------------- the registry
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


def _project_fn(estimator: str, variant: str, **conf) -> Callable:
    def fn(pair, threshold, seed):
        return project_filter(pair, threshold, seed, estimator=estimator, variant=variant, **conf)

    return fn


def _register_defaults() -> None:
    from . import peers

    for est in _ESTIMATORS:
        for variant, prefix in _VARIANT_PREFIX.items():
            label = _EST_LABEL[est] if variant == "global" else f"{variant} {_EST_LABEL[est]}"
            register_method(Method(
                prefix + est, _project_fn(est, variant), label, "project", est, variant,
                baseline=None if variant == "global" else est,
                note="the project's LMedS ignores the threshold (inliers by the LMedS sigma rule, as OpenCV 4 documents it)" if est == "lmeds" and variant == "global" else "",
            ))
    for est in ("ransac", "magsac++"):
        register_method(Method(
            "el-" + est, _project_fn(est, "depth-guided", strategy="epipolar_local"), f"epipolar-local {_EST_LABEL[est]}",
            "project", est, "depth-guided", baseline=est,
            note="strategy='epipolar_local': consensus-seeded fundamental-matrix gate + depth-guided local plane-plus-parallax consistency",
        ))
    register_method(Method(
        "el-2d-magsac++", _project_fn("magsac++", "2D-local", strategy="epipolar_local"), "epipolar-local 2D MAGSAC++",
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


# ----------------------------------------------------------------------------- running
def _describe_pairs(pairs) -> List[dict]:
    return [{"name": p.name, "num_putative": int(len(p.kpts0)), "num_true": int(np.sum(p.truth)),
             "has_depth": p.depth0 is not None and p.depth1 is not None, "has_images": p.image0 is not None,
             "depth_noise": p.meta.get("depth_noise"), "depth_error": p.meta.get("depth_error")} for p in pairs]


@dataclass
class _Cell:
    """One method on one pair: the kept mask (None where unavailable), the reason, the seconds."""

    kept: Optional[np.ndarray]
    reason: Optional[str] = None
    seconds: float = 0.0


def print_stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _pair_keys(pairs) -> List[str]:
    """A unique key per pair: its name, ``name~2``, ``name~3`` ... for repeated names."""
    seen: Dict[str, int] = {}
    keys = []
    for p in pairs:
        seen[p.name] = seen.get(p.name, 0) + 1
        keys.append(p.name if seen[p.name] == 1 else f"{p.name}~{seen[p.name]}")
    return keys


def _fingerprint(pair) -> str:
    """SHA-1 of what a method's result depends on: the matches, the labels and the depth maps."""
    import hashlib

    h = hashlib.sha1()
    for a in (pair.kpts0, pair.kpts1, pair.truth, pair.depth0, pair.depth1):
        if a is None:
            h.update(b"none;")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


@dataclass
class EvalBatch:
    """How :func:`evaluate` and :func:`sweep_depth_range` treat a long run.

    Attributes:
        store: where each (pair, method) result is written atomically as soon as it is computed
            (the CLI's ``--work-dir``); None keeps them in memory only.
        resume: reuse the results already in ``store`` (``--resume``); parts made with other
            options raise :class:`InvalidInputError`, parts whose pair changed are recomputed.
        keep_going: a pair whose method (or loading) raises is reported with ``warn`` and left
            out of every table; otherwise (default) the run stops with an
            :class:`InvalidInputError` naming the pair and the method. :class:`MethodUnavailable`
            is not a failure (the tables say "n/a").
        warn: called with a line per reported failure (default: stderr).

    Filled during the run: ``failures`` (``[(pair name, message)]``) and which pairs had a result
    computed (not resumed); :meth:`summary` counts them.
    """

    store: Optional[PartStore] = None
    resume: bool = False
    keep_going: bool = False
    warn: Callable[[str], None] = print_stderr
    failures: List[Tuple[str, str]] = field(default_factory=list)
    _failed: Set[str] = field(default_factory=set)
    _computed: Set[str] = field(default_factory=set)
    _fingerprints: Dict[int, tuple] = field(default_factory=dict)

    def fail(self, key: Optional[str], name: str, what: str, exc: BaseException) -> None:
        """Record that pair ``name`` failed in ``what`` (``"loading"``, ``"method NAME"``); raise
        :class:`InvalidInputError` naming it unless ``keep_going``. ``key``: its pair key, None
        for a pair that was never loaded."""
        message = f"{what}: {exc}" if isinstance(exc, InvalidInputError) else f"{what}: {type(exc).__name__}: {exc}"
        if not self.keep_going:
            raise InvalidInputError(f"pair {name!r} failed ({message}); --keep-going leaves it out and goes on") from exc
        self.failures.append((name, message))
        if key is not None:
            self._failed.add(key)
        self.warn(f"depthguided: warning: pair {name!r} failed ({message}); left out (--keep-going)")

    def has_failed(self, key: str) -> bool:
        return key in self._failed

    def fingerprint(self, pair) -> str:
        hit = self._fingerprints.get(id(pair))
        if hit is None or hit[0] is not pair:
            hit = self._fingerprints[id(pair)] = (pair, _fingerprint(pair))
        return hit[1]

    def load(self, group: str, key: str, pair) -> Optional[_Cell]:
        """The stored result of ``group`` (a method) on ``pair``, or None (not resuming, none stored, stale)."""
        if not self.resume or self.store is None:
            return None
        part = self.store.load(group, key, self.fingerprint(pair))
        if part is None:
            return None
        arrays, info = part
        kept = arrays.get("kept")
        if kept is not None and (kept.ndim not in (1, 2) or kept.shape[-1] != len(pair.kpts0)):
            return None
        return _Cell(None if kept is None else kept.astype(bool), info.get("unavailable"), float(info.get("seconds", 0.0)))

    def save(self, group: str, key: str, pair, cell: _Cell) -> None:
        """Write a computed result (atomically) and count its pair as computed in this run."""
        self._computed.add(key)
        if self.store is None:
            return
        info = {"pair": pair.name, "method": group, "unavailable": cell.reason, "seconds": cell.seconds,
                "metrics": None if cell.kept is None else _json_safe(_cell_metrics(cell.kept, pair.truth).as_dict())}
        arrays = {} if cell.kept is None else {"kept": np.asarray(cell.kept, bool)}
        self.store.save(group, key, self.fingerprint(pair), arrays, info)

    def kept_indices(self, pairs) -> List[int]:
        """Positions of the pairs that did not fail."""
        return [i for i, k in enumerate(_pair_keys(pairs)) if k not in self._failed]

    def summary(self, pairs) -> BatchSummary:
        """Pairs succeeded (something computed in this run, nothing failed), failed (loading or a
        method; ``failures``) and skipped (every result resumed)."""
        keys = [k for k in _pair_keys(pairs) if k not in self._failed]
        done = sum(k in self._computed for k in keys)
        return BatchSummary(succeeded=done, failed=len(self.failures), skipped=len(keys) - done,
                            errors={name: msg for name, msg in self.failures})


def _compute_cell(method: Method, pair, threshold: float, seed: int) -> _Cell:
    """One method on one pair; ``method.runs > 1``: a ``(runs, N)`` stack of masks (seeds ``seed + k``)
    and the seconds of one run."""
    t0 = time.perf_counter()
    try:
        if method.runs > 1:
            kept = np.stack([method(pair, threshold, seed + k) for k in range(method.runs)])
        else:
            kept = method(pair, threshold, seed)
    except MethodUnavailable as exc:
        return _Cell(None, str(exc), 0.0)
    return _Cell(kept, None, (time.perf_counter() - t0) / max(method.runs, 1))


def _cell_metrics(kept: np.ndarray, truth):
    """:func:`pair_metrics` of a mask, or the means over the runs of a ``(runs, N)`` stack (NaN-means:
    a run that keeps nothing has no precision)."""
    if kept.ndim == 1:
        return pair_metrics(kept, truth)
    rows = [pair_metrics(k, truth) for k in kept]
    mean = {}
    for key in ("precision", "recall", "f1", "num_matches", "true_positives"):
        vals = np.array([getattr(r, key) for r in rows], dtype=float)
        mean[key] = float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan
    from dataclasses import replace

    return replace(rows[0], **mean)


def _run_method(method: Method, pairs, threshold: float, seed: int, progress=None, batch: Optional[EvalBatch] = None,
                group: Optional[str] = None) -> List[Optional[_Cell]]:
    """``method`` on every pair: a :class:`_Cell` per pair, None where the pair failed (now or in
    an earlier method). Results are read from / written to ``batch`` under ``group`` (default the
    method's name)."""
    batch = batch if batch is not None else EvalBatch()
    group = group or method.name
    cells: List[Optional[_Cell]] = []
    resumed = 0
    for p, key in zip(pairs, _pair_keys(pairs)):
        cell = None if batch.has_failed(key) else batch.load(group, key, p)
        if cell is not None:
            resumed += 1
        elif not batch.has_failed(key):
            try:
                cell = _compute_cell(method, p, threshold, seed)
            except Exception as exc:  # any failure of the method on this pair
                batch.fail(key, p.name, f"method {method.name}", exc)
            else:
                batch.save(group, key, p, cell)
        cells.append(cell)
    if progress:
        seconds = sum(c.seconds for c in cells if c is not None)
        progress(f"{method.name}: {seconds:.1f} s" + (f" ({resumed} pair(s) resumed)" if resumed else ""))
    return cells


def _method_entry(m: Method, cells: List[Optional[_Cell]], pairs, keep: List[int]):
    """The result entry of one method over the kept pairs, and its kept masks."""
    rows, masks, reasons, seconds = [], [], {}, 0.0
    for i in keep:
        c = cells[i]
        masks.append(c.kept if c.kept is None or c.kept.ndim == 1 else c.kept[0])
        if c.kept is None:
            rows.append(None)
            reasons[pairs[i].name] = c.reason
        else:
            rows.append(_cell_metrics(c.kept, pairs[i].truth))
            seconds += c.seconds
    entry = {
        "label": m.label, "group": m.group, "estimator": m.estimator, "variant": m.variant, "baseline": m.baseline,
        "note": m.note, "summary": _summary(rows), "per_pair": [None if r is None else r.as_dict() for r in rows],
        "unavailable": reasons, "seconds": seconds,
        "threshold": m.threshold, "runs": m.runs, "family": m.family or m.label,
    }
    return entry, masks


def _f1s(rows) -> List[float]:
    return [math.nan if r is None else r.f1 for r in rows]


def _summary(rows) -> dict:
    ok = [r for r in rows if r is not None]
    return macro_average(ok) if ok else {"pairs": 0, "precision": math.nan, "recall": math.nan, "f1": math.nan,
                                         "num_matches": math.nan}


def evaluate(pairs, methods: Optional[Sequence[str]] = None, threshold: float = 3.0, seed: int = 0,
             progress: Optional[Callable[[str], None]] = None, keep_masks: bool = False, *,
             batch: Optional[EvalBatch] = None) -> dict:
    """Run methods on pairs; metrics, macro averages and paired t-tests on F1.

    Args:
        pairs: list of :class:`~depthguided_torch.evaluation.datasets.LabelledPair`.
        methods: registry names (see :func:`resolve_methods`); None = all.
        threshold: inlier threshold in pixels for every method.
        seed: seed of every robust fit.
        progress: called with a line per method (e.g. ``print`` to stderr).
        keep_masks: also return the kept masks (``result["masks"][name]``, a list per pair).
        batch: an :class:`EvalBatch` (work folder, resume, keep-going); None: in memory, the first
            failing pair raises.

    Returns:
        a JSON-ready dict: ``pairs`` (name, counts, depth), ``methods`` (name -> label, group,
        summary = macro averages, per_pair metric dicts or None where unavailable, unavailable
        reasons, seconds), ``tests`` (paired t-tests: each variant vs its global baseline and the
        best project method vs each peer) and ``best_project_method``; with failed pairs
        (``batch.keep_going``) ``failed_pairs`` (name -> message), and the rest leave them out.

    Raises:
        InvalidInputError: bad threshold, no pairs, unknown method; a failing pair without
            ``keep_going``; every pair failed.
    """
    batch = batch if batch is not None else EvalBatch()
    chosen, cells = evaluate_cells(pairs, methods, threshold, seed, progress, batch)
    if not batch.kept_indices(pairs):
        raise InvalidInputError(f"every pair failed: {dict(batch.failures)}")
    return assemble_result(chosen, cells, pairs, threshold, seed, keep_masks, batch)


def evaluate_cells(pairs, methods, threshold, seed, progress, batch: EvalBatch):
    """The methods and their cells (``name -> [cell per pair]``)."""
    check_positive("threshold", threshold)
    if not pairs:
        raise InvalidInputError("the dataset holds no pairs")
    chosen = resolve_methods(methods)
    return chosen, {m.name: _run_method(m, pairs, threshold, seed, progress, batch) for m in chosen}


def assemble_result(chosen: List[Method], cells: dict, pairs, threshold: float, seed: int, keep_masks: bool,
              batch: EvalBatch) -> dict:
    """The result dict of :func:`evaluate` from the cells, over the pairs that did not fail."""
    keep = batch.kept_indices(pairs)
    kept_pairs = [pairs[i] for i in keep]
    out = {"threshold": float(threshold), "seed": int(seed), "pairs": _describe_pairs(kept_pairs), "methods": {}, "tests": []}
    masks = {}
    for m in chosen:
        out["methods"][m.name], masks[m.name] = _method_entry(m, cells[m.name], pairs, keep)
    poses = [pair_pose(p) for p in kept_pairs]
    if kept_pairs and all(q is not None for q in poses):
        for m in chosen:
            out["methods"][m.name]["pose"] = _pose_entry(masks[m.name], kept_pairs, poses, seed)
        out["pose_reference"] = {
            "all putative": _pose_entry([np.ones(len(p.kpts0), bool) for p in kept_pairs], kept_pairs, poses, seed),
            "true matches": _pose_entry([np.asarray(p.truth, bool) for p in kept_pairs], kept_pairs, poses, seed)}
    any_depth = any(p.depth0 is not None and p.depth1 is not None for p in kept_pairs)
    out["tests"], out["best_project_method"] = _tests(out["methods"], prefer_2d=not any_depth)
    if batch.failures:
        out["failed_pairs"] = {name: msg for name, msg in batch.failures}
    if keep_masks:
        out["masks"] = masks
    return out


def _pose_entry(masks, pairs, poses, seed: int) -> dict:
    """Pose errors of the kept masks (None where the method did not run) and their AUCs."""
    per = [None if k is None else kept_pose_error(p, k, seed, pose=q) for k, p, q in zip(masks, pairs, poses)]
    errors = [r["error"] for r in per if r is not None]
    aucs = pose_auc(errors, POSE_THRESHOLDS) if errors else [math.nan] * len(POSE_THRESHOLDS)
    return {"auc": {f"{t:g}": a for t, a in zip(POSE_THRESHOLDS, aucs)}, "pairs": len(errors),
            "failed": int(sum(math.isinf(e) for e in errors)), "per_pair": per}


def _ttest_row(methods: dict, a: str, b: str, kind: str) -> dict:
    fa = [math.nan if r is None else r["f1"] for r in methods[a]["per_pair"]]
    fb = [math.nan if r is None else r["f1"] for r in methods[b]["per_pair"]]
    return {"a": a, "b": b, "kind": kind, **paired_ttest(fa, fb)}


def _tests(methods: dict, prefer_2d: bool = False):
    """Paired t-tests on F1: each variant vs its baseline; the best project method (highest macro F1;
    on ties without depth the 2D-local variant, which the depth-guided one equals there) vs each peer."""
    tests = []
    for name, m in methods.items():
        if m["baseline"] and m["baseline"] in methods:
            tests.append(_ttest_row(methods, name, m["baseline"], "variant-vs-global"))
    project = [n for n, m in methods.items() if m["group"] == "project" and not math.isnan(m["summary"]["f1"])]
    rank = lambda n: (methods[n]["summary"]["f1"], prefer_2d and methods[n]["variant"] == "2D-local")
    best = max(project, key=rank) if project else None
    if best:
        for name, m in methods.items():
            if m["group"] == "peer" and m["summary"]["pairs"]:
                tests.append(_ttest_row(methods, best, name, "best-vs-peer"))
    return tests, best


def sweep_depth_range(pairs, methods: Optional[Sequence[str]] = None, threshold: float = 3.0, seed: int = 0,
                      ranges: Sequence[float] = SWEEP_RANGES, progress=None, *, batch: Optional[EvalBatch] = None) -> List[dict]:
    """Table 1: the depth-guided variants with depth normalised to ``0-R`` and DBSCAN eps ``R / 3``.

    Args:
        methods: names; only the depth-guided ones are swept (all three when none is given).
        batch: as for :func:`evaluate` (results stored under ``sweep-0-R-<method>``).

    Returns:
        rows ``{"depth_range", "eps", "method", "label", "summary", "f1": per-pair F1}`` over the
        pairs that did not fail.
    """
    batch = batch if batch is not None else EvalBatch()
    runs = sweep_cells(pairs, methods, threshold, seed, ranges, progress, batch)
    return sweep_rows(runs, pairs, batch.kept_indices(pairs))


def sweep_cells(pairs, methods, threshold, seed, ranges, progress, batch: EvalBatch):
    """``[(range, method, cells)]`` of the sweep."""
    chosen = [m for m in resolve_methods(methods) if m.variant == "depth-guided"] if methods else []
    if not chosen:
        chosen = [METHODS["dg-" + e] for e in _ESTIMATORS]
    runs = []
    for r in ranges:
        for m in chosen:
            tmp = Method(m.name, _project_fn(m.estimator, "depth-guided", depth_range=float(r), eps=float(r) / 3.0),
                         m.label, "project", m.estimator, "depth-guided")
            runs.append((float(r), m, _run_method(tmp, pairs, threshold, seed, None, batch, group=f"sweep-0-{r:g}-{m.name}")))
        if progress:
            progress(f"sweep 0-{r:g}: done")
    return runs


def sweep_rows(runs, pairs, keep: List[int]) -> List[dict]:
    rows = []
    for r, m, cells in runs:
        per = [None if cells[i].kept is None else pair_metrics(cells[i].kept, pairs[i].truth) for i in keep]
        seconds = sum(cells[i].seconds for i in keep if cells[i].kept is not None)
        rows.append({"depth_range": r, "eps": r / 3.0, "method": m.name, "label": m.label,
                     "summary": _summary(per), "f1": _f1s(per), "seconds": seconds})
    return rows


# ----------------------------------------------------------------------------- output
def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    return obj


def to_json(result: dict) -> str:
    """The result as JSON (NaN as ``null``, kept masks left out)."""
    return json.dumps(_json_safe({k: v for k, v in result.items() if k != "masks"}), indent=1)


def _fmt_p(p) -> str:
    return "-" if p is None or (isinstance(p, float) and math.isnan(p)) else f"{p:.2g}"


def _metric_cells(s: Optional[dict]) -> List[str]:
    if s is None:
        return ["n/a"] * 4
    return [format_value(s["precision"]), format_value(s["recall"]), format_value(s["f1"], "f1"),
            format_value(s["num_matches"], "count")]


def _dataset_line(result: dict) -> str:
    pairs = result["pairs"]
    n_put = sum(p["num_putative"] for p in pairs)
    n_true = sum(p["num_true"] for p in pairs)
    depth = "none (depth-guided variants ran the 2D-local mode)"
    if all(p["has_depth"] for p in pairs):
        noise = {p["depth_noise"] for p in pairs}
        errors = {p.get("depth_error") for p in pairs} - {None}
        depth = "given" if noise == {None} else f"simulated monocular depth, strength {', '.join(f'{v:g}' for v in noise if v is not None)}"
        if errors:
            depth = f"simulated {', '.join(sorted(errors))} depth errors (evaluation.depth_errors)"
    elif any(p["has_depth"] for p in pairs):
        depth = f"on {sum(p['has_depth'] for p in pairs)} of {len(pairs)} pairs"
    ratio = f"{100 * n_true / n_put:.1f} %" if n_put else "-"
    return (f"{len(pairs)} pair(s), {n_put} putative matches, {n_true} true ({ratio}); threshold "
            f"{result['threshold']:g} px for every method; seed {result['seed']}; depth: {depth}.")


def _table2(result: dict) -> List[str]:
    methods = result["methods"]
    pvals = {}
    for t in result["tests"]:
        if t["kind"] == "variant-vs-global":
            pvals[t["a"]] = (t["p"], f"vs {methods[t['b']]['label']}")
        else:
            pvals[t["b"]] = (t["p"], f"vs {methods[t['a']]['label']} (best)")
    posed = "pose_reference" in result
    auc_head = "".join(f" AUC@{t:g} (%) |" for t in POSE_THRESHOLDS) if posed else ""
    lines = ["| Method | Precision (%) | Recall (%) | F1 | Matches |" + auc_head + " p (F1, paired t) | test | pairs | s / pair |",
             "|---|---:|---:|---:|---:|" + "---:|" * (len(POSE_THRESHOLDS) if posed else 0) + "---:|---|---:|---:|"]
    for name, m in methods.items():
        s = m["summary"]
        label = m["label"] + (" **(best project)**" if name == result.get("best_project_method") else "")
        if not s["pairs"]:
            lines.append(f"| {label} | n/a | n/a | n/a | n/a |" + " n/a |" * (len(POSE_THRESHOLDS) if posed else 0)
                         + " - | not run: see notes | 0 | - |")
            continue
        p, what = pvals.get(name, (None, ""))
        aucs = "".join(f" {c} |" for c in _auc_cells(m.get("pose"))) if posed else ""
        lines.append(f"| {label} | " + " | ".join(_metric_cells(s)) + " |" + aucs +
                     f" {_fmt_p(p)} | {what} | {s['pairs']} | {m['seconds'] / max(s['pairs'], 1):.2f} |")
    return lines


def _auc_cells(pose: dict | None) -> list[str]:
    if pose is None:
        return ["n/a"] * len(POSE_THRESHOLDS)
    return [format_value(pose["auc"][f"{t:g}"]) for t in POSE_THRESHOLDS]


def _pose_line(result: dict) -> str:
    ref = result["pose_reference"]
    what = lambda k: "/".join(_auc_cells(ref[k]))
    return (f"Pose: one estimator for every method (evaluation.pose: cv2.findEssentialMat on normalised coordinates, "
            f"RANSAC 1 px / mean focal, confidence 0.99999, cv2.setRNGSeed(seed), recoverPose; < 5 kept matches or no "
            f"pose = infinite error); error = max(rotation, translation angle); AUC@5/10/20 (%) of all putative "
            f"matches {what('all putative')}, of the true matches only {what('true matches')}.")


def _family_table(result: dict, est: str) -> List[str]:
    methods = result["methods"]
    names = [p + est for p in _VARIANT_PREFIX.values() if p + est in methods]
    if not names:
        return []
    head = "| Pair | " + " | ".join(f"{methods[n]['label']} {c}" for n in names for c in ("P", "R", "F1", "#")) + " |"
    lines = [head, "|---|" + "---:|" * (4 * len(names))]
    for i, p in enumerate(result["pairs"]):
        cells = [c for n in names for c in _metric_cells(methods[n]["per_pair"][i])]
        lines.append(f"| {p['name']} | " + " | ".join(cells) + " |")
    return lines


def _peer_table(result: dict) -> List[str]:
    methods = result["methods"]
    names = [n for n, m in methods.items() if m["group"] == "peer"]
    if not names:
        return []
    lines = ["| Pair | Method | Precision (%) | Recall (%) | F1 | Matches |", "|---|---|---:|---:|---:|---:|"]
    for i, p in enumerate(result["pairs"]):
        for n in names:
            lines.append(f"| {p['name']} | {methods[n]['label']} | " + " | ".join(_metric_cells(methods[n]["per_pair"][i])) + " |")
    return lines


def _sweep_table(rows: List[dict]) -> List[str]:
    lines = ["| Depth range | eps | Method | Precision (%) | Recall (%) | F1 | Matches |", "|---|---:|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| 0-{r['depth_range']:g} | {r['eps']:.3g} | {r['label']} | " + " | ".join(_metric_cells(r["summary"])) + " |")
    return lines


def _notes(result: dict) -> List[str]:
    notes = []
    failed = result.get("failed_pairs") or {}
    if failed:
        notes.append(f"- {len(failed)} pair(s) failed and are left out of every table (--keep-going): "
                     + "; ".join(f"{name} ({msg})" for name, msg in failed.items()) + ".")
    for name, m in result["methods"].items():
        if m["unavailable"]:
            reason = next(iter(m["unavailable"].values()))
            notes.append(f"- {m['label']}: not run on {len(m['unavailable'])} pair(s): {reason}.")
    ran = [m for m in result["methods"].values() if m["note"] and m["summary"]["pairs"]]
    shared = {}
    for m in ran:  # one note per family for the peers registered at several thresholds
        shared.setdefault((m.get("family"), m["note"]), []).append(m)
    for m in ran:
        group = shared[(m.get("family"), m["note"])]
        if len(group) == 1:
            notes.append(f"- {m['label']}: {m['note']}.")
        elif m is group[0]:
            at = ", ".join(f"{g['threshold']:g} px" if g.get("threshold") is not None else "common threshold" for g in group)
            notes.append(f"- {m['family']} ({at}): {m['note']}.")
    if not all(p["has_depth"] for p in result["pairs"]) and any(m["variant"] == "depth-guided" for m in result["methods"].values()):
        notes.append("- depth-guided rows on pairs without depth maps are the 2D-local mode (identical to the 2D-local rows there).")
    notes.append("- p: paired t-test (scipy.stats.ttest_rel) on per-pair F1; '-' where undefined (fewer than 2 pairs or identical F1).")
    return notes


def to_markdown(result: dict) -> str:
    """Markdown: Table 2 (macro averages with p-values), Tables 3-5 (per pair, one per estimator),
    Table 6 (peers per pair), Table 1 (the depth-range sweep, if run) and notes."""
    out = [f"# Evaluation: `{result.get('dataset', '?')}`", ""]
    if result.get("command"):
        out += [f"Command: `{result['command']}`", ""]
    out += [_dataset_line(result), ""]
    if "pose_reference" in result:
        out += [_pose_line(result), ""]
    out += ["## Table 2: macro averages over pairs", ""] + _table2(result)
    for i, est in enumerate(_ESTIMATORS):
        t = _family_table(result, est)
        if t:
            out += ["", f"## Table {3 + i}: {_EST_LABEL[est]} per pair (P, R in %, # = matches kept)", ""] + t
    t = _peer_table(result)
    if t:
        out += ["", "## Table 6: peers per pair", ""] + t
    if result.get("sweep"):
        out += ["", "## Table 1: depth range sweep (depth normalised to 0-R, DBSCAN eps = R / 3)", ""] + _sweep_table(result["sweep"])
    out += ["", "Notes:", ""] + _notes(result)
    if result.get("figures"):
        out += ["", "Figures: " + ", ".join(f"`{f}`" for f in result["figures"])]
    return "\n".join(out) + "\n"


def _figure_methods(result: dict):
    for est in _ESTIMATORS:
        if est in result["methods"] and "dg-" + est in result["methods"]:
            return est, "dg-" + est
    return None


def save_figures(result: dict, pairs, folder: str) -> List[str]:
    """Figure 8 per pair with images: TP / FN / FP / TN of a global baseline and its depth-guided
    variant (the first estimator with both in the result; needs ``evaluate(..., keep_masks=True)``).

    Returns:
        the PNG paths written.
    """
    pick = _figure_methods(result)
    if pick is None or "masks" not in result:
        return []
    import matplotlib.pyplot as plt

    from ..viz import plot_match_comparison

    os.makedirs(folder, exist_ok=True)
    a, b = pick
    paths = []
    for i, p in enumerate(pairs):
        ka, kb = result["masks"][a][i], result["masks"][b][i]
        if p.image0 is None or p.image1 is None or ka is None or kb is None:
            continue
        path = os.path.join(folder, f"{p.name}_fig8.png")
        fig = plot_match_comparison(p.image0, p.image1, p.kpts0, p.kpts1, p.truth, ka, kb,
                                    names=(result["methods"][a]["label"], result["methods"][b]["label"]))
        try:
            atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
        finally:
            plt.close(fig)
        paths.append(path)
    return paths
