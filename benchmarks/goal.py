"""Issue 17's goal, checked on the committed evaluation results (benchmarks/results/eval_*.json).

    python benchmarks/goal.py            # prints Markdown tables, writes results/goal.json
    python benchmarks/goal.py DIR        # the eval_*.json of another folder (writes DIR/goal.json)
    python benchmarks/goal.py --held-out # the held-out sets (results/heldout: benchmarks/run_heldout_evals.py, Oxford graf)

Goal: on every dataset the recommended strategy (``el-magsac++``: ``strategy="epipolar_local"``,
MAGSAC++) reaches an F1 at least that of the best peer *at its best threshold for that dataset*
(the threshold a user would have tuned). Each peer family (OpenCV F / H MAGSAC++, PoseLib,
DEGENSAC, SupeRANSAC F / H, ...) is registered at 1.0, 1.5 and 3.0 px (``<name>@<t>``); peers
without a fixed threshold ran at the result's common threshold; AdaLAM has none of its own.
Stochastic peers without a seed (SupeRANSAC) are already averaged over their runs per pair by the
harness (the ``runs`` field of the result), so their best threshold is picked on the mean.

Macro averages over pairs, 4 decimals. "delta" is ours minus the best peer; "pairs +/=/-" counts
the pairs where ours has a higher, equal or lower F1 than that peer at that threshold.

A dataset may have runs at several evaluation seeds (``NAME.json`` at seed 0, ``NAME_seed1.json``,
``NAME_seed2.json``, ...: ``depthguided eval --seed S``): every method's summary, per-pair values
and pose AUC are then the means over those runs (:func:`merge_seeds`), so that a peer's best
threshold and the verdicts are read off the means, not off one seed's luck; the tables give the
number of seeds and the range of ours over them.
"""

import argparse
import json
import math
import os
import re
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))  # this checkout's package

from depthguided_torch.evaluation.pose import pose_auc

RESULTS = os.path.join(os.path.dirname(__file__), "results")
#: benchmarks/hard_ambiguity.py's verdicts: the pairs where another rigid motion explains as many matches as the true one
AMBIGUITY = "hard_ambiguity.json"
DATASETS = [
    ("eval_motorcycle_gt", "Motorcycle, GT depth"),
    ("eval_motorcycle_mono_s0.25", "Motorcycle, mono depth S=0.25"),
    ("eval_motorcycle_mono_s0.5", "Motorcycle, mono depth S=0.5"),
    ("eval_motorcycle_mono_s1", "Motorcycle, mono depth S=1"),
    ("eval_motorcycle_monocular", "Motorcycle, --depth-error monocular"),
    ("eval_synthetic20", "Synthetic urban UAV (20)"),
    ("eval_synthetic20_mono_s0.5", "Synthetic urban UAV (20), mono depth S=0.5"),
    ("eval_synthetic20_monocular", "Synthetic urban UAV (20), --depth-error monocular"),
    ("eval_suird", "SUIRD (no depth)"),
    ("eval_adelaide", "AdelaideRMF (no depth)"),
    ("eval_synthetic_hard20_1000", "Hard urban UAV (20, seeds 1000-), exact depth"),
    ("eval_synthetic_hard20_2000", "Hard urban UAV (20, seeds 2000-), exact depth"),
    ("eval_synthetic_hard20_2000_monocular", "Hard urban UAV (20, seeds 2000-), --depth-error monocular"),
]
#: ``--held-out``: the sets nobody tuned on, in results/heldout: the hard sets drawn after the defaults were fixed
#: (benchmarks/run_heldout_evals.py writes them) and a real planar scene (Oxford graf, session 28)
HELDOUT = [
    ("eval_synthetic_hard20_8000", "Hard urban UAV (20, seeds 8000-, held out), exact depth"),
    ("eval_synthetic_hard20_8000_monocular", "Hard urban UAV (20, seeds 8000-, held out), --depth-error monocular"),
    ("eval_synthetic_hard20_9000", "Hard urban UAV (20, seeds 9000-, held out), exact depth"),
    ("eval_synthetic_hard20_9000_monocular", "Hard urban UAV (20, seeds 9000-, held out), --depth-error monocular"),
    # session 31: two more sets nobody had looked at
    ("eval_synthetic_hard20_10000", "Hard urban UAV (20, seeds 10000-, held out), exact depth"),
    ("eval_synthetic_hard20_10000_monocular", "Hard urban UAV (20, seeds 10000-, held out), --depth-error monocular"),
    ("eval_synthetic_hard20_11000", "Hard urban UAV (20, seeds 11000-, held out), exact depth"),
    ("eval_synthetic_hard20_11000_monocular", "Hard urban UAV (20, seeds 11000-, held out), --depth-error monocular"),
    # session 28: `depthguided eval --dataset oxford:../shared/data/oxford_graf [--seed 1|2]`, a real planar scene
    ("eval_oxford_graf", "Oxford graf (2 pairs, planar, no depth, held out)"),
]
OURS = "el-magsac++"
OURS_2D = "el-2d-magsac++"  # the same strategy without depth (issue 17's depth goal)
#: the verification (sfm.verify_pairs: the filter, then with the pair's intrinsics COLMAP's rules and the
#: calibrated search of E), with and without depth: issue 14's verifier
VERIFY, VERIFY_2D = "verify", "verify-2d"
#: issue 14's pose references: OpenCV's F-MAGSAC++ and E-MAGSAC++ (the harness's one essential-matrix
#: estimator runs on every method's kept matches)
POSE_REFERENCES_F = ("cv2-f-magsac@1.5", "cv2-f-magsac")
POSE_REFERENCES_E = ("cv2-e-magsac@1", "cv2-e-magsac@1.5", "cv2-e-magsac@3")
#: peer families that use the pairs' intrinsics: not compared with the filter (it takes none), only with the
#: verification, which does
CALIBRATED_FAMILIES = ("OpenCV MAGSAC++ (E)",)
#: peers with no pixel threshold of their own (the common one is unused)
THRESHOLD_FREE = {"adalam"}


