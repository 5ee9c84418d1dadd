"""benchmarks/goal.py: each peer family at its best threshold, against the recommended strategy."""

import json
import os

import pytest
from benchmark_scripts import load_benchmark_script


@pytest.fixture(scope="module")
def goal():
    return load_benchmark_script("goal.py", "goal_script")


def _m(f1s, group="peer", label="x", threshold=None, family=None):
    per = [{"f1": f, "precision": f, "recall": f} for f in f1s]
    mean = sum(f1s) / len(f1s)
    out = {"group": group, "label": label, "summary": {"f1": mean, "precision": mean, "recall": mean}, "per_pair": per}
    if family:
        out.update(threshold=threshold, family=family, runs=1)
    return out


def _result(ours):
    return {"threshold": 3.0, "methods": {
        "el-magsac++": _m(ours, "project", "epipolar-local MAGSAC++"),
        "p-f@1": _m([0.90, 0.90], threshold=1.0, family="P (F)", label="P (F, 1 px)"),
        "p-f@1.5": _m([0.95, 0.97], threshold=1.5, family="P (F)", label="P (F, 1.5 px)"),
        "p-f@3": _m([0.93, 0.93], threshold=3.0, family="P (F)", label="P (F, 3 px)"),
        "cv2-f-magsac@1.5": _m([0.94, 0.94], label="OpenCV MAGSAC++ (F, 1.5 px)"),  # an older result: no fields
        "adalam": _m([0.5, 0.5], label="AdaLAM (kornia)"),
    }}


def test_best_peer_at_its_best_threshold(goal):
    r = goal.check(_result([0.97, 0.96]))
    assert r["best_peer"] == "P (F)" and r["best_peer_threshold"] == 1.5 and r["best_peer_method"] == "p-f@1.5"
    assert r["best_peer_f1"] == pytest.approx(0.96) and r["delta"] == pytest.approx(0.005)
    assert r["status"] == "met" and r["pairs"] == [1, 0, 1]
    assert r["families"]["OpenCV MAGSAC++ (F)"]["threshold"] == 1.5  # parsed from the name
    assert r["families"]["AdaLAM (kornia)"]["threshold"] is None
    assert goal.check(_result([0.95, 0.96]))["status"] == "missed"


def test_main_reads_a_results_folder(goal, tmp_path, capsys):
    (tmp_path / "eval_adelaide.json").write_text(json.dumps(_result([0.97, 0.96])))
    goal.main(str(tmp_path))
    out = capsys.readouterr().out
    assert "| AdelaideRMF (no depth) | 1 | 0.9650 | P (F) | 1.5 px | 0.9600 | +0.0050 | 1/0/1 | met |" in out
    assert json.loads((tmp_path / "goal.json").read_text())["AdelaideRMF (no depth)"]["status"] == "met"


def _with_pose(result, aucs):
    for name, auc in aucs.items():
        result["methods"][name]["pose"] = {"auc": {"5": auc / 2, "10": auc, "20": auc}}
    return result


