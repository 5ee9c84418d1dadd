"""Evaluations on hard scene sets drawn after the defaults were fixed (issues 14 and 17 on held-out scenes).

The committed evaluations that ``benchmarks/goal.py`` reads (hard seeds 1000- and 2000-) are the
sets the strategy's and the verification's defaults were found on. This script evaluates sets
nobody tuned on, the same way: for every spec (default ``synthetic-hard:20@8000``, ``@9000``, ``@10000`` and ``@11000``,
first drawn in sessions 27 and 31), with exact depth and with ``--depth-error monocular``, at evaluation
seeds ``--seeds`` (default 0, 1, 2), the recommended strategy with and without depth
(``el-magsac++``, ``el-2d-magsac++``), the verification (``verify``, ``verify-2d``) and every
peer of the harness at 1.0 / 1.5 / 3.0 px, exactly as ``depthguided eval --methods ...`` would
(``evaluation.harness.evaluate``; a dataset is rendered once for all its seeds). It writes
``eval_<set>[_monocular][_seed<S>].json`` into ``--results`` (default
``benchmarks/results/heldout``), the sets' ambiguity verdicts as ``hard_ambiguity.json`` there
(``evaluation.ambiguity.rigid_alternative``, as ``benchmarks/hard_ambiguity.py``), then runs
``goal.py --held-out`` on that folder: the goal tables of issue 17 (F1 against the best peer at
its best threshold, depth against no depth) and issue 14 (pose AUC@10 of the verification against
OpenCV's F / E MAGSAC++), on all pairs and on the decidable ones.

    python benchmarks/run_heldout_evals.py [--specs synthetic-hard:20@8000 ...] [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))  # this checkout's package

#: the sets drawn for the check (8000- and 9000- in session 27, 10000- and 11000- in session 31): never looked at before
DEFAULT_SPECS = ("synthetic-hard:20@8000", "synthetic-hard:20@9000", "synthetic-hard:20@10000", "synthetic-hard:20@11000")
#: the command line's defaults (depthguided eval --num-features, --sift)
NUM_FEATURES, SIFT = 4000, "kornia"
#: the project's methods evaluated beside every peer
PROJECT_METHODS = ("el-magsac++", "el-2d-magsac++", "verify", "verify-2d")


def result_name(spec: str, depth_error, seed: int) -> str:
    """``eval_synthetic_hard20_8000[_monocular][_seed<S>]`` for ``synthetic-hard:20@8000``."""
    hit = re.fullmatch(r"synthetic-hard:(\d+)@(\d+)", spec)
    if not hit:
        raise SystemExit(f"run_heldout_evals: --specs takes synthetic-hard:N@SEED specs, got {spec!r}")
    name = f"eval_synthetic_hard{hit.group(1)}_{hit.group(2)}" + ("_monocular" if depth_error else "")
    return name + (f"_seed{seed}" if seed else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--specs", nargs="+", default=list(DEFAULT_SPECS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="evaluation seeds (the robust fits' seed)")
    ap.add_argument("--methods", default=",".join((*PROJECT_METHODS, "peers")), help="methods, as depthguided eval --methods")
    ap.add_argument("--results", default=os.path.join(HERE, "results", "heldout"))
    args = ap.parse_args(argv)

    import depthguided_torch
    from depthguided_torch.evaluation import harness as E
    from depthguided_torch.evaluation.ambiguity import rigid_alternative
    from depthguided_torch.evaluation.datasets import load_dataset
    from depthguided_torch.evaluation.depth_errors import with_depth_error

    os.makedirs(args.results, exist_ok=True)
    methods = [m.name for m in E.resolve_methods([args.methods])]
    ambiguity = {"command": "rigid_alternative(pair) of every pair (benchmarks/run_heldout_evals.py)", "threshold": 1.5, "runs": 3,
                 "datasets": {}}
    known = os.path.join(args.results, "hard_ambiguity.json")
    if os.path.exists(known):  # the verdicts of sets evaluated before stay (a run of other --specs adds to them)
        with open(known) as f:
            ambiguity["datasets"].update(json.load(f).get("datasets", {}))
    for spec in args.specs:
        for seed in args.seeds:
            result_name(spec, None, seed)  # a bad spec fails before the rendering
        pairs = load_dataset(spec, num_features=NUM_FEATURES, sift=SIFT)
        ambiguity["datasets"][spec] = {p.name: rigid_alternative(p) for p in pairs}
        for depth_error in (None, "monocular"):
            # the error model's seeds are the scenes' (as load_dataset(depth_error=...) draws them)
            data = pairs if depth_error is None else [with_depth_error(p, depth_error, seed=p.meta.get("seed", 0)) for p in pairs]
            for seed in args.seeds:
                res = E.evaluate(data, methods, threshold=3.0, seed=seed, progress=lambda line: print(line, file=sys.stderr))
                opts = (f" --depth-error {depth_error}" if depth_error else "") + (f" --seed {seed}" if seed else "")
                cfg = {"dataset": spec, "threshold": 3.0, "seed": seed, "depth_noise": None, "depth_error": depth_error,
                       "depth_dir": None, "version": depthguided_torch.__version__, "num_features": NUM_FEATURES, "sift": SIFT}
                out = {"dataset": spec, "command": f"depthguided eval --dataset {spec}{opts} --methods {','.join(methods)}",
                       "config": cfg, **res}
                path = os.path.join(args.results, result_name(spec, depth_error, seed) + ".json")
                with open(path, "w") as f:
                    f.write(E.to_json(out) + "\n")
                print(f"-> {path}", file=sys.stderr)
    with open(os.path.join(args.results, "hard_ambiguity.json"), "w") as f:
        json.dump(ambiguity, f, indent=1, default=float)
    return subprocess.run([sys.executable, os.path.join(HERE, "goal.py"), "--held-out", args.results], check=False).returncode


if __name__ == "__main__":
    sys.exit(main())
