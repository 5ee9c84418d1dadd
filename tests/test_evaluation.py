"""The evaluation harness: metrics edge cases, the method registry, evaluate(), tables, the eval CLI."""

import argparse
import dataclasses
import json
import math
import os
import re
import shutil

import numpy as np
import pytest
from scenes import R1, T1, K, two_plane_scene

from depthguided_torch.cli import evaluate as eval_cli
from depthguided_torch.cli import main as cli_main
from depthguided_torch.core.check import InvalidInputError
from depthguided_torch.evaluation import harness as E
from depthguided_torch.evaluation.datasets import LabelledPair, load_synthetic
from depthguided_torch.evaluation.metrics import (
    format_value,
    macro_average,
    metrics_table,
    pair_metrics,
    paired_ttest,
)


# ----------------------------------------------------------------------------- metrics
def test_metrics_regular_case():
    m = pair_metrics([1, 1, 0, 0, 1], [1, 0, 1, 0, 1])
    assert (m.true_positives, m.num_matches, m.num_true, m.num_putative) == (2, 3, 3, 5)
    assert m.precision == pytest.approx(2 / 3) and m.recall == pytest.approx(2 / 3) and m.f1 == pytest.approx(2 / 3)


def test_metrics_empty_pair():
    m = pair_metrics(np.zeros(0, bool), np.zeros(0, bool))
    assert math.isnan(m.precision) and math.isnan(m.recall) and math.isnan(m.f1) and m.num_matches == 0


def test_metrics_nothing_kept_and_nothing_true():
    m = pair_metrics([0, 0, 0], [1, 0, 1])  # nothing kept: precision undefined, F1 0
    assert math.isnan(m.precision) and m.recall == 0 and m.f1 == 0
    m = pair_metrics([1, 0, 0], [0, 0, 0])  # nothing true: recall undefined, F1 0
    assert m.precision == 0 and math.isnan(m.recall) and m.f1 == 0
    m = pair_metrics([0, 0], [0, 0])  # nothing to find, nothing claimed
    assert math.isnan(m.f1)
    m = pair_metrics([1, 0], [1, 0])
    assert (m.precision, m.recall, m.f1) == (1, 1, 1)


def test_metrics_length_mismatch():
    with pytest.raises(InvalidInputError, match="same length"):
        pair_metrics([1, 0], [1, 0, 1])


def test_macro_average_skips_undefined():
    rows = [pair_metrics([1, 1], [1, 0]), pair_metrics([0, 0], [1, 1]), pair_metrics([0, 0], [0, 0])]
    avg = macro_average(rows)
    assert avg["pairs"] == 3 and avg["pairs_precision"] == 1 and avg["precision"] == pytest.approx(0.5)
    assert avg["pairs_f1"] == 2 and avg["f1"] == pytest.approx((2 / 3 + 0) / 2)
    assert avg["num_matches"] == pytest.approx(2 / 3)
    assert math.isnan(macro_average([])["f1"])


def test_paired_ttest():
    from scipy import stats

    a, b = [0.9, 0.8, 0.7, 0.95], [0.6, 0.7, 0.65, 0.7]
    res = paired_ttest(a, b)
    ref = stats.ttest_rel(a, b)
    assert res["t"] == pytest.approx(ref.statistic) and res["p"] == pytest.approx(ref.pvalue) and res["n"] == 4
    assert math.isnan(paired_ttest([0.5], [0.4])["p"])  # one pair
    assert math.isnan(paired_ttest([0.5, 0.6], [0.5, 0.6])["p"])  # identical
    assert paired_ttest([0.9, math.nan, 0.7, 0.8], [0.5, 0.4, 0.6, 0.65])["n"] == 3  # NaN pairs dropped


def test_format_value_and_table():
    assert format_value(math.nan) == "-" and format_value(0.4567) == "45.7" and format_value(0.5, "f1") == "0.500"
    assert format_value(12.0, "count") == "12" and format_value(12.5, "count") == "12.5"
    table = metrics_table([{"method": "x", "precision": math.nan, "recall": 0.5, "f1": 0.0, "num_matches": 0}])
    assert "| x | - | 50.0 | 0.000 | 0 |" in table


