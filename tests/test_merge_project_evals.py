"""benchmarks/merge_project_evals.py: a run of the project's methods put in place of theirs in a committed evaluation."""

import json

import numpy as np
import pytest
from benchmark_scripts import load_benchmark_script
from scenes import two_plane_scene

from depthguided_torch.evaluation import harness as E
from depthguided_torch.evaluation.datasets import LabelledPair


@pytest.fixture(scope="module")
def merge_script():
    return load_benchmark_script("merge_project_evals.py", "merge_project_evals")


def _pairs():
    out = []
    for seed in (0, 1):
        s = two_plane_scene(n_inliers=300, seed=seed)
        out.append(LabelledPair(f"planes{seed}", s["kpts0"].numpy(), s["kpts1"].numpy(), s["truth"].numpy(),
                                depth0=s["depth0"].numpy(), depth1=s["depth1"].numpy()))
    return out


def _run(pairs, methods, dataset="planes"):
    res = E.evaluate(pairs, methods)
    return json.loads(E.to_json({"dataset": dataset, "command": f"depthguided eval --methods {' '.join(methods)}",
                                 "config": {"dataset": dataset, "threshold": 3.0, "seed": 0, "version": "0"}, **res}))


def test_the_project_methods_are_replaced_and_the_tests_redone(merge_script, tmp_path):
    pairs = _pairs()
    old = _run(pairs, ["ransac", "dg-ransac", "cv2-ransac"])
    # a stand-in for a changed library: the project's methods on other seeds' masks
    new = _run(pairs, ["ransac", "dg-ransac"])
    new["methods"]["dg-ransac"]["per_pair"][0]["f1"] = 0.0
    new["methods"]["dg-ransac"]["summary"]["f1"] = np.mean([r["f1"] for r in new["methods"]["dg-ransac"]["per_pair"]])
    merged = merge_script.merge(new, old)
    assert merged["methods"]["dg-ransac"] == new["methods"]["dg-ransac"]
    assert merged["methods"]["cv2-ransac"] == old["methods"]["cv2-ransac"]  # the peer stays
    assert merged["regenerated"] == {"methods": ["dg-ransac", "ransac"], "command": new["command"]}
    t = {(r["a"], r["b"]): r for r in merged["tests"]}
    best = merged["best_project_method"]
    assert (best, "cv2-ransac") in t and t[("dg-ransac", "ransac")] != {(r["a"], r["b"]): r for r in old["tests"]}[("dg-ransac", "ransac")]
    # the script rewrites the JSON and its tables
    (tmp_path / "eval_x.json").write_text(json.dumps(old))
    (tmp_path / "eval_x.md").write_text("old tables")
    (tmp_path / "new.json").write_text(json.dumps(new))
    assert merge_script.main([str(tmp_path / "new.json"), str(tmp_path / "eval_x.json")]) == 0
    assert json.loads((tmp_path / "eval_x.json").read_text())["methods"]["dg-ransac"]["per_pair"][0]["f1"] == 0.0
    assert "cv2-ransac" in (tmp_path / "eval_x.md").read_text() or "OpenCV" in (tmp_path / "eval_x.md").read_text()


def test_runs_of_other_pairs_options_or_methods_are_refused(merge_script, tmp_path, capsys):
    pairs = _pairs()
    old = _run(pairs, ["ransac", "cv2-ransac"])
    with pytest.raises(ValueError, match="different pairs"):
        merge_script.merge(_run(pairs[:1], ["ransac"]), old)
    other = _run(pairs, ["ransac"], dataset="other")
    with pytest.raises(ValueError, match="'dataset' differs"):
        merge_script.merge(other, old)
    with pytest.raises(ValueError, match="peers the committed run has already"):
        merge_script.merge(_run(pairs, ["ransac", "cv2-ransac"]), old)
    added = merge_script.merge(_run(pairs, ["ransac", "cv2-magsac"]), old)  # a peer new to the run is added
    assert set(added["methods"]) == {"ransac", "cv2-ransac", "cv2-magsac"}
    assert added["methods"]["cv2-ransac"] == old["methods"]["cv2-ransac"]
    (tmp_path / "old.json").write_text(json.dumps(old))
    (tmp_path / "new.json").write_text(json.dumps(other))
    assert merge_script.main([str(tmp_path / "new.json"), str(tmp_path / "old.json")]) == 2
    assert "'dataset' differs" in capsys.readouterr().err
    assert json.loads((tmp_path / "old.json").read_text()) == old  # nothing written
