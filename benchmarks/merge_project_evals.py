"""Replace the project's methods in a committed evaluation by a newer run of them.

A change to the library changes the project's methods only; the peers (OpenCV, PoseLib,
SupeRANSAC, DEGENSAC, AdaLAM, ...) give the same masks on the same pairs. A full regeneration
(``benchmarks/run_evals.sh``) reruns every peer at three thresholds and takes hours on this 2-core
CPU; this script instead takes a run of the project's methods alone on the same dataset and
options (``depthguided eval ... --methods el-magsac++ el-ransac el-2d-magsac++ --out NEW.json``),
checks that it saw the same pairs (names, putative and true match counts) under the same options,
puts its methods' entries (metrics, per-pair rows, pose) in place of the old ones, recomputes the
paired t-tests and the best project method with the harness's own rule, and rewrites the JSON and
its Markdown tables. The merged JSON records which methods were replaced, and by what command.
A peer the committed run does not have yet may come with them (it is added; a peer it has is
refused: the peers' entries change only in a full regeneration).

    python benchmarks/merge_project_evals.py NEW.json benchmarks/results/eval_X.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from depthguided_torch.evaluation.harness import _tests, to_json, to_markdown

#: options that must agree between the two runs (the version may differ: that is the point)
SAME_OPTIONS = ("dataset", "threshold", "seed", "depth_noise", "depth_error", "depth_dir", "num_features", "sift")


def merge(new: dict, old: dict) -> dict:
    """``old`` with the methods of ``new`` in place of its own; raises ``ValueError`` where the
    two runs differ in dataset, options or pairs, or ``new`` holds a peer ``old`` has already (a
    peer new to the evaluation may be added: the others' masks do not move)."""
    for key in SAME_OPTIONS:
        if new["config"].get(key) != old["config"].get(key):
            raise ValueError(f"option {key!r} differs: new {new['config'].get(key)!r}, old {old['config'].get(key)!r}")
    strip = lambda pairs: [(p["name"], p["num_putative"], p["num_true"]) for p in pairs]
    if strip(new["pairs"]) != strip(old["pairs"]):
        raise ValueError("the two runs saw different pairs (names, putative or true match counts)")
    others = [name for name, m in new["methods"].items() if m["group"] != "project" and name in old["methods"]]
    if others:
        raise ValueError(f"new holds peers the committed run has already (a full regeneration reruns them): {others}")
    merged = json.loads(json.dumps(old))
    merged["methods"].update(new["methods"])
    any_depth = any(p.get("has_depth") for p in merged["pairs"])
    merged["tests"], merged["best_project_method"] = _tests(merged["methods"], prefer_2d=not any_depth)
    merged["config"]["version"] = new["config"].get("version")
    merged["regenerated"] = {"methods": sorted(new["methods"]), "command": new["command"]}
    return merged


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("new", help="a run of project methods only (depthguided eval --out)")
    ap.add_argument("old", help="the committed evaluation JSON; rewritten, with its .md beside it")
    args = ap.parse_args(argv)
    with open(args.new) as f:
        new = json.load(f)
    with open(args.old) as f:
        old = json.load(f)
    try:
        merged = merge(new, old)
    except ValueError as exc:
        print(f"merge_project_evals: {args.new} -> {args.old}: {exc}", file=sys.stderr)
        return 2
    with open(args.old, "w") as f:
        f.write(to_json(merged) + "\n")
    md = os.path.splitext(args.old)[0] + ".md"
    if os.path.exists(md):
        with open(md, "w") as f:
            f.write(to_markdown(merged))
    f1 = lambda r, m: r["methods"][m]["summary"]["f1"]
    changes = ", ".join(f"{m} F1 {f1(old, m):.4f} -> {f1(merged, m):.4f}" for m in sorted(new["methods"]) if m in old["methods"])
    print(f"{os.path.basename(args.old)}: {changes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
