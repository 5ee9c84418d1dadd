"""Verification in a pool of CPU processes (``processes > 1``, and the default ``processes=None``
where it makes one): the in-process run's results, bit for bit, in both driver modes; errors in
a worker reach the caller; the options' rules."""

import os
from concurrent.futures.process import BrokenProcessPool

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")
h5py = pytest.importorskip("h5py")

from sfm_scenes import geometries, synthetic_database
from test_sfm_hloc import _group, _hloc_files, _keys

import depthguided_torch as dg
from depthguided_torch.cli import main as cli_main
from depthguided_torch.sfm.errors import BadMatchesError, SfmInputError
from depthguided_torch.sfm.processes import (
    auto_processes,
    processes_device,
    verified_batches,
)
from depthguided_torch.sfm.verify import PairInput

OPTS = {"progress": False, "batch_size": 3}


def _same_geometries(a, b):
    ga, gb = geometries(a), geometries(b)
    assert set(ga) == set(gb) and ga
    for key, t in ga.items():
        u = gb[key]
        assert int(t.config) == int(u.config)
        np.testing.assert_array_equal(np.asarray(t.inlier_matches), np.asarray(u.inlier_matches))
        for m in ("F", "E", "H"):
            np.testing.assert_array_equal(np.asarray(getattr(t, m)), np.asarray(getattr(u, m)))


@pytest.mark.slow
def test_database_verified_in_processes_equals_the_in_process_run(tmp_path):
    one, two = tmp_path / "one.db", tmp_path / "two.db"
    synthetic_database(one, images=5, points=150)
    two.write_bytes(one.read_bytes())
    s1 = dg.verify_colmap_database(one, device="cpu", processes=1, **OPTS)
    s2 = dg.verify_colmap_database(two, processes=2, **OPTS)  # device None: the CPU with processes > 1
    assert (s2.pairs, s2.verified, s2.skipped) == (s1.pairs, s1.verified, s1.skipped) == (10, 10, 0)
    assert s2.configs == s1.configs
    _same_geometries(one, two)
    # resume works the same way: nothing left to do
    again = dg.verify_colmap_database(two, processes=2, **OPTS)
    assert (again.verified, again.skipped) == (0, 10)


@pytest.mark.slow
def test_hloc_verified_in_processes_equals_the_in_process_run(tmp_path):
    features, matches, pairs, *_ = _hloc_files(tmp_path, images=4, points=100)
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    dg.verify_hloc(features, matches, pairs, one, device="cpu", processes=1, **OPTS)
    dg.verify_hloc(features, matches, pairs, two, device="cpu", processes=2, **OPTS)
    assert _keys(one) == _keys(two) and _keys(one)
    for key in _keys(one):
        for x, y in zip(_group(one, key), _group(two, key)):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)


def test_an_error_in_a_worker_is_raised_for_its_batch_after_the_batches_before_it():
    rng = np.random.default_rng(0)
    k = rng.uniform(0, 100, (30, 2))
    good = PairInput(k, k + 1.0, np.stack([np.arange(30), np.arange(30)], 1))
    bad = PairInput(k, k, np.array([[0, 99]]))  # index 99 is not a keypoint of the second image
    batches = [[good], [bad], [good]]
    seen = []
    with pytest.raises(BadMatchesError):
        for batch, results in verified_batches(batches, lambda b: b, device="cpu", processes=2, seed=0):
            seen.append((batch, results))
    assert len(seen) == 1 and seen[0][0] == [good] and len(seen[0][1]) == 1
    # the in-process run gives the same first result
    (_, local), = [next(verified_batches(batches[:1], lambda b: b, device="cpu", seed=0))]
    np.testing.assert_array_equal(local[0].inlier_matches, seen[0][1][0].inlier_matches)


@pytest.mark.slow
def test_spawned_workers_give_the_same_results(monkeypatch):
    """The start method of macOS and Windows (each worker imports the package afresh)."""
    from depthguided_torch.sfm import processes

    monkeypatch.setattr(processes, "start_method", lambda: "spawn")
    rng = np.random.default_rng(1)
    k = rng.uniform(0, 200, (60, 2))
    pairs = [PairInput(k, k + rng.normal(0, 0.3, (60, 2)) + [5.0, 1.0], np.stack([np.arange(60)] * 2, 1)) for _ in range(3)]
    batches = [pairs[:2], pairs[2:]]
    here = [r for _, rs in verified_batches(batches, lambda b: b, device="cpu", seed=0) for r in rs]
    there = [r for _, rs in verified_batches(batches, lambda b: b, device="cpu", processes=2, seed=0) for r in rs]
    assert len(here) == len(there) == 3
    for a, b in zip(here, there):
        assert a.config == b.config and a.num_inliers == b.num_inliers > 0
        np.testing.assert_array_equal(a.inlier_matches, b.inlier_matches)
        np.testing.assert_array_equal(np.asarray(a.F), np.asarray(b.F))


