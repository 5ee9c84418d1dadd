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

The same figures again on the pairs that support can decide (a second table, ``decidable`` in the
JSON): a pair is left out at ratio ``r`` (``--decidable-ratios``, default 1.0 and 0.9) where
another rigid motion among its false matches explains at least ``r`` times the matches the true
motion explains (:func:`~depthguided_torch.evaluation.ambiguity.rigid_alternative`, 1.5 px,
three RANSAC seeds, as ``benchmarks/hard_ambiguity.py``). At 1.0 these are the pairs that
``hard_ambiguity.py`` calls ambiguous; 0.9 leaves out near ties as well, where the alternative's
support, itself the best of three RANSAC runs, and the true motion's differ by less than a tenth.
On such pairs every verifier that keeps the best-supported motion, or a mixture of two, is
right or wrong by luck. The JSON also holds every pair's counts (true positives, kept, true
matches, pose error) for each verifier and run.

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
from depthguided_torch.evaluation.ambiguity import rigid_alternative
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


def pair_counts(pairs, masks: dict) -> dict:
    """``{pair name: {"tp", "kept", "true", "pose_error"}}`` of the inlier matches ``masks``
    (pose error in degrees through the harness's estimator; inf where it finds no pose)."""
    out = {}
    for pair in pairs:
        keep, truth = masks[pair.name], np.asarray(pair.truth, bool)
        out[pair.name] = {"tp": int((keep & truth).sum()), "kept": int(keep.sum()), "true": int(truth.sum()),
                          "pose_error": float(kept_pose_error(pair, keep)["error"])}
    return out


def scores(counts: dict, names=None) -> dict:
    """Micro precision / recall, mean per-pair F1 and pose AUC of the pairs ``names`` (None:
    all) of :func:`pair_counts`' result."""
    rows = [counts[n] for n in (counts if names is None else names)]
    tp, kept, true = (sum(r[k] for r in rows) for k in ("tp", "kept", "true"))
    f1s = []
    for r in rows:
        p = r["tp"] / r["kept"] if r["kept"] else 0.0
        q = r["tp"] / r["true"] if r["true"] else 0.0
        f1s.append(2 * p * q / (p + q) if p + q else 0.0)
    auc = pose_auc([r["pose_error"] for r in rows])
    return {"precision": tp / kept if kept else float("nan"), "recall": tp / true if true else float("nan"),
            "f1_mean": float(np.mean(f1s)), "auc5": 100 * auc[0], "auc10": 100 * auc[1], "auc20": 100 * auc[2],
            "kept": kept, "true": true}


def mean_row(runs: list) -> dict:
    """The mean of the runs' figures (the configurations of the first run)."""
    r = {k: float(np.mean([x[k] for x in runs])) for k in runs[0] if k != "configs"}
    if "configs" in runs[0]:
        r["configs"] = runs[0]["configs"]
    if len(runs) > 1:
        r.update(runs=len(runs), f1_runs=[x["f1_mean"] for x in runs], auc10_runs=[x["auc10"] for x in runs],
                 recall_runs=[x["recall"] for x in runs], precision_runs=[x["precision"] for x in runs])
    return r


def relative_to_colmap(rows: dict) -> None:
    ref = rows[COLMAP]
    for r in rows.values():
        r["precision_minus_colmap"] = r["precision"] - ref["precision"]
        r["recall_minus_colmap_points"] = 100 * (r["recall"] - ref["recall"])
        r["auc10_minus_colmap"] = r["auc10"] - ref["auc10"]


def decidable(pairs, per_run: dict, ratios) -> dict:
    """The figures of every verifier (``per_run``: its runs' :func:`pair_counts`) on the pairs
    that support can decide at each ratio (see the module doc): ``{"support": {pair:
    {"true_support", "alternative_support"}}, "ratios": {ratio: {"pairs", "left_out", "rows"}}}``."""
    support = {p.name: rigid_alternative(p) for p in pairs}
    out = {}
    for ratio in ratios:
        names = [p.name for p in pairs if support[p.name]["alternative_support"] < ratio * support[p.name]["true_support"]]
        entry = {"pairs": len(names), "left_out": sorted(set(support) - set(names)), "rows": {}}
        if names:
            entry["rows"] = {label: mean_row([scores(c, names) for c in runs]) for label, runs in per_run.items()}
            relative_to_colmap(entry["rows"])
        out[f"{ratio:g}"] = entry
    return {"support": {n: {k: support[n][k] for k in ("true_support", "alternative_support")} for n in support},
            "ratios": out}