def _threshold(name, m, common):
    """The threshold a peer ran at: its fixed one, the ``@t`` of its name (results written before the
    field existed), the common one, or None for threshold-free peers."""
    if m.get("threshold") is not None:
        return float(m["threshold"])
    hit = re.search(r"@([0-9.]+)$", name)
    if hit:
        return float(hit.group(1))
    return None if name in THRESHOLD_FREE else float(common)


def _family(name, m):
    if m.get("family"):
        return m["family"]
    return re.sub(r", [0-9.]+ px\)$", ")", m["label"])


def peer_families(result):
    """``family -> [(threshold, name, summary)]`` of the result's peers that ran."""
    fams = {}
    for name, m in result["methods"].items():
        f1 = m["summary"].get("f1")
        if m["group"] != "peer" or f1 is None or (isinstance(f1, float) and math.isnan(f1)):
            continue
        fams.setdefault(_family(name, m), []).append((_threshold(name, m, result["threshold"]), name, m))
    return fams


def _seed_files(results, name):
    """``NAME.json`` and its ``NAME_seed<S>.json`` runs in ``results``, seed 0 first (existing only)."""
    runs = sorted((int(m.group(1)), f) for f in os.listdir(results)
                  if (m := re.fullmatch(re.escape(name) + r"_seed(\d+)\.json", f)))
    first = [name + ".json"] if os.path.exists(os.path.join(results, name + ".json")) else []
    return [os.path.join(results, f) for f in first + [f for _, f in runs]]


def _mean(values):
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else None


def _mean_dicts(dicts, keys):
    return {k: _mean([d.get(k) for d in dicts]) for k in keys if any(k in d for d in dicts)}


def merge_seeds(results):
    """One result from runs of the same dataset at several seeds: for every method that ran in
    all of them, the summary's precision / recall / F1, each pair's and the pose AUCs are means over
    the runs; ``seeds`` lists the runs' seeds, ``ours_by_seed`` our F1 and AUC@10 in each run."""
    if len(results) == 1:
        return {**results[0], "seeds": [results[0].get("seed", 0)]}
    keys = ("precision", "recall", "f1")
    methods = {}
    for name, m in results[0]["methods"].items():
        runs = [r["methods"].get(name) for r in results]
        if any(x is None for x in runs):
            continue
        merged = {**m, "summary": {**m["summary"], **_mean_dicts([x["summary"] for x in runs], keys)},
                  "per_pair": [_mean_dicts([x["per_pair"][i] or {} for x in runs], keys) if m["per_pair"][i] else m["per_pair"][i]
                               for i in range(len(m["per_pair"]))]}
        if all((x.get("pose") or {}).get("auc") for x in runs):
            merged["pose"] = {**m["pose"], "auc": _mean_dicts([x["pose"]["auc"] for x in runs], m["pose"]["auc"])}
        methods[name] = merged
    ours = [(r["methods"][OURS]["summary"]["f1"], _auc10(r["methods"][OURS])) for r in results if OURS in r["methods"]]
    return {**results[0], "methods": methods, "seeds": [r.get("seed", 0) for r in results], "ours_by_seed": ours}