def test_runs_at_several_seeds_are_averaged(goal, tmp_path, capsys):
    # seed 0 alone would meet the goal (0.97 against the peer's 0.96), seed 1 misses it: the
    # verdict is read off the means over both runs
    seed0 = _with_pose(_result([0.97, 0.97]), {"el-magsac++": 0.8, "cv2-f-magsac@1.5": 0.7})
    seed1 = _with_pose(_result([0.93, 0.93]), {"el-magsac++": 0.6, "cv2-f-magsac@1.5": 0.7})
    seed1["seed"] = 1
    merged = goal.merge_seeds([seed0, seed1])
    ours = merged["methods"]["el-magsac++"]
    assert merged["seeds"] == [0, 1]
    assert ours["summary"]["f1"] == pytest.approx(0.95) and ours["per_pair"][0]["f1"] == pytest.approx(0.95)
    assert ours["pose"]["auc"]["10"] == pytest.approx(0.7)
    assert merged["ours_by_seed"] == [(pytest.approx(0.97), 0.8), (pytest.approx(0.93), 0.6)]
    r = goal.check(merged)
    assert r["best_peer_f1"] == pytest.approx(0.96) and r["status"] == "missed"
    assert goal.pose_check(merged)["status_vs_reference"] == "met"  # 70.0 against 70.0
    # the folder layout: NAME.json at seed 0, NAME_seed1.json, ...; a lone NAME_seed3.json of
    # another dataset name is not taken
    (tmp_path / "eval_synthetic_hard20_1000.json").write_text(json.dumps(seed0))
    (tmp_path / "eval_synthetic_hard20_1000_seed1.json").write_text(json.dumps(seed1))
    (tmp_path / "eval_synthetic_hard20_1000_monocular_seed3.json").write_text(json.dumps(seed1))
    assert [os.path.basename(f) for f in goal._seed_files(str(tmp_path), "eval_synthetic_hard20_1000")] == [
        "eval_synthetic_hard20_1000.json", "eval_synthetic_hard20_1000_seed1.json"]
    goal.main(str(tmp_path))
    out = capsys.readouterr().out
    assert "| Hard urban UAV (20, seeds 1000-), exact depth | 2 | 0.9500 (0.9300-0.9700) | P (F) | 1.5 px | 0.9600 | -0.0100 |" in out
    assert "| Hard urban UAV (20, seeds 1000-), exact depth | 2 | 70.0 (60.0-80.0) |" in out


def test_calibrated_peers_are_compared_with_the_verification_only(goal):
    """OpenCV's E uses the pairs' intrinsics: the filter (which takes none) is not compared with
    it; the verification, which uses them, is, and the pose verdicts take the better of F and E."""
    r = _result([0.97, 0.96])
    r["methods"]["cv2-e-magsac@1"] = _m([0.99, 0.99], threshold=1.0, family="OpenCV MAGSAC++ (E)", label="OpenCV MAGSAC++ (E, 1 px)")
    r["methods"]["verify"] = _m([0.995, 0.99], "project", "depthguided verify")
    assert goal.check(r)["best_peer"] == "P (F)" and goal.check(r)["status"] == "met"
    v = goal.check(r, "verify", calibrated=True)
    assert v["best_peer"] == "OpenCV MAGSAC++ (E)" and v["status"] == "met" and v["delta"] == pytest.approx(0.0025)
    r = _with_pose(r, {"el-magsac++": 0.70, "verify": 0.80, "cv2-f-magsac@1.5": 0.72, "cv2-e-magsac@1": 0.78})
    p = goal.pose_check(r)
    assert p["reference"] == "cv2-e-magsac@1" and p["opencv_f"] == 0.72 and p["opencv_e"] == 0.78
    assert p["status_vs_reference"] == "missed" and p["status_verify_vs_reference"] == "met"


def test_the_decidable_subset_drops_the_ambiguous_pairs(goal, tmp_path, capsys):
    """hard_ambiguity.json names the pairs support cannot decide: the tables again without them,
    every method's macro means and pose AUC recomputed on the rest."""
    r = _result([0.2, 0.9])
    r["pairs"] = [{"name": "a"}, {"name": "b"}]
    r["config"] = {"dataset": "synthetic-hard:2@1000"}
    for name, errors in (("el-magsac++", [80.0, 1.0]), ("cv2-f-magsac@1.5", [2.0, 2.0])):
        r["methods"][name]["pose"] = {"auc": {"5": 0.1, "10": 0.1, "20": 0.1}, "per_pair": [{"error": e} for e in errors]}
    sub = goal.decidable_subset(r, {"a"})
    assert [p["name"] for p in sub["pairs"]] == ["b"]
    assert sub["methods"]["el-magsac++"]["summary"]["f1"] == pytest.approx(0.9)
    assert sub["methods"]["el-magsac++"]["pose"]["auc"]["10"] == pytest.approx(0.95)  # one pair at 1 degree
    (tmp_path / "eval_synthetic_hard20_1000.json").write_text(json.dumps(r))
    (tmp_path / "hard_ambiguity.json").write_text(json.dumps(
        {"datasets": {"synthetic-hard:2@1000": {"a": {"ambiguous": True}, "b": {"ambiguous": False}}}}))
    goal.main(str(tmp_path))
    out = capsys.readouterr().out
    assert "| Hard urban UAV (20, seeds 1000-), exact depth | 1 of 2 | 0.9000 | P (F) |" in out
    saved = json.loads((tmp_path / "goal.json").read_text())["Hard urban UAV (20, seeds 1000-), exact depth"]
    assert saved["decidable"]["ambiguous"] == ["a"] and saved["decidable"]["pairs_kept"] == 1