# ----------------------------------------------------------------------------- registry
def test_registry_has_all_methods():
    expected = {"ransac", "lmeds", "magsac++", "dg-ransac", "dg-lmeds", "dg-magsac++", "2d-ransac", "2d-lmeds",
                "2d-magsac++", "cv2-ransac", "cv2-lmeds", "cv2-magsac", "seq-ransac", "cv2-f-magsac",
                "cv2-f-magsac@1.5", "adalam"}
    assert expected <= set(E.METHODS)
    assert E.METHODS["dg-lmeds"].baseline == "lmeds" and E.METHODS["adalam"].group == "peer"


def test_resolve_methods():
    assert [m.name for m in E.resolve_methods(["ransac,dg-ransac", "cv2-ransac"])] == ["ransac", "dg-ransac", "cv2-ransac"]
    assert {m.group for m in E.resolve_methods(["project"])} == {"project"}
    assert len(E.resolve_methods(None)) == len(E.METHODS)
    with pytest.raises(InvalidInputError, match="unknown method 'sift'"):
        E.resolve_methods(["sift"])
    with pytest.raises(InvalidInputError, match="at least one"):
        E.resolve_methods([","])


def test_register_method_and_empty_pair():
    m = E.register_method(E.Method("keep-all", lambda p, t, s: np.ones(len(p.kpts0), bool), "keep all", "peer"))
    try:
        pair = LabelledPair("e", np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, bool))
        assert m(pair, 3.0, 0).shape == (0,)
        res = E.evaluate([_plane_pair()], ["keep-all"])
        assert res["methods"]["keep-all"]["summary"]["recall"] == 1.0
    finally:
        del E.METHODS["keep-all"]


# ----------------------------------------------------------------------------- evaluate
def _plane_pair(seed=0, depth=True, n=600):
    s = two_plane_scene(n_inliers=n, seed=seed)
    return LabelledPair(f"planes{seed}", s["kpts0"].numpy(), s["kpts1"].numpy(), s["truth"].numpy(),
                        depth0=s["depth0"].numpy() if depth else None, depth1=s["depth1"].numpy() if depth else None)


def test_evaluate_two_plane_pairs():
    pairs = [_plane_pair(0), _plane_pair(1)]
    res = E.evaluate(pairs, ["ransac", "dg-ransac", "cv2-ransac", "adalam"], keep_masks=True)
    m = res["methods"]
    assert m["dg-ransac"]["summary"]["recall"] > m["ransac"]["summary"]["recall"] + 0.1
    assert m["dg-ransac"]["summary"]["pairs"] == 2 and len(m["dg-ransac"]["per_pair"]) == 2
    assert m["adalam"]["summary"]["pairs"] == 0 and set(m["adalam"]["unavailable"]) == {"planes0", "planes1"}
    kinds = {(t["a"], t["b"]): t for t in res["tests"]}
    assert ("dg-ransac", "ransac") in kinds and kinds[("dg-ransac", "ransac")]["n"] == 2
    assert res["best_project_method"] == "dg-ransac" and ("dg-ransac", "cv2-ransac") in kinds
    assert ("dg-ransac", "adalam") not in kinds
    assert res["masks"]["dg-ransac"][0].shape == pairs[0].truth.shape
    md = E.to_markdown(res)
    assert "## Table 2" in md and "## Table 3: RANSAC" in md and "## Table 6: peers" in md
    assert "| AdaLAM (kornia) | n/a" in md and "cannot run" in md
    doc = json.loads(E.to_json(res))
    assert "masks" not in doc and doc["methods"]["adalam"]["summary"]["f1"] is None


def test_depth_guided_without_depth_is_2d_local():
    pair = _plane_pair(0, depth=False)
    res = E.evaluate([pair], ["dg-ransac", "2d-ransac"], keep_masks=True)
    np.testing.assert_array_equal(res["masks"]["dg-ransac"][0], res["masks"]["2d-ransac"][0])
    assert "2D-local mode" in E.to_markdown(res)


def test_sweep_depth_range_rows():
    small = _plane_pair(0, n=250)
    rows = E.sweep_depth_range([small], ["dg-ransac", "ransac"], ranges=E.SWEEP_RANGES)
    assert [(r["depth_range"], r["method"]) for r in rows] == [(r, "dg-ransac") for r in E.SWEEP_RANGES]
    assert rows[0]["eps"] == pytest.approx(10 / 3)
    md = E.to_markdown({**E.evaluate([small], ["dg-ransac"]), "sweep": rows})
    assert "## Table 1" in md and "| 0-1000 | 333 |" in md