def _pairs_vs(a, b):
    wins = ties = losses = 0
    for x, y in zip(a, b):
        if x is None or y is None or x.get("f1") is None or y.get("f1") is None:
            continue
        wins += x["f1"] > y["f1"]
        ties += x["f1"] == y["f1"]
        losses += x["f1"] < y["f1"]
    return [wins, ties, losses]


def check(result, ours_name=OURS, calibrated=False):
    """The goal on one dataset's result: ours against every peer family at its best threshold
    (``calibrated``: the families of :data:`CALIBRATED_FAMILIES` too; else without them)."""
    methods = result["methods"]
    ours = methods[ours_name]
    families = {}
    for fam, rows in peer_families(result).items():
        if fam in CALIBRATED_FAMILIES and not calibrated:
            continue
        t, name, m = max(rows, key=lambda r: r[2]["summary"]["f1"])
        families[fam] = {"method": name, "threshold": t, "f1": m["summary"]["f1"], "runs": m.get("runs", 1),
                         "precision": m["summary"]["precision"], "recall": m["summary"]["recall"],
                         "by_threshold": {("own" if tt is None else f"{tt:g}"): mm["summary"]["f1"] for tt, _, mm in rows}}
    best = max(families, key=lambda f: families[f]["f1"])
    peer = families[best]
    delta = ours["summary"]["f1"] - peer["f1"]
    return {"ours": ours["summary"], "best_peer": best, "best_peer_method": peer["method"],
            "best_peer_threshold": peer["threshold"], "best_peer_f1": peer["f1"], "delta": delta,
            "status": "met" if delta >= 0 else "missed",
            "pairs": _pairs_vs(ours["per_pair"], methods[peer["method"]]["per_pair"]), "families": families}


def _auc10(m):
    pose = m.get("pose") or {}
    auc = pose.get("auc") or {}
    return auc.get("10")


def pose_check(result):
    """Pose AUC@10 of ours (the filter) and the verification, each with and without depth, against
    OpenCV's F-MAGSAC++ and E-MAGSAC++ (each at its best threshold) and the best peer by AUC@10;
    None for a dataset without poses."""
    methods = result["methods"]
    if _auc10(methods[OURS]) is None:
        return None
    peers = {n: _auc10(m) for n, m in methods.items() if m["group"] == "peer" and _auc10(m) is not None}
    best = max(peers, key=peers.get)
    best_of = lambda names: max((n for n in names if n in peers), key=peers.get, default=None)
    ref_f, ref_e = best_of(POSE_REFERENCES_F), best_of(POSE_REFERENCES_E)
    ref = best_of([n for n in (ref_f, ref_e) if n])
    auc = lambda name: _auc10(methods[name]) if name in methods else None
    verdict = lambda value: None if ref is None or value is None else ("met" if value >= peers[ref] else "missed")
    return {"ours": auc(OURS), "ours_2d": auc(OURS_2D), "verify": auc(VERIFY), "verify_2d": auc(VERIFY_2D),
            "reference": ref, "reference_auc": peers.get(ref), "opencv_f": peers.get(ref_f), "opencv_e": peers.get(ref_e),
            "best_peer": best, "best_peer_auc": peers[best],
            "f1_2d": methods[OURS_2D]["summary"]["f1"] if OURS_2D in methods else None,
            "status_vs_reference": verdict(auc(OURS)), "status_verify_vs_reference": verdict(auc(VERIFY))}


def _t(t):
    return "own" if t is None else f"{t:g} px"


def _print_table(intro: str, header: str, align: str, rows) -> None:
    """A Markdown table after a blank line, its intro and a blank line: ``header`` the cells'
    names joined by `` | ``, ``align`` their alignment rows (``---`` / ``---:``), ``rows`` the
    lines of cells."""
    print(f"\n{intro}\n")
    print(f"| {header} |")
    print(f"|{align}|")
    for row in rows:
        print(f"| {row} |")


