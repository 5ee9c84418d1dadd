"""Rerun the project's methods on the committed evaluations and merge them in (peers kept).

For a change to the library, which leaves the peers' masks alone: each committed
``benchmarks/results/eval_*.json`` names its dataset and options in ``config``; the dataset is
loaded once per (dataset, depth options) however many evaluation seeds use it (rendering the
synthetic scenes is most of a run), the project's methods are evaluated on it exactly as
``depthguided eval --methods ...`` would (the same ``evaluation.harness.evaluate``), and
``merge_project_evals.py`` puts them in place of the old entries (it checks the pairs, redoes the
t-tests and the tables). Then ``goal.py`` rewrites the goal table.

    python benchmarks/run_project_evals.py                      # every committed evaluation, project methods
    python benchmarks/run_project_evals.py --methods el-magsac++,el-ransac,el-2d-magsac++ eval_synthetic20 ...
    python benchmarks/run_project_evals.py --methods verify,cv2-e-magsac@1 eval_synthetic20   # a peer new to them is added

``benchmarks/run_evals.sh`` regenerates everything, peers included (hours on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="evaluations (eval_synthetic20 ...); default: every eval_*.json with a config")
    ap.add_argument("--methods", default="project", help="project methods to rerun, comma separated (default: all of them)")
    ap.add_argument("--results", default=RESULTS, help="the folder of the committed evaluations")
    args = ap.parse_args(argv)

    import depthguided_torch
    from depthguided_torch.evaluation import harness as E
    from depthguided_torch.evaluation.datasets import load_dataset

    names = args.names or sorted(os.path.basename(f)[:-5] for f in glob.glob(os.path.join(args.results, "eval_*.json")))
    methods = [m.name for m in E.resolve_methods([m for m in args.methods.split(",") if m])]
    runs = []
    for name in names:
        path = os.path.join(args.results, name + ".json")
        with open(path) as f:
            result = json.load(f)
        cfg = result.get("config")
        if not cfg or "sweep" in result:
            print(f"{name}: skipped (no config, or a depth-range sweep)")
            continue
        runs.append((tuple(cfg.get(k) for k in ("dataset", "depth_noise", "depth_error", "depth_dir", "num_features", "sift")), name, cfg))
    first = {}
    for key, _, _ in runs:
        first.setdefault(key, len(first))
    runs.sort(key=lambda r: first[r[0]])  # the runs of one dataset together: it is loaded once
    loaded, failed = {}, []
    tmp = tempfile.mkdtemp()
    for key, name, cfg in runs:
        path = os.path.join(args.results, name + ".json")
        if key not in loaded:
            extra = {k: cfg[k] for k in ("num_features", "sift") if cfg.get(k) is not None}
            loaded = {key: load_dataset(cfg["dataset"], depth_noise=cfg.get("depth_noise"), depth_error=cfg.get("depth_error"),
                                        depth_dir=cfg.get("depth_dir"), **extra)}  # one dataset in memory at a time
        res = E.evaluate(loaded[key], methods, threshold=cfg["threshold"], seed=cfg["seed"])
        opts = "".join(f" --{k.replace('_', '-')} {cfg[k]}" for k in ("depth_noise", "depth_error", "depth_dir", "seed") if cfg.get(k))
        out = {"dataset": cfg["dataset"], "command": f"depthguided eval --dataset {cfg['dataset']}{opts} --methods {' '.join(methods)}",
               "config": {**cfg, "version": depthguided_torch.__version__}, **res}
        new = os.path.join(tmp, name + ".json")
        with open(new, "w") as f:
            f.write(E.to_json(out) + "\n")
        if subprocess.run([sys.executable, os.path.join(HERE, "merge_project_evals.py"), new, path], check=False).returncode:
            failed.append(name)
    subprocess.run([sys.executable, os.path.join(HERE, "goal.py"), args.results], check=False)
    if failed:
        print(f"run_project_evals: failed: {failed}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