def test_tiny_synthetic_end_to_end_with_adalam_and_figures(tmp_path):
    pairs = list(load_synthetic(1, first_seed=5, size=(240, 180), sift="opencv", num_features=500))
    res = E.evaluate(pairs, ["ransac", "dg-ransac", "adalam"], keep_masks=True)
    assert res["methods"]["adalam"]["summary"]["pairs"] == 1
    for name in ("ransac", "dg-ransac", "adalam"):
        assert 0 < res["methods"][name]["summary"]["f1"] <= 1
    paths = E.save_figures(res, pairs, str(tmp_path / "figs"))
    assert len(paths) == 1 and (tmp_path / "figs" / "urban_005_fig8.png").stat().st_size > 0


# ----------------------------------------------------------------------------- the CLI
@pytest.fixture(scope="module")
def pairs_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("evalcli")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R1, T1
    entries = []
    for seed in (0, 1):
        s = two_plane_scene(n_inliers=500, seed=seed)
        np.savez(d / f"m{seed}.npz", kpts0=s["kpts0"].numpy(), kpts1=s["kpts1"].numpy())
        np.save(d / f"d{seed}_0.npy", s["depth0"].numpy())
        np.save(d / f"d{seed}_1.npy", s["depth1"].numpy())
        entries.append({"name": f"p{seed}", "K0": K.tolist(), "K1": K.tolist(), "T_0to1": T.tolist(),
                        "depth0": f"d{seed}_0.npy", "depth1": f"d{seed}_1.npy", "matches": f"m{seed}.npz"})
    (d / "pairs.json").write_text(json.dumps({"pairs": entries}))
    return d / "pairs.json"


def _parse(argv):
    parser = argparse.ArgumentParser(prog="depthguided")
    eval_cli.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def test_eval_cli_end_to_end(pairs_file, tmp_path, capsys):
    out, table = tmp_path / "r" / "res.json", tmp_path / "r" / "res.md"
    args = _parse(["eval", "--dataset", f"pairs:{pairs_file}", "--methods", "ransac,dg-ransac", "cv2-f-magsac",
                   "--out", str(out), "--table", str(table), "--quiet"])
    assert args.func is eval_cli.run
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "## Table 2" in printed and "depth-guided RANSAC" in printed
    doc = json.loads(out.read_text())
    assert doc["dataset"] == f"pairs:{pairs_file}" and [p["name"] for p in doc["pairs"]] == ["p0", "p1"]
    assert set(doc["methods"]) == {"ransac", "dg-ransac", "cv2-f-magsac"}
    assert doc["methods"]["dg-ransac"]["summary"]["f1"] > doc["methods"]["ransac"]["summary"]["f1"]
    assert "sweep" not in doc
    assert doc["command"].startswith("depthguided eval --dataset pairs:")
    assert table.read_text() == printed.rstrip("\n") + "\n"


@pytest.mark.parametrize("argv, message", [
    (["--dataset", "kitti"], "unknown dataset"),
    (["--dataset", "synthetic:zero"], "positive integer"),
    (["--dataset", "suird:/no/such/folder"], "does not exist"),
    (["--dataset", "adelaide:/no/such/folder"], "does not exist"),
    (["--dataset", "pairs:/no/such.json"], "does not exist"),
    (["--dataset", "middlebury", "--methods", "ransac", "magic"], "unknown method 'magic'"),
    (["--dataset", "middlebury", "--threshold", "0"], "--threshold"),
    (["--dataset", "middlebury", "--depth-noise", "-1"], "--depth-noise"),
    (["--dataset", "middlebury", "--depth-dir", "/no/such/folder"], "--depth-dir"),
    (["--dataset", "middlebury", "--resume"], "--resume needs the work folder"),
])
def test_eval_cli_user_errors(argv, message):
    args = _parse(["eval", *argv, "--quiet"])
    with pytest.raises(InvalidInputError, match=message):
        args.func(args)


def test_eval_cli_depth_dir_for_wrong_dataset(pairs_file, tmp_path):
    args = _parse(["eval", "--dataset", f"pairs:{pairs_file}", "--depth-dir", str(tmp_path), "--quiet"])
    with pytest.raises(InvalidInputError, match="--depth-dir is for suird"):
        args.func(args)


def test_eval_main_exit_code(capsys):
    assert cli_main(["eval", "--dataset", "nope", "--quiet"]) == 2
    assert "depthguided: error:" in capsys.readouterr().err