def ambiguous_pairs(results):
    """``dataset spec -> set of pair names`` that support cannot decide (``AMBIGUITY`` in
    ``results``, else in the committed results; empty without it)."""
    for folder in (results, RESULTS):
        path = os.path.join(folder, AMBIGUITY)
        if os.path.exists(path):
            with open(path) as f:
                data = json.load(f)["datasets"]
            return {spec: {name for name, r in rows.items() if r["ambiguous"]} for spec, rows in data.items()}
    return {}


def decidable_subset(result, ambiguous):
    """``result`` on its pairs not named in ``ambiguous``: every method's per-pair values, its
    summary (macro means, as the harness's) and its pose AUC (from the per-pair errors) on them."""
    keep = [i for i, p in enumerate(result["pairs"]) if p["name"] not in ambiguous]
    methods = {}
    for name, m in result["methods"].items():
        per_pair = [m["per_pair"][i] for i in keep]
        summary = {**m["summary"], "pairs": len([x for x in per_pair if x])}
        for key in ("precision", "recall", "f1", "num_matches"):
            summary[key] = _mean([x.get(key) for x in per_pair if x])
        entry = {**m, "per_pair": per_pair, "summary": summary}
        pose = m.get("pose") or {}
        if pose.get("per_pair"):
            errors = [pose["per_pair"][i]["error"] for i in keep]
            errors = [math.inf if e is None else float(e) for e in errors]
            entry["pose"] = {**pose, "pairs": len(errors), "per_pair": [pose["per_pair"][i] for i in keep],
                             "auc": dict(zip(("5", "10", "20"), pose_auc(errors, (5.0, 10.0, 20.0))))}
        methods[name] = entry
    return {**result, "pairs": [result["pairs"][i] for i in keep], "methods": methods}