def run_dataset(spec: str, work: str, processes: int, colmap_runs: int, ratios=(1.0, 0.9)) -> dict:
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
    rows, per_run = {}, {}
    for label in [COLMAP, *OURS, *COLMAP_RULES]:
        runs, counts = [], []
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
            counts.append(pair_counts(pairs, masks))
            runs.append({"verify_s": seconds, **scores(counts[-1]), "configs": dict(configs)})
        rows[label] = r = mean_row(runs)
        per_run[label] = counts
        print(f"  {spec}: {label}: P {r['precision']:.4f} R {r['recall']:.4f} F1 {r['f1_mean']:.4f} "
              f"AUC@10 {r['auc10']:.1f}", file=sys.stderr, flush=True)
    relative_to_colmap(rows)
    return {"dataset": spec, "pairs": len(pairs), "true_share": rows[COLMAP]["true"] / sum(len(p.kpts0) for p in pairs),
            "rows": rows, "decidable": decidable(pairs, per_run, ratios) if ratios else None, "pair_counts": per_run}


def _line(where: str, label: str, r: dict, seconds: bool = True) -> str:
    if "runs" in r:
        label = f"{label} (mean of {r['runs']} seeds; AUC@10 {min(r['auc10_runs']):.1f}-{max(r['auc10_runs']):.1f})"
    return (f"| {where} | {label} | {r['precision']:.4f} | {r['recall']:.4f} | {r['precision_minus_colmap']:+.4f} | "
            f"{r['recall_minus_colmap_points']:+.1f} | {r['f1_mean']:.4f} | {r['auc5']:.1f} | {r['auc10']:.1f} | "
            f"{r['auc20']:.1f} |" + (f" {r['verify_s']:.1f} |" if seconds else ""))


def table(results: list) -> str:
    lines = ["| dataset | verifier | P | R | dP | dR (pts) | F1 (mean) | AUC@5 | AUC@10 | AUC@20 | verify s |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for res in results:
        for label, r in res["rows"].items():
            lines.append(_line(f"{res['dataset']} ({res['pairs']} pairs, {100 * res['true_share']:.0f} % true)", label, r))
    return "\n".join(lines)


def decidable_table(results: list) -> str:
    """The figures on the pairs support can decide (see the module doc), per ratio."""
    lines = ["| dataset | pairs kept (ratio) | verifier | P | R | dP | dR (pts) | F1 (mean) | AUC@5 | AUC@10 | AUC@20 |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for res in results:
        for ratio, entry in (res["decidable"] or {"ratios": {}})["ratios"].items():
            for label, r in entry["rows"].items():
                lines.append(_line(f"{res['dataset']} | {entry['pairs']} of {res['pairs']} (< {ratio})", label, r, seconds=False))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--datasets", nargs="+", default=["synthetic:20", "synthetic-hard:20@1000", "synthetic-hard:20@2000"])
    p.add_argument("--processes", type=int, default=1, help="our verification's processes")
    p.add_argument("--colmap-runs", type=int, default=5, help="pycolmap runs (RANSAC seeds 0 .. N-1); its rows are their means")
    p.add_argument("--decidable-ratios", default="1.0,0.9",
                   help="comma-separated: the second table leaves out the pairs where another rigid motion explains "
                        "at least this share of the true motion's support ('': no second table, no rival search)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_verify_scenes.json"))
    args = p.parse_args(argv)
    ratios = [float(r) for r in args.decidable_ratios.split(",") if r.strip()]
    import torch

    results = []
    with tempfile.TemporaryDirectory(prefix="bench_verify_scenes_") as work:
        for i, spec in enumerate(args.datasets):
            folder = os.path.join(work, str(i))
            os.makedirs(folder)
            results.append(run_dataset(spec, folder, args.processes, args.colmap_runs, ratios))
    text = table(results) + ("\n\nOn the pairs support can decide:\n\n" + decidable_table(results) if ratios else "")
    print(text)
    out = {"command": " ".join(["python", "benchmarks/bench_verify_scenes.py", *(argv if argv is not None else sys.argv[1:])]),
           "processes": args.processes, "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(),
           "load_average": os.getloadavg(), "machine": platform.platform(), "results": results, "table": text}
    write_result(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