def _die(inputs, verify_kwargs):
    os._exit(3)  # a worker killed mid-batch (out of memory, a crash)


def test_a_dead_worker_stops_the_run_with_an_error(monkeypatch):
    from depthguided_torch.sfm import processes

    monkeypatch.setattr(processes, "_verify", _die)
    k = np.random.default_rng(2).uniform(0, 100, (30, 2))
    batches = [[PairInput(k, k + 1.0, np.stack([np.arange(30)] * 2, 1))]] * 3
    with pytest.raises(BrokenProcessPool):
        list(verified_batches(batches, lambda b: b, device="cpu", processes=2, seed=0))


def test_the_default_verifies_in_one_worker_per_torch_thread_on_the_cpu(monkeypatch, tmp_path):
    """processes=None: a pool of min(torch threads, batches) forked workers on the CPU (Linux),
    with the in-process run's results; 1 where workers would be spawned or for one batch."""
    from depthguided_torch.sfm import drivers, processes

    monkeypatch.setattr(processes.torch, "get_num_threads", lambda: 3)
    assert auto_processes(2, "cpu", 10) == 2  # given: as given
    assert auto_processes(None, "cpu", 1) == 1  # one batch: no pool
    if processes.start_method() == "fork":
        assert auto_processes(None, "cpu", 10) == 3  # one per torch thread
        assert auto_processes(None, "cpu", 2) == 2  # at most one per batch
        assert auto_processes(None, None, 10) == (1 if processes.torch.cuda.is_available() else 3)
        from types import SimpleNamespace

        with monkeypatch.context() as m:  # a multiprocessing.Pool worker may not start processes
            m.setattr(processes.multiprocessing, "current_process", lambda: SimpleNamespace(daemon=True))
            assert auto_processes(None, "cpu", 10) == 1
    monkeypatch.setattr(processes, "start_method", lambda: "spawn")
    assert auto_processes(None, "cpu", 10) == 1  # spawned workers re-import torch: not by default
    monkeypatch.undo()
    if processes.start_method() != "fork":
        return
    monkeypatch.setattr(processes.torch, "get_num_threads", lambda: 2)
    used = []
    original = drivers.verified_batches

    def recording(*args, processes, **kwargs):
        used.append(processes)
        return original(*args, processes=processes, **kwargs)

    monkeypatch.setattr(drivers, "verified_batches", recording)
    one, two = tmp_path / "one.db", tmp_path / "two.db"
    synthetic_database(one, images=4, points=100)  # 6 pairs: 2 batches of 3
    two.write_bytes(one.read_bytes())
    dg.verify_colmap_database(one, device="cpu", processes=1, **OPTS)
    dg.verify_colmap_database(two, device="cpu", **OPTS)
    assert used == [1, 2]
    _same_geometries(one, two)


def test_processes_rules():
    assert processes_device(2, None).type == "cpu"
    assert processes_device(3, "cpu").type == "cpu"
    with pytest.raises(SfmInputError, match="processes > 1 verifies on the CPU"):
        processes_device(2, "cuda")
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="processes"):
            dg.verify_colmap_database("nowhere.db", processes=bad, progress=False)
    from depthguided_torch.distributed.ray_verify import verify_hloc_on_ray

    with pytest.raises(SfmInputError, match="on Ray the workers"):  # before any file or Ray work
        verify_hloc_on_ray("f.h5", "m.h5", "p.txt", "o.h5", processes=2)


@pytest.mark.parametrize("args, message", [
    (["verify", "x.db", "--processes", "0"], "--processes must be at least 1"),
    (["verify", "x.db", "--processes", "two"], "--processes must be 'auto' or a whole number, got 'two'"),
    (["verify", "--features", "f.h5", "--matches", "m.h5", "--pairs", "p.txt", "--out", "o.h5", "--processes", "2", "--ray"],
     "--processes runs a local pool"),
])
def test_cli_refuses_bad_processes(args, message, capsys):
    assert cli_main(args) == 2
    assert message in capsys.readouterr().err


def test_the_batching_benchmark_runs_and_writes_its_table(tmp_path, capsys):
    from benchmark_scripts import load_benchmark_script

    bench = load_benchmark_script("bench_verify_batches.py", "bench_verify_batches")
    out = tmp_path / "b.json"
    assert bench.main(["--points", "40", "--images", "4", "--repeats", "1", "--out", str(out)]) == 0
    import json

    got = json.loads(out.read_text())
    (row,) = got["rows"]
    assert row["pairs"] == 6 and row["matches_per_pair"] > 0
    # pycolmap, 16 pairs a batch in 1 and 2 processes, and each budget (60,000 and 20,000) in one
    # process and in the default pool
    assert len(row["median_s"]) == 7 and all(v > 0 for v in row["median_s"].values())
    assert sum(label.startswith("budget 60000") for label in row["median_s"]) == 2
    assert "matches a pair" in capsys.readouterr().out