def main(results=RESULTS, datasets=None):
    """The goal tables of the evaluations ``datasets`` (``(file name, label)`` pairs; None:
    :data:`DATASETS`) in the folder ``results``; writes ``results/goal.json``."""
    rows = {}
    ambiguity = ambiguous_pairs(results)
    for name, label in DATASETS if datasets is None else datasets:
        runs = []
        for path in _seed_files(results, name):
            with open(path) as f:
                runs.append(json.load(f))
        runs = [r for r in runs if OURS in r["methods"]]
        if runs:
            result = merge_seeds(runs)
            rows[label] = check(result)
            rows[label]["pose"] = pose_check(result)
            rows[label]["seeds"] = result["seeds"]
            rows[label]["ours_by_seed"] = result.get("ours_by_seed")
            if VERIFY in result["methods"]:
                rows[label]["verify"] = check(result, VERIFY, calibrated=True)
            ambiguous = ambiguity.get((runs[0].get("config") or {}).get("dataset"), set())
            if ambiguous:
                subset = merge_seeds([decidable_subset(r, ambiguous) for r in runs])
                rows[label]["decidable"] = {**check(subset), "pose": pose_check(subset), "ambiguous": sorted(ambiguous),
                                            "pairs_total": len(result["pairs"]), "pairs_kept": len(subset["pairs"])}
    print("| dataset | seeds | ours F1 (epipolar-local MAGSAC++) | best peer | its threshold | its F1 | delta | pairs +/=/- | goal |")
    print("|---|---:|---:|---|---:|---:|---:|---|---|")
    for label, r in rows.items():
        spread = ""
        if r.get("ours_by_seed"):
            f1s = [f for f, _ in r["ours_by_seed"]]
            spread = f" ({min(f1s):.4f}-{max(f1s):.4f})"
        print(f"| {label} | {len(r['seeds'])} | {r['ours']['f1']:.4f}{spread} | {r['best_peer']} | {_t(r['best_peer_threshold'])} | "
              f"{r['best_peer_f1']:.4f} | {r['delta']:+.4f} | {'/'.join(map(str, r['pairs']))} | {r['status']} |")
    fams = sorted({f for r in rows.values() for f in r["families"]})
    if fams:
        print("\nEach peer at its best threshold (F1 @ threshold; SupeRANSAC: mean of its runs per pair):\n")
        print("| peer | " + " | ".join(rows) + " |")
        print("|---|" + "---:|" * len(rows))
        for f in fams:
            cells = [(f"{r['families'][f]['f1']:.4f} @ {_t(r['families'][f]['threshold'])}" if f in r["families"] else "-")
                     for r in rows.values()]
            print(f"| {f} | " + " | ".join(cells) + " |")
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"

    def pose_row(label, p):
        f1_2d = "" if p["f1_2d"] is None else f" ({p['f1_2d']:.4f})"
        by_seed = [a for _, a in rows[label].get("ours_by_seed") or [] if a is not None]
        spread = f" ({pct(min(by_seed))}-{pct(max(by_seed))})" if by_seed else ""
        return (f"{label} | {len(rows[label]['seeds'])} | {pct(p['ours'])}{spread} | {pct(p['ours_2d'])}{f1_2d} | "
                f"{pct(p['verify'])} | {pct(p['verify_2d'])} | {pct(p['opencv_f'])} | {pct(p['opencv_e'])} | "
                f"{p['best_peer']} | {pct(p['best_peer_auc'])} | {p['status_vs_reference']} | {p['status_verify_vs_reference'] or '-'}")

    def decidable_row(label, d):
        p = d["pose"] or {}
        return (f"{label} | {d['pairs_kept']} of {d['pairs_total']} | {d['ours']['f1']:.4f} | {d['best_peer']} | "
                f"{_t(d['best_peer_threshold'])} | {d['best_peer_f1']:.4f} | {d['delta']:+.4f} | {d['status']} | "
                f"{pct(p.get('ours'))} | {pct(p.get('verify'))} | {pct(p.get('reference_auc'))} | "
                f"{p.get('status_vs_reference') or '-'} | {p.get('status_verify_vs_reference') or '-'}")

    def verify_row(label, v):
        return (f"{label} | {v['ours']['f1']:.4f} | {v['best_peer']} | {_t(v['best_peer_threshold'])} | "
                f"{v['best_peer_f1']:.4f} | {v['delta']:+.4f} | {v['status']}")

    tables = [  # (the key of a dataset's row, intro, header, alignment, one row)
        ("pose", ("Pose AUC@10 (%; one essential-matrix estimator on every method's kept matches), datasets with poses; "
                  "the verdicts against the better of OpenCV's F-MAGSAC++ (1.5 / 3 px) and E-MAGSAC++ (1 / 1.5 / 3 px):"),
         ("dataset | seeds | ours (filter) | ours without depth (F1) | verify | verify 2D | OpenCV F | OpenCV E | "
          "best peer | its AUC@10 | ours vs OpenCV | verify vs OpenCV"), "---|---:|---:|---:|---:|---:|---:|---:|---|---:|---|---", pose_row),
        ("verify", ("The verification (depthguided verify: the filter, then with the pair's intrinsics COLMAP's rules and the "
                    "calibrated search of E) against every peer at its best threshold, the calibrated ones (OpenCV E) included:"),
         "dataset | verify F1 | best peer | its threshold | its F1 | delta | goal", "---|---:|---|---:|---:|---:|---", verify_row),
        ("decidable", ("The same on the decidable pairs only (benchmarks/hard_ambiguity.py: the pairs left out hold a rigid motion "
                       "other than the true one that explains at least as many matches, which support cannot tell from the truth):"),
         ("dataset | pairs | ours F1 | best peer | its threshold | its F1 | delta | goal | ours AUC@10 | verify AUC@10 | "
          "OpenCV F / E AUC@10 | ours vs OpenCV | verify vs OpenCV"), "---|---:|---:|---|---:|---:|---:|---|---:|---:|---:|---|---",
         decidable_row),
    ]
    for key, intro, header, align, row in tables:
        picked = {label: r[key] for label, r in rows.items() if r.get(key)}
        if picked:
            _print_table(intro, header, align, [row(label, v) for label, v in picked.items()])
    with open(os.path.join(results, "goal.json"), "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="?", default=None,
                    help="folder of the eval_*.json (goal.json is written there; default results/, with --held-out results/heldout/)")
    ap.add_argument("--held-out", action="store_true", help="the held-out sets (HELDOUT) instead of DATASETS")
    args = ap.parse_args()
    folder = args.results or (os.path.join(RESULTS, "heldout") if args.held_out else RESULTS)
    main(folder, HELDOUT if args.held_out else None)