@pytest.mark.slow
def test_eval_cli_motorcycle(tmp_path, capsys):
    pytest.importorskip("skimage")
    args = _parse(["eval", "--dataset", "middlebury", "--methods", "ransac", "dg-ransac", "--quiet",
                   "--out", str(tmp_path / "m.json")])
    assert args.func(args) == 0
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["methods"]["dg-ransac"]["summary"]["recall"] > doc["methods"]["ransac"]["summary"]["recall"]


# ----------------------------------------------------------------------------- eval as a batch run
EVAL_METHODS = ("ransac", "dg-ransac")


def _instrument(monkeypatch, calls, fail=None):
    """Count the calls of ransac and dg-ransac as (method, pair); ``fail``: (method, pair) -> exception to raise."""
    for name in EVAL_METHODS:
        m = E.METHODS[name]
        base = getattr(m.fn, "original", m.fn)

        def fn(pair, t, s, base=base, name=name):
            calls.append((name, pair.name))
            exc = (fail or {}).get((name, pair.name))
            if exc is not None:
                raise exc
            return base(pair, t, s)

        fn.original = base
        monkeypatch.setitem(E.METHODS, name, dataclasses.replace(m, fn=fn))


def _eval(pairs_path, out_dir, *extra):
    """``depthguided eval`` through the real CLI: (exit code, --out path, --table path)."""
    from depthguided_torch.cli import main

    out, table = out_dir / "res.json", out_dir / "res.md"
    rc = main(["eval", "--dataset", f"pairs:{pairs_path}", "--methods", *EVAL_METHODS, "--out", str(out),
               "--table", str(table), "--quiet", *extra])
    return rc, out, table


def _temp_files(folder):
    return [os.path.join(d, f) for d, _, files in os.walk(folder) for f in files if f.endswith(".tmp")]


def _without_seconds(doc):
    if isinstance(doc, dict):
        return {k: _without_seconds(v) for k, v in doc.items() if k != "seconds"}
    if isinstance(doc, list):
        return [_without_seconds(v) for v in doc]
    return doc


def _mask_seconds(md):
    """Table 2 without its last column (s / pair, a timing)."""
    return re.sub(r"\| [0-9.]+ \|$", "| s |", md, flags=re.MULTILINE)


def test_atomic_write_interrupted_keeps_the_old_file(tmp_path):
    from depthguided_torch.batch import atomic_write, atomic_write_text

    target = tmp_path / "r.json"
    atomic_write_text(str(target), "old\n")

    def half_then_ctrl_c(f):
        f.write(b"{\"half\": ")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(str(target), half_then_ctrl_c)
    assert target.read_text() == "old\n" and sorted(os.listdir(tmp_path)) == ["r.json"]
    from depthguided_torch.batch import _umask

    assert target.stat().st_mode & 0o777 == 0o666 & ~_umask()  # not mkstemp's 0o600


def test_safe_name_keeps_plain_names_and_separates_the_others():
    from depthguided_torch.batch import safe_name

    assert safe_name("urban_003") == "urban_003" and safe_name("magsac++") == "magsac++"
    odd = [safe_name(n) for n in ("a/b", "a_b", "a?b", "..", "x" * 300)]
    assert len(set(odd)) == 5 and all("/" not in n and not n.startswith(".") and len(n) <= 120 for n in odd)


def test_eval_cli_writes_parts_and_resume_skips_them(pairs_file, tmp_path, monkeypatch, capsys):
    calls = []
    _instrument(monkeypatch, calls)
    rc, out, table = _eval(pairs_file, tmp_path)
    assert rc == 0 and len(calls) == 4
    assert "2 succeeded, 0 failed, 0 skipped" in capsys.readouterr().err
    work = tmp_path / "res.json.d"  # the default work folder
    assert sorted(os.listdir(work)) == ["dg-ransac", "options.json", "ransac"]
    assert sorted(os.listdir(work / "dg-ransac")) == ["p0.npz", "p1.npz"] and not _temp_files(tmp_path)
    with np.load(work / "dg-ransac" / "p1.npz") as z:
        info = json.loads(str(z["_info"]))
        assert z["kept"].dtype == bool and info["pair"] == "p1"
        assert info["metrics"]["f1"] == pytest.approx(json.loads(out.read_text())["methods"]["dg-ransac"]["per_pair"][1]["f1"])
    first_json, first_md = out.read_text(), table.read_text()

    calls.clear()
    rc, out, table = _eval(pairs_file, tmp_path, "--resume")
    assert rc == 0 and calls == []  # every (pair, method) read back
    assert "0 succeeded, 0 failed, 2 skipped" in capsys.readouterr().err
    assert out.read_text() == first_json and table.read_text() == first_md  # seconds are stored with the parts

    rc, _, _ = _eval(pairs_file, tmp_path)  # without --resume: recomputed
    assert rc == 0 and len(calls) == 4


