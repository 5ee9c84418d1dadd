"""Print the README's headline table from the evaluation JSON files in benchmarks/results/.

    python benchmarks/headline.py
"""

import json
import os

RESULTS = os.path.join(os.path.dirname(__file__), "results")
DATASETS = [
    ("eval_motorcycle_gt", "Motorcycle, GT depth"),
    ("eval_motorcycle_mono_s0.5", "Motorcycle, mono depth S=0.5"),
    ("eval_motorcycle_mono_s1", "Motorcycle, mono depth S=1"),
    ("eval_synthetic20", "Synthetic urban UAV (20)"),
    ("eval_suird", "SUIRD (22, no depth)"),
    ("eval_adelaide", "AdelaideRMF (8, no depth)"),
]
ROWS = ["magsac++", "dg-magsac++", "el-magsac++", "el-ransac", "ransac", "dg-ransac", "cv2-magsac", "seq-ransac",
        "cv2-f-magsac", "cv2-f-magsac@1.5", "adalam"]


def cell(summary):
    if not summary or summary.get("f1") is None:
        return "n/a"
    return f"{100 * summary['precision']:.1f} / {100 * summary['recall']:.1f} / {summary['f1']:.3f}"


def main():
    data = {}
    for name, label in DATASETS:
        path = os.path.join(RESULTS, name + ".json")
        if os.path.exists(path):
            with open(path) as f:
                data[label] = json.load(f)["methods"]
    print("| method (P % / R % / F1) | " + " | ".join(data) + " |")
    print("|---|" + "---|" * len(data))
    for key in ROWS:
        label = next((d[key]["label"] for d in data.values() if key in d), key)
        print(f"| {label} | " + " | ".join(cell(d.get(key, {}).get("summary")) for d in data.values()) + " |")


if __name__ == "__main__":
    main()
