"""What the verification benchmarks against ``pycolmap.verify_matches`` share: the interleaved,
median-of-runs timing of several verifiers on copies of one COLMAP database, and the JSON they
write (``bench_verify_aerial.py``, ``bench_verify_unrelated.py``)."""

from __future__ import annotations

import json
import os
import platform
import shutil
import time

import numpy as np

COLMAP = "pycolmap.verify_matches"


def run_verifier(path: str, pairs_txt: str, kwargs) -> None:
    """``pycolmap.verify_matches`` (``kwargs`` None) or ``dg.verify_colmap_database(**kwargs)`` on ``path``."""
    if kwargs is None:
        import pycolmap

        pycolmap.verify_matches(path, pairs_txt)
    else:
        import depthguided_torch as dg

        dg.verify_colmap_database(path, progress=False, **kwargs)


def time_verifiers(runs: dict, base: str, pairs_txt: str, work: str, repeats: int, score, tag: str = "") -> dict:
    """Run every verifier of ``runs`` (label -> None for pycolmap, or ``verify_colmap_database``'s
    options) ``repeats`` times on fresh copies of the database ``base``, interleaved (a slow phase
    of the machine hits every verifier); ``score(path)`` of each verifier's first run (ours repeat
    their geometries bit for bit; pycolmap's RANSAC draws anew, its first run counts). Returns
    ``{label: {**score, verify_s (the median), verify_s_runs, time_ratio_vs_colmap}}``."""
    times = {label: [] for label in runs}
    rows = {}
    for repeat in range(repeats):
        for i, (label, kwargs) in enumerate(runs.items()):
            path = os.path.join(work, f"{tag}_{i}_{repeat}.db")
            shutil.copy(base, path)
            t = time.perf_counter()
            run_verifier(path, pairs_txt, kwargs)
            times[label].append(time.perf_counter() - t)
            if repeat == 0:
                rows[label] = score(path)
            os.remove(path)
    ref = float(np.median(times[COLMAP]))
    for label, row in rows.items():
        row.update({"verify_s": float(np.median(times[label])), "verify_s_runs": times[label]})
        row["time_ratio_vs_colmap"] = row["verify_s"] / ref
    return rows


def write_results(out: str, script: str, argv, args, key: str, items: list, lines: list) -> None:
    """Print the table ``lines`` and write ``{"meta", key: items, "table"}`` to ``out``."""
    import sys

    import torch

    print("\n".join(lines))
    meta = {"command": " ".join(["python", f"benchmarks/{script}", *(argv if argv is not None else sys.argv[1:])]),
            "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(), "load_average": os.getloadavg(),
            "machine": platform.platform(), "processes": args.processes, "repeats": args.repeats, "pairs": args.pairs}
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump({"meta": meta, key: items, "table": "\n".join(lines)}, f, indent=1)
    print(f"wrote {out}")
