"""Benchmark: database verification on the project's rendered urban scenes, against pycolmap's.

Issue 14 asks for verification at least as good as ``pycolmap.verify_matches`` on pycolmap's
generated scenes (``bench_verify.py``) *and* on the project's rendered urban scenes. Here every
pair of the datasets ``--datasets`` (default ``synthetic:20``, ``synthetic-hard:20@1000`` and
``synthetic-hard:20@2000``: the renderer's pairs, matched by kornia SIFT and the ratio test, true
matches from the exact depth and poses) becomes two images of a COLMAP database: one PINHOLE
camera per image with the pair's intrinsics (a prior focal length, so COLMAP's calibrated
estimator runs), its matched keypoints (COLMAP's +0.5 convention) and the putative matches. Side
by side on copies of the same database:

* ``pycolmap.verify_matches`` with COLMAP's default options (RANSAC, 4 px), ``--colmap-runs``
  times with RANSAC seeds 0, 1, ... (its results move from seed to seed: on 20 hard pairs pose
  AUC@10 by several points); its row is the mean of the runs, the JSON holds each;
* ``dg.verify_colmap_database`` (``epipolar_local``, MAGSAC++, 3 px, the defaults) in the 2D mode,
  with the scenes' exact depth, and with monocular depth (``--depth-error monocular``'s model:
  the exact maps degraded as a Depth-Anything-V2-class network errs, docs/depth_errors.md);
  and in the 2D mode and with exact depth with COLMAP's configuration rules only
  (``calibrated_search=False``: no essential-matrix search where the kept matches are not one
  rigid motion; the figures before session 24).

Figures per dataset and verifier: micro precision / recall of the written inlier matches against
the true matches, mean per-pair F1 (0 for a pair with nothing kept), pose AUC@5/10/20 of the
inlier matches through the harness's one essential-matrix estimator (``evaluation.pose``;
a DEGENERATE pair has no pose), the configurations written, and the verification's wall time.

    python benchmarks/bench_verify_scenes.py [--datasets synthetic:20 synthetic-hard:20@1000 ...]
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for path in (ROOT, ROOT / "benchmarks"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from bench_verify import write_result

import depthguided_torch as dg
from depthguided_torch.evaluation.datasets import load_dataset
from depthguided_torch.evaluation.depth_errors import with_depth_error
from depthguided_torch.evaluation.pose import kept_pose_error, pair_pose, pose_auc

COLMAP = "pycolmap.verify_matches"
#: our verifiers: which depth maps each uses (None: the 2D mode)
OURS = {"ours 2D": None, "ours exact depth": "exact", "ours monocular depth": "monocular"}
#: the same verifiers with COLMAP's configuration rules only (``calibrated_search=False``): the figures before it
COLMAP_RULES = {"ours 2D, COLMAP's rules only": None, "ours exact depth, COLMAP's rules only": "exact"}


def write_database(path: str, pairs) -> dict:
    """A COLMAP database of the pairs (two images each, named ``<pair>/0`` and ``<pair>/1``);
    returns ``{pair name: (image_id0, image_id1)}``."""
    import pycolmap

    ids = {}
    with pycolmap.Database.open(path) as db:
        for pair in pairs:
            K0, K1, _, _ = pair_pose(pair)
            image_ids = []
            for view, (K, kpts, image) in enumerate(((K0, pair.kpts0, pair.image0), (K1, pair.kpts1, pair.image1))):
                h, w = image.shape[:2]
                cam = pycolmap.Camera.create_from_model_name(0, "PINHOLE", float(K[0, 0]), w, h)
                # K's principal point is in pixel centres; COLMAP's in corner coordinates (+0.5)
                cam.params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
                cam.has_prior_focal_length = True
                cid = db.write_camera(cam)
                im = pycolmap.Image(name=f"{pair.name}/{view}", camera_id=cid)
                iid = db.write_image(im)
                db.write_keypoints(iid, np.ascontiguousarray(np.asarray(kpts, np.float64) + 0.5, dtype=np.float32))
                image_ids.append(iid)
            n = len(pair.kpts0)
            db.write_matches(image_ids[0], image_ids[1], np.stack([np.arange(n), np.arange(n)], 1).astype(np.uint32))
            ids[pair.name] = tuple(image_ids)
    return ids


def kept_masks(path: str, pairs, ids: dict) -> tuple[dict, collections.Counter]:
    """``{pair name: (N,) bool}`` of the inlier matches written, and the configurations."""
    import pycolmap

    masks, configs = {}, collections.Counter()
    with pycolmap.Database.open(path) as db:
        for pair in pairs:
            a, b = ids[pair.name]
            keep = np.zeros(len(pair.kpts0), bool)
            if db.exists_two_view_geometry(a, b):
                tvg = db.read_two_view_geometry(a, b)
                inl = np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)
                keep[inl[:, 0] if a < b else inl[:, 1]] = True
                configs[pycolmap.TwoViewGeometryConfiguration(int(tvg.config)).name] += 1
            masks[pair.name] = keep
    return masks, configs


def scores(pairs, masks: dict) -> dict:
    tp = kept = true = 0
    f1s, errors = [], []
    for pair in pairs:
        keep, truth = masks[pair.name], np.asarray(pair.truth, bool)
        t = int((keep & truth).sum())
        tp, kept, true = tp + t, kept + int(keep.sum()), true + int(truth.sum())
        p = t / keep.sum() if keep.sum() else 0.0
        r = t / truth.sum() if truth.sum() else 0.0
        f1s.append(2 * p * r / (p + r) if p + r else 0.0)
        errors.append(kept_pose_error(pair, keep)["error"])
    auc = pose_auc(errors)
    return {"precision": tp / kept if kept else float("nan"), "recall": tp / true if true else float("nan"),
            "f1_mean": float(np.mean(f1s)), "auc5": 100 * auc[0], "auc10": 100 * auc[1], "auc20": 100 * auc[2],
            "kept": kept, "true": true}


def run_dataset(spec: str, work: str, processes: int, colmap_runs: int) -> dict:
    import pycolmap

    pairs = load_dataset(spec)
    pairs = [p for p in pairs if pair_pose(p) is not None and len(p.kpts0) > 0]
    depth = {"exact": {}, "monocular": {}}
    for pair in pairs:
        mono = with_depth_error(pair, "monocular", seed=pair.meta.get("seed", 0))
        for view in (0, 1):
            depth["exact"][f"{pair.name}/{view}"] = getattr(pair, f"depth{view}")
            depth["monocular"][f"{pair.name}/{view}"] = getattr(mono, f"depth{view}")
    base = os.path.join(work, "base.db")
    ids = write_database(base, pairs)
    pairs_txt = os.path.join(work, "pairs.txt")
    with open(pairs_txt, "w") as f:
        f.writelines(f"{p.name}/0 {p.name}/1\n" for p in pairs)
    rows = {}
    for label in [COLMAP, *OURS, *COLMAP_RULES]:
        runs = []
        for run in range(colmap_runs if label == COLMAP else 1):
            path = os.path.join(work, f"{len(rows)}_{run}.db")
            shutil.copy(base, path)
            t = time.perf_counter()
            if label == COLMAP:  # its RANSAC draws from its seed: several seeds, the mean
                options = pycolmap.TwoViewGeometryOptions()
                options.ransac.random_seed = run
                pycolmap.verify_matches(path, pairs_txt, options=options)
            else:
                maps = depth.get({**OURS, **COLMAP_RULES}[label])
                dg.verify_colmap_database(path, progress=False, processes=processes, calibrated_search=label in OURS,
                                          point_depth=None if maps is None else (lambda name, kpts, wh, maps=maps: maps[name]))
            seconds = time.perf_counter() - t
            masks, configs = kept_masks(path, pairs, ids)
            runs.append({"verify_s": seconds, **scores(pairs, masks), "configs": dict(configs)})
        r = {k: float(np.mean([x[k] for x in runs])) for k in runs[0] if k != "configs"}
        r["configs"] = runs[0]["configs"]
        if len(runs) > 1:
            r.update(runs=len(runs), f1_runs=[x["f1_mean"] for x in runs], auc10_runs=[x["auc10"] for x in runs],
                     recall_runs=[x["recall"] for x in runs], precision_runs=[x["precision"] for x in runs])
        rows[label] = r
        print(f"  {spec}: {label}: P {r['precision']:.4f} R {r['recall']:.4f} F1 {r['f1_mean']:.4f} "
              f"AUC@10 {r['auc10']:.1f}", file=sys.stderr, flush=True)
    ref = rows[COLMAP]
    for r in rows.values():
        r["precision_minus_colmap"] = r["precision"] - ref["precision"]
        r["recall_minus_colmap_points"] = 100 * (r["recall"] - ref["recall"])
        r["auc10_minus_colmap"] = r["auc10"] - ref["auc10"]
    return {"dataset": spec, "pairs": len(pairs), "true_share": ref["true"] / sum(len(p.kpts0) for p in pairs), "rows": rows}


def table(results: list) -> str:
    lines = ["| dataset | verifier | P | R | dP | dR (pts) | F1 (mean) | AUC@5 | AUC@10 | AUC@20 | verify s |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for res in results:
        for label, r in res["rows"].items():
            if "runs" in r:
                label = f"{label} (mean of {r['runs']} seeds; AUC@10 {min(r['auc10_runs']):.1f}-{max(r['auc10_runs']):.1f})"
            lines.append(f"| {res['dataset']} ({res['pairs']} pairs, {100 * res['true_share']:.0f} % true) | {label} | "
                         f"{r['precision']:.4f} | {r['recall']:.4f} | {r['precision_minus_colmap']:+.4f} | "
                         f"{r['recall_minus_colmap_points']:+.1f} | {r['f1_mean']:.4f} | {r['auc5']:.1f} | {r['auc10']:.1f} | "
                         f"{r['auc20']:.1f} | {r['verify_s']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--datasets", nargs="+", default=["synthetic:20", "synthetic-hard:20@1000", "synthetic-hard:20@2000"])
    p.add_argument("--processes", type=int, default=1, help="our verification's processes")
    p.add_argument("--colmap-runs", type=int, default=5, help="pycolmap runs (RANSAC seeds 0 .. N-1); its rows are their means")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_verify_scenes.json"))
    args = p.parse_args(argv)
    import torch

    results = []
    with tempfile.TemporaryDirectory(prefix="bench_verify_scenes_") as work:
        for i, spec in enumerate(args.datasets):
            folder = os.path.join(work, str(i))
            os.makedirs(folder)
            results.append(run_dataset(spec, folder, args.processes, args.colmap_runs))
    text = table(results)
    print(text)
    out = {"command": " ".join(["python", "benchmarks/bench_verify_scenes.py", *(argv if argv is not None else sys.argv[1:])]),
           "processes": args.processes, "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(),
           "load_average": os.getloadavg(), "machine": platform.platform(), "results": results, "table": text}
    write_result(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
