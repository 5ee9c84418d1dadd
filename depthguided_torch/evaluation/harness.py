"""The evaluation harness: every method on every pair of a labelled dataset, the paper's tables.

- the registry :data:`METHODS` of named methods (:mod:`~depthguided_torch.evaluation.methods`),
  each a callable ``(pair, threshold, seed) -> kept`` (``(N,)`` bool numpy): the project's global
  baselines, their depth-guided and no-depth 2D-local variants, and the peers of
  :mod:`depthguided_torch.evaluation.peers`;
- :func:`evaluate` runs them on a list of :class:`~depthguided_torch.evaluation.datasets.LabelledPair` and
  returns per-pair metrics, macro averages (Table 2) and paired t-tests on F1;
- :func:`sweep_depth_range` is the paper's Table 1 (depth range 0-R with DBSCAN eps = R / 3);
- :func:`to_markdown` / :func:`to_json` write the tables; :func:`save_figures` the Figure 8
  comparison per pair (:mod:`~depthguided_torch.evaluation.reports`);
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

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Set, Tuple

import numpy as np

from ..batch import BatchSummary, PartStore
from ..core.check import InvalidInputError, check_positive
from .methods import (
    ESTIMATORS,
    METHODS,
    PEER_THRESHOLDS,
    UNSEEDED_RUNS,
    Method,
    MethodUnavailable,
    project_filter,
    project_filter_fn,
    project_verify,
    register_method,
    resolve_methods,
)
from .metrics import macro_average, pair_metrics, paired_ttest
from .pose import POSE_THRESHOLDS, kept_pose_error, pair_pose, pose_auc
from .reports import json_safe, save_figures, to_json, to_markdown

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
                "metrics": None if cell.kept is None else json_safe(_cell_metrics(cell.kept, pair.truth).as_dict())}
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
        chosen = [METHODS["dg-" + e] for e in ESTIMATORS]
    runs = []
    for r in ranges:
        for m in chosen:
            tmp = Method(m.name, project_filter_fn(m.estimator, "depth-guided", depth_range=float(r), eps=float(r) / 3.0),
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