def test_eval_cli_interrupted_then_resumed_equals_an_uninterrupted_run(pairs_file, tmp_path, monkeypatch, capsys):
    calls = []
    _instrument(monkeypatch, calls)
    rc, ref_out, ref_table = _eval(pairs_file, tmp_path / "ref")
    assert rc == 0
    run = tmp_path / "run"
    run.mkdir()
    (run / "res.json").write_text("previous run\n")

    _instrument(monkeypatch, calls, fail={("dg-ransac", "p1"): KeyboardInterrupt()})  # Ctrl-C mid-run
    rc, out, table = _eval(pairs_file, run)
    assert rc == 130 and "--resume" in capsys.readouterr().err
    assert out.read_text() == "previous run\n" and not table.exists() and not _temp_files(run)
    parts = sorted(os.path.relpath(os.path.join(d, f), run) for d, _, fs in os.walk(run) for f in fs if f.endswith(".npz"))
    assert parts == ["res.json.d/dg-ransac/p0.npz", "res.json.d/ransac/p0.npz", "res.json.d/ransac/p1.npz"]
    for part in parts:
        with np.load(run / part) as z:
            assert "kept" in z.files  # complete files only

    # a Ctrl-C while the final JSON is being renamed into place leaves the old one and no temporary file
    real_replace = os.replace

    def replace(src, dst):
        if str(dst).endswith("res.json"):
            raise KeyboardInterrupt
        return real_replace(src, dst)

    _instrument(monkeypatch, calls)
    monkeypatch.setattr(os, "replace", replace)
    calls.clear()
    assert _eval(pairs_file, run, "--resume")[0] == 130
    assert calls == [("dg-ransac", "p1")] and (run / "res.json.d" / "dg-ransac" / "p1.npz").exists()
    assert out.read_text() == "previous run\n" and not table.exists() and not _temp_files(run)
    monkeypatch.setattr(os, "replace", real_replace)

    calls.clear()
    capsys.readouterr()
    rc, out, table = _eval(pairs_file, run, "--resume")
    assert rc == 0 and calls == []  # everything was finished by the interrupted runs
    assert "0 succeeded, 0 failed, 2 skipped" in capsys.readouterr().err
    assert _without_seconds(json.loads(out.read_text())) == _without_seconds(json.loads(ref_out.read_text()))
    assert _mask_seconds(table.read_text()) == _mask_seconds(ref_table.read_text())
    assert "p1" in table.read_text() and not _temp_files(tmp_path)


def test_eval_cli_failing_method_stops_or_is_left_out(pairs_file, tmp_path, monkeypatch, capsys):
    calls = []
    _instrument(monkeypatch, calls, fail={("dg-ransac", "p1"): RuntimeError("boom")})
    rc, out, table = _eval(pairs_file, tmp_path)
    err = capsys.readouterr().err
    assert rc == 2 and "pair 'p1' failed (method dg-ransac: RuntimeError: boom)" in err and "Traceback" not in err
    assert not out.exists() and not table.exists()

    rc, out, table = _eval(pairs_file, tmp_path, "--keep-going")
    err = capsys.readouterr().err
    assert rc == 1 and "1 succeeded, 1 failed, 0 skipped" in err and "failed p1: method dg-ransac: RuntimeError: boom" in err
    doc = json.loads(out.read_text())
    assert [p["name"] for p in doc["pairs"]] == ["p0"] and set(doc["failed_pairs"]) == {"p1"}
    assert [len(m["per_pair"]) for m in doc["methods"].values()] == [1, 1]  # p1 left out of every method
    md = table.read_text()
    assert "1 pair(s) failed and are left out" in md and "| p1 |" not in md and "| p0 |" in md

    _instrument(monkeypatch, calls)  # fixed: --resume recomputes only the failed pair
    calls.clear()
    rc, out, _ = _eval(pairs_file, tmp_path, "--keep-going", "--resume")
    assert rc == 0 and sorted(calls) == [("dg-ransac", "p1")]
    assert "1 succeeded, 0 failed, 1 skipped" in capsys.readouterr().err
    assert [p["name"] for p in json.loads(out.read_text())["pairs"]] == ["p0", "p1"]


