"""Issue 8's goal, checked on the committed evaluation results (benchmarks/results/eval_*.json).

    python benchmarks/goal.py            # prints a Markdown table, writes results/goal.json

Goal: the project's epipolar-local mode reaches an F1 at least as high as the best peer's, with
precision no lower than that peer's minus 0.5 points; on near-planar data (SUIRD) it also stays
within 0.01 F1 of the global baseline. Macro averages over pairs, 4 decimals (the README's tables
round to 3). "pairs +/=/-": pairs where ours has a higher, equal or lower F1 than that peer.
"""

import json
import os

RESULTS = os.path.join(os.path.dirname(__file__), "results")
DATASETS = [
    ("eval_motorcycle_gt", "Motorcycle, GT depth", False),
    ("eval_motorcycle_mono_s0.25", "Motorcycle, mono depth S=0.25", False),
    ("eval_motorcycle_mono_s0.5", "Motorcycle, mono depth S=0.5", False),
    ("eval_motorcycle_mono_s1", "Motorcycle, mono depth S=1", False),
    ("eval_synthetic20", "Synthetic urban UAV (20)", False),
    ("eval_synthetic20_mono_s0.5", "Synthetic urban UAV (20), mono depth S=0.5", False),
    ("eval_suird", "SUIRD (no depth)", True),
    ("eval_adelaide", "AdelaideRMF (no depth)", False),
]
OURS = "el-magsac++"
GLOBAL = "magsac++"


def check(methods, near_planar):
    ours = methods[OURS]["summary"]
    peers = {k: m for k, m in methods.items() if m["group"] == "peer" and m["summary"].get("f1") is not None}
    best = max(peers, key=lambda k: peers[k]["summary"]["f1"])
    peer = peers[best]["summary"]
    ok = ours["f1"] >= peer["f1"] and ours["precision"] >= peer["precision"] - 0.005
    if near_planar:
        ok = ok and ours["f1"] >= methods[GLOBAL]["summary"]["f1"] - 0.01
    a, b = methods[OURS]["per_pair"], peers[best]["per_pair"]
    wins = sum(x["f1"] > y["f1"] for x, y in zip(a, b))
    ties = sum(x["f1"] == y["f1"] for x, y in zip(a, b))
    status = "met" if ok else "missed"
    if ok and ours["f1"] == peer["f1"]:
        status = "met (tie)"
    return {"ours": ours, "best_peer": best, "best_peer_label": peers[best]["label"], "peer": peer, "status": status,
            "global_f1": methods[GLOBAL]["summary"]["f1"], "pairs": [wins, ties, len(a) - wins - ties]}


def main():
    rows = {}
    for name, label, near_planar in DATASETS:
        path = os.path.join(RESULTS, name + ".json")
        if os.path.exists(path):
            with open(path) as f:
                rows[label] = check(json.load(f)["methods"], near_planar)
    fmt = lambda s: f"{100 * s['precision']:.2f} / {100 * s['recall']:.2f} / {s['f1']:.4f}"
    print(f"| data | epipolar-local MAGSAC++ (P / R / F1) | best peer | peer P / R / F1 | pairs +/=/- | goal |")
    print("|---|---|---|---|---|---|")
    for label, r in rows.items():
        print(f"| {label} | {fmt(r['ours'])} | {r['best_peer_label']} | {fmt(r['peer'])} | {'/'.join(map(str, r['pairs']))} | {r['status']} |")
    with open(os.path.join(RESULTS, "goal.json"), "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
