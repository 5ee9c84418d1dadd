"""Precision, Recall, F1 and Number of Matches of kept masks against true labels.

With ``T`` the true matches among the putative ones and ``S`` the kept ones:
``Precision = |S & T| / |S|``, ``Recall = |S & T| / |T|``, ``F1 = 2PR / (P + R)``,
``Number of Matches = |S|``. Pairs are macro-averaged (the paper's protocol).

Edge cases:
- nothing kept: precision is undefined (NaN, shown as "-" like the paper's Table 5) and F1 is 0
  when the pair has true matches;
- no true match: recall is undefined (NaN); F1 is 0 if anything was kept, and undefined (NaN)
  if nothing was kept (nothing to find and nothing claimed);
- macro averages skip undefined values (NaN-mean) and say over how many pairs each is taken.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Dict, Iterable, List, Sequence

import numpy as np

__all__ = ["PairMetrics", "pair_metrics", "macro_average", "paired_ttest", "format_value"]


@dataclass
class PairMetrics:
    precision: float
    recall: float
    f1: float
    num_matches: int
    true_positives: int
    num_true: int
    num_putative: int

    def as_dict(self) -> dict:
        return asdict(self)


def _as_bool(a) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    a = np.asarray(a)
    return a.astype(bool).reshape(-1)


def pair_metrics(kept, truth) -> PairMetrics:
    """Metrics of one pair; ``kept`` and ``truth`` are bool arrays or tensors of the same length."""
    kept, truth = _as_bool(kept), _as_bool(truth)
    if kept.shape != truth.shape:
        from ..core.check import InvalidInputError

        raise InvalidInputError(f"kept and truth must have the same length, got {kept.shape} and {truth.shape}")
    tp = int((kept & truth).sum())
    n_kept, n_true = int(kept.sum()), int(truth.sum())
    precision = tp / n_kept if n_kept else math.nan
    recall = tp / n_true if n_true else math.nan
    if n_true == 0 and n_kept == 0:
        f1 = math.nan
    elif math.isnan(precision) or math.isnan(recall) or precision + recall == 0:
        f1 = 0.0
    else:
        f1 = 2 * precision * recall / (precision + recall)
    return PairMetrics(precision, recall, f1, n_kept, tp, n_true, int(kept.size))


def macro_average(metrics: Sequence[PairMetrics]) -> Dict[str, float]:
    """Macro averages over pairs (NaN-mean); ``pairs_*`` count the pairs each mean is over."""
    out: Dict[str, float] = {"pairs": len(metrics)}
    for key in ("precision", "recall", "f1", "num_matches"):
        vals = np.array([getattr(m, key) for m in metrics], dtype=float)
        ok = ~np.isnan(vals)
        out[key] = float(vals[ok].mean()) if ok.any() else math.nan
        out[f"pairs_{key}"] = int(ok.sum())
    return out


def paired_ttest(a: Iterable[float], b: Iterable[float]) -> Dict[str, float]:
    """Paired t-test (``scipy.stats.ttest_rel``) of per-pair values, e.g. F1 of two methods.

    Pairs where either value is NaN are left out. Returns ``t``, ``p`` and ``n``; with fewer
    than 2 pairs or identical values the test is undefined (NaN).
    """
    try:
        from scipy import stats
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("paired_ttest needs SciPy: pip install 'depthguided_torch[eval]'") from exc
    a, b = np.asarray(list(a), float), np.asarray(list(b), float)
    ok = ~(np.isnan(a) | np.isnan(b))
    a, b = a[ok], b[ok]
    if len(a) < 2 or np.allclose(a, b):
        return {"t": math.nan, "p": math.nan, "n": int(len(a))}
    res = stats.ttest_rel(a, b)
    return {"t": float(res.statistic), "p": float(res.pvalue), "n": int(len(a))}


def format_value(value: float, kind: str = "ratio") -> str:
    """Table formatting: ratios as percent with one decimal, F1 with 3 decimals, NaN as "-"."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if kind == "ratio":
        return f"{100 * value:.1f}"
    if kind == "f1":
        return f"{value:.3f}"
    if kind == "count":
        return f"{value:.0f}" if float(value).is_integer() else f"{value:.1f}"
    if kind == "p":
        return f"{value:.2g}"
    return str(value)


def metrics_table(rows: List[Dict[str, object]]) -> str:
    """A Markdown table of rows with keys ``method``, ``precision``, ``recall``, ``f1``, ``num_matches``."""
    lines = ["| Method | Precision (%) | Recall (%) | F1 | Matches |", "|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['method']} | {format_value(r['precision'])} | {format_value(r['recall'])} | "
            f"{format_value(r['f1'], 'f1')} | {format_value(r['num_matches'], 'count')} |"
        )
    return "\n".join(lines)