def test_the_held_out_sets_have_their_own_table(goal, tmp_path, capsys):
    """``--held-out``: the sets of HELDOUT, read from the folder given, in place of DATASETS."""
    (tmp_path / "eval_synthetic_hard20_8000.json").write_text(json.dumps(_result([0.97, 0.96])))
    (tmp_path / "eval_adelaide.json").write_text(json.dumps(_result([0.5, 0.5])))
    goal.main(str(tmp_path), goal.HELDOUT)
    out = capsys.readouterr().out
    assert "| Hard urban UAV (20, seeds 8000-, held out), exact depth | 1 | 0.9650 | P (F) | 1.5 px |" in out
    assert "AdelaideRMF" not in out  # not a held-out set
    assert list(json.loads((tmp_path / "goal.json").read_text())) == ["Hard urban UAV (20, seeds 8000-, held out), exact depth"]


@pytest.mark.slow
def test_the_held_out_evaluations_are_written_as_the_command_line_writes_them(tmp_path):
    """run_heldout_evals.py on two rendered pairs: an evaluation per depth and seed, named as
    goal.py --held-out reads them, with the command line's config; the pairs' ambiguity verdicts."""
    run = load_benchmark_script("run_heldout_evals.py", "run_heldout_evals")
    assert run.result_name("synthetic-hard:20@8000", "monocular", 2) == "eval_synthetic_hard20_8000_monocular_seed2"
    earlier = {"synthetic-hard:20@9000": {"hard_9000": {"ambiguous": True}}}  # a set evaluated before: its verdicts stay
    (tmp_path / "hard_ambiguity.json").write_text(json.dumps({"datasets": earlier}))
    assert run.main(["--specs", "synthetic-hard:2@8000", "--seeds", "0", "1", "--methods", "el-magsac++,cv2-f-magsac@1.5",
                     "--results", str(tmp_path)]) == 0
    names = sorted(f for f in os.listdir(tmp_path) if f.startswith("eval_"))
    assert names == ["eval_synthetic_hard2_8000.json", "eval_synthetic_hard2_8000_monocular.json",
                     "eval_synthetic_hard2_8000_monocular_seed1.json", "eval_synthetic_hard2_8000_seed1.json"]
    mono = json.loads((tmp_path / "eval_synthetic_hard2_8000_monocular_seed1.json").read_text())
    assert mono["config"]["depth_error"] == "monocular" and mono["config"]["seed"] == 1 and mono["seed"] == 1
    assert mono["command"].startswith("depthguided eval --dataset synthetic-hard:2@8000 --depth-error monocular --seed 1")
    assert set(mono["methods"]) == {"el-magsac++", "cv2-f-magsac@1.5"} and len(mono["pairs"]) == 2
    datasets = json.loads((tmp_path / "hard_ambiguity.json").read_text())["datasets"]
    verdicts = datasets["synthetic-hard:2@8000"]
    assert set(verdicts) == {"hard_8000", "hard_8001"} and all("ambiguous" in v for v in verdicts.values())
    assert datasets["synthetic-hard:20@9000"] == earlier["synthetic-hard:20@9000"]
