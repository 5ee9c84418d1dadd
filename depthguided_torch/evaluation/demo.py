"""The demo: the whole method on the real Middlebury Motorcycle pair (no download needed).

kornia-SIFT matches between the two images, ground-truth labels from the dense disparity,
depth up to scale ``1 / (d + doffs)`` (or the disparity itself), then one table:

- the project's recommended strategy (``strategy="epipolar_local"``, MAGSAC++);
- the peers a user would pick instead: OpenCV's F-MAGSAC++ at 1.5 px (the strongest global peer
  the project measures) and H-MAGSAC++ at the demo threshold (when OpenCV is installed: the demo
  extra brings it);
- the paper's recipe (``strategy="paper"``) for RANSAC, LMedS and MAGSAC++ beside its global
  baseline and its no-depth 2D-local variant, in the shape of the paper's Table 2;

a closing recommendation computed from the table, and the Figure 8 comparison
(TP / FN / FP / TN) of global RANSAC, the paper's recipe and the recommended strategy.
"""

from __future__ import annotations

import os
import time
from typing import Dict, List, Optional

import numpy as np
import torch

from ..core.filter import depth_guided_filter
from ..core.robust import METHODS
from .metrics import metrics_table, pair_metrics
from .middlebury import motorcycle_pair

__all__ = ["run_demo", "VARIANTS", "RECOMMENDED", "recommendation"]

#: The variants of every estimator in the paper's part of the table.
VARIANTS = ("global", "depth-guided", "2D-local")
#: The options of the project's recommended strategy.
RECOMMENDED = {"strategy": "epipolar_local", "method": "magsac++"}
_LABEL = {"ransac": "RANSAC", "lmeds": "LMedS", "magsac++": "MAGSAC++"}
_RECOMMENDED_LABEL = "**epipolar-local MAGSAC++ (recommended)**"


def _peer_rows(pair, threshold: float, seed: int) -> List[Dict[str, object]]:
    """OpenCV's F-MAGSAC++ (1.5 px) and H-MAGSAC++ (``threshold``); none without OpenCV."""
    from .peers import MethodUnavailable, opencv_fundamental, opencv_homography

    rows = []
    try:
        peers = (("OpenCV F-MAGSAC++ 1.5 px (peer)", "peer-f", lambda: opencv_fundamental(pair, 1.5, seed)),
                 (f"OpenCV H-MAGSAC++ {threshold:g} px (peer)", "peer-h",
                  lambda: opencv_homography(pair, threshold, seed, method="usac_magsac")))
        for name, variant, run in peers:
            kept = run()
            rows.append({"method": name, "estimator": "magsac++", "variant": variant,
                         **pair_metrics(kept, pair.truth).as_dict(), "kept": kept})
    except MethodUnavailable:
        return []
    return rows


def recommendation(rows: List[Dict[str, object]]) -> str:
    """One line: which method to use and why, from the table's own F1 values (it says so when a peer wins)."""
    ours = next(r for r in rows if r["variant"] == "recommended")
    paper = max((r for r in rows if r["variant"] == "depth-guided"), key=lambda r: r["f1"])
    peers = [r for r in rows if r["variant"] in ("peer-f", "peer-h")]
    best = max(peers, key=lambda r: r["f1"]) if peers else None
    paper_part = f"the paper's recipe ({paper['method']}, {paper['f1']:.3f})"
    if best is not None and best["f1"] > ours["f1"]:
        return (f"Recommendation: on this pair the peer {best['method'].replace(' (peer)', '')} (F1 {best['f1']:.3f}) "
                f"beats strategy='epipolar_local' ({ours['f1']:.3f}) and {paper_part}.")
    versus = paper_part if best is None else (
        f"{'ties' if best['f1'] == ours['f1'] else 'beats'} the best peer "
        f"({best['method'].replace(' (peer)', '')}, {best['f1']:.3f}) and {paper_part}")
    if best is None:
        versus = "beats " + versus + " (install OpenCV to compare with the peers)"
    return (f"Recommendation: use strategy='epipolar_local' (method='magsac++'): its F1 {ours['f1']:.3f} {versus}; "
            "it keeps the epipolar gate's recall and drops the matches that disagree with their depth-guided neighbours.")


def run_demo(
    out_dir: str = "depthguided_demo",
    *,
    num_features: int = 4000,
    threshold: float = 3.0,
    seed: int = 0,
    depth: str = "inverse",
    device: str = "cpu",
    figure: bool = True,
    peers: Optional[bool] = None,
) -> Dict[str, object]:
    """Run the demo; returns the rows of the table, the recommendation, the figure path and timings.

    ``peers``: run OpenCV's checks (None = when OpenCV is installed).
    """
    t0 = time.perf_counter()
    pair = motorcycle_pair(num_features=num_features, depth=depth)
    t_match = time.perf_counter() - t0
    dev = torch.device(device)
    k0 = torch.from_numpy(pair.kpts0).to(dev)
    k1 = torch.from_numpy(pair.kpts1).to(dev)
    d0 = torch.from_numpy(pair.depth0).to(dev)
    d1 = torch.from_numpy(pair.depth1).to(dev)
    kept: Dict[str, np.ndarray] = {}
    t1 = time.perf_counter()

    def row(name, variant, estimator, **kw):
        out = depth_guided_filter(k0, k1, threshold=threshold, seed=seed, **kw)
        mask = out.inliers.cpu().numpy()
        kept[name] = mask
        return {"method": name, "estimator": estimator, "variant": variant, **pair_metrics(mask, pair.truth).as_dict()}

    rows: List[Dict[str, object]] = [row(_RECOMMENDED_LABEL, "recommended", "magsac++", depth0=d0, depth1=d1, **RECOMMENDED)]
    if peers is None or peers:
        for r in _peer_rows(pair, threshold, seed):
            kept[r["method"]] = r.pop("kept")
            rows.append(r)
    for method in METHODS:
        for variant, kw in (("global", dict(local=False)), ("depth-guided", dict(depth0=d0, depth1=d1)), ("2D-local", {})):
            name = _LABEL[method] if variant == "global" else f"{variant} {_LABEL[method]}"
            rows.append(row(name, variant, method, method=method, **kw))
    t_filter = time.perf_counter() - t1
    os.makedirs(out_dir, exist_ok=True)
    fig_path = None
    if figure:
        from ..viz import plot_match_comparison

        fig_path = os.path.join(out_dir, "motorcycle_tp_fn_fp_tn.png")
        fig = plot_match_comparison(
            pair.image0, pair.image1, pair.kpts0, pair.kpts1, pair.truth,
            kept["RANSAC"], kept["depth-guided RANSAC"], kept[_RECOMMENDED_LABEL],
            names=("global RANSAC", "the paper's recipe: depth-guided RANSAC", "recommended: epipolar-local MAGSAC++"),
            save=fig_path,
        )
        import matplotlib.pyplot as plt

        plt.close(fig)
    return {
        "rows": rows,
        "table": metrics_table(rows),
        "recommendation": recommendation(rows),
        "figure": fig_path,
        "num_putative": int(len(pair.kpts0)),
        "num_true": int(pair.truth.sum()),
        "seconds_matching": t_match,
        "seconds_filtering": t_filter,
        "num_filter_runs": len(rows),
        "depth": depth,
    }
