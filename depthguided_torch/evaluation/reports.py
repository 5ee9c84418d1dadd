"""The evaluation's outputs: JSON, the Markdown tables of the paper (Tables 1-6 and notes) and
the Figure 8 comparison per pair, from the result :func:`~depthguided_torch.evaluation.harness.evaluate`
returns."""

from __future__ import annotations

import json
import math
import os
from typing import List, Optional

import numpy as np

from ..batch import atomic_write
from .methods import ESTIMATOR_LABELS, ESTIMATORS, VARIANT_PREFIXES
from .metrics import format_value
from .pose import POSE_THRESHOLDS

__all__ = ["json_safe", "save_figures", "to_json", "to_markdown"]


def json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    return obj


def to_json(result: dict) -> str:
    """The result as JSON (NaN as ``null``, kept masks left out)."""
    return json.dumps(json_safe({k: v for k, v in result.items() if k != "masks"}), indent=1)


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
    names = [p + est for p in VARIANT_PREFIXES.values() if p + est in methods]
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
    for m in result["methods"].values():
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
    for i, est in enumerate(ESTIMATORS):
        t = _family_table(result, est)
        if t:
            out += ["", f"## Table {3 + i}: {ESTIMATOR_LABELS[est]} per pair (P, R in %, # = matches kept)", ""] + t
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
    for est in ESTIMATORS:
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