def test_eval_cli_unreadable_pair_stops_or_is_left_out(pairs_file, tmp_path, capsys):
    doc = json.loads(pairs_file.read_text())
    bad = dict(doc["pairs"][0], name="broken", matches="broken_matches.npz")
    (pairs_file.parent / "broken_matches.npz").write_bytes(b"not a zip")
    path = pairs_file.parent / "with_broken.json"
    path.write_text(json.dumps({"pairs": [doc["pairs"][0], bad, doc["pairs"][1]]}))
    rc, out, _ = _eval(path, tmp_path)
    err = capsys.readouterr().err
    assert rc == 2 and "pair 'broken' failed (loading:" in err and "cannot read matches file" in err and not out.exists()
    rc, out, _ = _eval(path, tmp_path, "--keep-going")
    err = capsys.readouterr().err
    assert rc == 1 and "2 succeeded, 1 failed, 0 skipped" in err
    res = json.loads(out.read_text())
    assert [p["name"] for p in res["pairs"]] == ["p0", "p1"] and "cannot read matches" in res["failed_pairs"]["broken"]


@pytest.mark.parametrize("change, message", [
    (["--threshold", "2"], "threshold 3.0 there, 2.0 now"),
    (["--seed", "1"], "seed 0 there, 1 now"),
    (["--depth-noise", "0.5"], "depth_noise None there, 0.5 now"),
])
def test_eval_cli_resume_refuses_other_options(pairs_file, tmp_path, monkeypatch, capsys, change, message):
    calls = []
    _instrument(monkeypatch, calls)
    assert _eval(pairs_file, tmp_path)[0] == 0
    calls.clear()
    capsys.readouterr()
    rc, _, _ = _eval(pairs_file, tmp_path, "--resume", *change)
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "--resume" in err and calls == []  # refused before any work
    (tmp_path / "res.json.d" / "options.json").unlink()  # the parts themselves carry their options too
    rc, _, _ = _eval(pairs_file, tmp_path, "--resume", *change)
    assert rc == 2 and message in capsys.readouterr().err and calls == []


def test_eval_cli_resume_recomputes_a_pair_whose_input_changed(pairs_file, tmp_path, monkeypatch, capsys):
    data = tmp_path / "data"
    shutil.copytree(pairs_file.parent, data)
    calls = []
    _instrument(monkeypatch, calls)
    assert _eval(data / "pairs.json", tmp_path / "r")[0] == 0
    with np.load(data / "m1.npz") as z:
        np.savez(data / "m1.npz", kpts0=z["kpts0"][:-20], kpts1=z["kpts1"][:-20])
    calls.clear()
    capsys.readouterr()
    rc, out, _ = _eval(data / "pairs.json", tmp_path / "r", "--resume")
    err = capsys.readouterr().err
    assert rc == 0 and sorted(calls) == [("dg-ransac", "p1"), ("ransac", "p1")] and "input changed" in err
    assert "1 succeeded, 0 failed, 1 skipped" in err
    with np.load(pairs_file.parent / "m1.npz") as z:
        assert json.loads(out.read_text())["pairs"][1]["num_putative"] == len(z["kpts0"]) - 20


def test_evaluate_api_keep_going_batch():
    pairs = [_plane_pair(0, n=200), _plane_pair(1, n=200)]
    boom = E.Method("boom", lambda p, t, s: (_ for _ in ()).throw(RuntimeError("bad")) if p.name == "planes1" else
                    np.ones(len(p.kpts0), bool), "boom", "peer")
    E.register_method(boom)
    try:
        with pytest.raises(InvalidInputError, match="pair 'planes1' failed \\(method boom: RuntimeError: bad\\)"):
            E.evaluate(pairs, ["ransac", "boom"])
        batch = E.EvalBatch(keep_going=True, warn=lambda msg: None)
        res = E.evaluate(pairs, ["ransac", "boom"], batch=batch)
        assert [p["name"] for p in res["pairs"]] == ["planes0"] and list(res["failed_pairs"]) == ["planes1"]
        assert res["methods"]["ransac"]["summary"]["pairs"] == 1
        assert batch.summary(pairs).as_dict() == {"succeeded": 1, "failed": 1, "skipped": 0,
                                                  "errors": {"planes1": "method boom: RuntimeError: bad"}}
    finally:
        del E.METHODS["boom"]
