"""``depthguided verify`` in hloc mode on Ray Data: features.h5 + matches.h5 + pairs.txt -> filtered matches.h5.

The output is the local run's (:func:`depthguided_torch.sfm.drivers.verify_hloc`), group for group:

1. **Plan, on the driver, as the local run.** The local run's own planning function
   (:func:`~depthguided_torch.sfm.drivers.plan_hloc`): the same checks before any work (files,
   pairs, every pair's group found as hloc's ``find_pair`` finds it, keypoints, match indices,
   depth maps), the same resume rule (pairs already in an existing ``out`` are kept unless
   ``overwrite``), the same batches (windows of 8 batches sorted by match count), so each pair
   is verified next to the same pairs.
2. **Verify, on the workers.** A dataset of those batches (one row per batch, its pairs as JSON)
   goes through ``map_batches`` with a callable class (:class:`_VerifyWorker`) on a fixed actor
   pool (``ray.data.ActorPoolStrategy(size=workers)``, ``num_gpus`` per actor). Each actor opens
   features.h5 and matches.h5 read-only once and builds its depth source (a depth folder or the
   ONNX session) once, in ``__init__``; per batch it reads the groups, calls the pure per-batch
   function :func:`~depthguided_torch.sfm.verify.verify_pairs` and returns each pair's filtered
   ``matches0`` / ``matching_scores0`` (as bytes, dtypes kept) and its configuration.
3. **Write, on the driver.** One HDF5 file takes one writer, so the results flow back to the
   driver, in the planned order (``preserve_order``), and go into the output through the local
   run's :class:`~depthguided_torch.sfm.hloc_io.MatchesWriter`: the same groups in the same order,
   the whole file renamed into place at the end (an interrupted run leaves ``out`` as it was, and a
   resumed run keeps the pairs of the previous ``out``, as locally).

Why not per-pair part files assembled at the end: they would let a killed run keep its finished
pairs, but the local run's contract is one atomic file, and the assembly would read every result
back once more; streaming to the one writer keeps the driver's memory at a few batches (Ray Data's
backpressure) and the output identical. What each pair sends back is its ``matches0`` (4 bytes per
keypoint of its first image with int32, 2 with hloc's int16) and scores.
"""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np

from ..sfm.options import VerifyOptions
from .ray_runtime import (
    RayWorkerError,
    check_address,
    check_resources,
    ray_runtime,
    worker_error,
)

__all__ = ["verify_hloc_on_ray"]


def _pack(a: np.ndarray | None) -> tuple[bytes, str]:
    if a is None:
        return b"", ""
    a = np.ascontiguousarray(a)
    return a.tobytes(), a.dtype.str


def _unpack(data: bytes, dtype: str) -> np.ndarray | None:
    return None if not dtype else np.frombuffer(data, dtype=np.dtype(dtype)).copy()


class _Verified:
    """What :meth:`~depthguided_torch.sfm.drivers.VerifySummary.add` reads of a pair's verification."""

    def __init__(self, config: str, num_matches: int, num_inliers: int):
        self.config, self.num_matches, self.num_inliers = config, num_matches, num_inliers


class _VerifyWorker:
    """A Ray Data actor: opens the h5 inputs read-only and builds the depth source once, then verifies planned batches."""

    def __init__(self, features: str, matches: str, depth: dict, options: dict, needs_cuda: bool = False):
        import torch

        from ..sfm import hloc_io
        from ..sfm.drivers import ImageCache, depth_source
        from ..sfm.verify import resolve_device

        if needs_cuda and not torch.cuda.is_available():
            import socket

            raise RayWorkerError(f"a worker on {socket.gethostname()} was given a GPU but CUDA is not available there")
        self.options = dict(options)
        self.device = resolve_device(self.options.pop("device"))
        self.ffile = hloc_io.open_h5(features, "features file")
        self.mfile = hloc_io.open_h5(matches, "matches file")
        source = depth_source(depth["depth_dir"], depth["depth_model"], depth["image_dir"], self.device, depth["depth_family"],
                              depth["point_depth"])
        ffile = self.ffile
        self.cache = ImageCache(lambda name: (hloc_io.read_keypoints(ffile, name), hloc_io.read_image_size(ffile, name)), source)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        from ..sfm import hloc_io
        from ..sfm.verify import PairInput, verify_pairs

        cols: dict[str, list] = {k: [] for k in ("batch", "position", "group", "m0", "m0_dtype", "s0", "s0_dtype",
                                                  "config", "num_matches", "num_inliers")}
        for index, pairs_json in zip(batch["batch"], batch["pairs"]):
            inputs, groups = [], []
            for key, first, second in json.loads(str(pairs_json)):
                (k0, d0), (k1, d1) = self.cache(first), self.cache(second)
                groups.append(hloc_io.read_group(self.mfile, key, first, second))
                inputs.append(PairInput(k0, k1, groups[-1].index_pairs(), d0, d1, name=f"{first} {second}"))
            results = verify_pairs(inputs, device=self.device, **self.options)
            for position, (hm, r) in enumerate(zip(groups, results)):
                m0, s0 = hloc_io.filtered_matches(hm, r.inlier_mask)
                (mb, md), (sb, sd) = _pack(m0), _pack(s0)
                for k, v in (("batch", int(index)), ("position", position), ("group", hm.group), ("m0", mb), ("m0_dtype", md),
                             ("s0", sb), ("s0_dtype", sd), ("config", r.config), ("num_matches", int(r.num_matches)),
                             ("num_inliers", int(r.num_inliers))):
                    cols[k].append(v)
        return {k: np.array(v, dtype=object) if k in ("group", "m0", "m0_dtype", "s0", "s0_dtype", "config") else np.array(v)
                for k, v in cols.items()}

    def __del__(self):
        for f in (getattr(self, "ffile", None), getattr(self, "mfile", None)):
            try:
                if f is not None:
                    f.close()
            except Exception:  # noqa: BLE001, S110 - closing a read-only file at exit
                pass


def verify_hloc_on_ray(
    features,
    matches,
    pairs,
    out,
    *,
    workers: int = 1,
    gpus_per_worker: float | None = None,
    cpus_per_worker: float = 1.0,
    address: str | None = None,
    num_cpus: int | None = None,
    **options,
):
    """:func:`~depthguided_torch.sfm.drivers.verify_hloc` on Ray Data (see the module docstring).

    ``features``, ``matches``, ``pairs``, ``out`` and the ``**options``
    (:class:`~depthguided_torch.sfm.options.VerifyOptions`) are
    :func:`~depthguided_torch.sfm.drivers.verify_hloc`'s, but ``progress`` defaults to False
    (``point_depth`` must pickle: it runs in the workers),
    and the result is its :class:`~depthguided_torch.sfm.drivers.VerifySummary`. The files must
    be on a filesystem every worker sees (the workers read the inputs, the driver writes ``out``).

    Args:
        workers: actors in the pool (each opens the inputs and holds a depth session).
        gpus_per_worker: GPUs per actor; None: 1 when the cluster has a GPU for every worker and
            ``device`` is not ``"cpu"``, else 0. ``device`` None lets each worker pick CUDA when it
            sees a GPU.
        cpus_per_worker, address, num_cpus: as :func:`~depthguided_torch.distributed.ray_pairs.match_pairs_on_ray`.
    """
    import dataclasses

    from ..sfm import hloc_io
    from ..sfm.drivers import VerifySummary, plan_hloc, progress_bar
    from ..sfm.errors import SfmInputError
    from ..sfm.processes import planning_workers

    opts = VerifyOptions.parse(options, "verify_hloc_on_ray", progress=False)
    if opts.processes not in (None, 1):
        raise SfmInputError(f"processes={opts.processes}: on Ray the workers (workers=) verify side by side, each in its own process")
    t0 = time.perf_counter()
    if address is not None:  # an unreachable cluster is reported before the inputs are read
        check_address(address)
    features, matches, out = (os.path.abspath(os.fspath(p)) for p in (features, matches, out))
    # the workers see absolute paths; a model file is checked here, the model is built in the workers
    absolute = {k: os.path.abspath(os.fspath(v)) for k in ("depth_dir", "image_dir") if (v := getattr(opts, k)) is not None}
    if isinstance(opts.depth_model, (str, os.PathLike)):
        absolute["depth_model"] = os.path.abspath(os.fspath(opts.depth_model))
    opts = dataclasses.replace(opts, **absolute)
    if isinstance(opts.depth_model, str):
        if not os.path.isfile(opts.depth_model):
            raise SfmInputError(f"depth model {opts.depth_model!r} does not exist")
        if opts.image_dir is None or not os.path.isdir(opts.image_dir):
            raise SfmInputError(f"a depth model needs image_dir, the folder of the images; got {opts.image_dir!r}")

    # 1. the local driver's plan: checks, resume, batches
    plan = plan_hloc(features, matches, pairs, out, overwrite=opts.overwrite, batch_size=opts.batch_size,
                     batch_matches=opts.batch_matches, workers=planning_workers(opts.device), depth_dir=opts.depth_dir)
    summary = VerifySummary(pairs=plan.pairs, skipped=plan.skipped, out=out)
    batches = plan.batches

    with ray_runtime(address, num_cpus=num_cpus) as ray:
        gpus = gpus_per_worker
        if gpus is None:
            cluster_gpus = ray.cluster_resources().get("GPU", 0.0)
            gpus = 1.0 if cluster_gpus >= workers and str(opts.device) != "cpu" else 0.0
        check_resources(ray, workers, cpus_per_worker, gpus)
        worker_options = {**opts.verify_kwargs(), "device": opts.device}
        depth = {k: getattr(opts, k) for k in ("depth_dir", "depth_model", "image_dir", "depth_family", "point_depth")}
        bar = progress_bar(len(plan.todo), opts.progress, "verifying on Ray")
        ctx = ray.data.DataContext.get_current()
        preserve = ctx.execution_options.preserve_order
        try:
            with hloc_io.MatchesWriter(out, keep_from=out if plan.keep else None, keep=plan.keep) as writer:
                if batches:
                    records = [{"batch": i, "pairs": json.dumps([list(p) for p in b])} for i, b in enumerate(batches)]
                    blocks = max(1, min(len(records), max(4 * workers, math.ceil(len(records) / 64))))
                    ctx.execution_options.preserve_order = True  # results reach the one writer in the local order
                    ds = ray.data.from_items(records, override_num_blocks=blocks).map_batches(
                        _VerifyWorker,
                        fn_constructor_kwargs={"features": features, "matches": matches, "depth": depth, "options": worker_options,
                                               "needs_cuda": gpus > 0},
                        batch_size=1,  # one planned batch (up to ``batch_size`` pairs) per call
                        compute=ray.data.ActorPoolStrategy(size=workers),
                        num_cpus=cpus_per_worker,
                        **({"num_gpus": gpus} if gpus > 0 else {}),
                    )
                    try:
                        for res in ds.iter_batches(batch_size=None):
                            order = sorted(range(len(res["group"])), key=lambda i: (int(res["batch"][i]), int(res["position"][i])))
                            for i in order:
                                writer.add(str(res["group"][i]), _unpack(res["m0"][i], str(res["m0_dtype"][i])),
                                           _unpack(res["s0"][i], str(res["s0_dtype"][i])))
                                summary.add([_Verified(str(res["config"][i]), int(res["num_matches"][i]), int(res["num_inliers"][i]))])
                            if bar is not None:
                                bar.update(len(order))
                    except Exception as exc:  # noqa: BLE001 - Ray wraps a worker's error: report its cause in one line
                        raise worker_error(exc) from None
                writer.commit()
        finally:
            ctx.execution_options.preserve_order = preserve
            if bar is not None:
                bar.close()
    summary.seconds = time.perf_counter() - t0
    return summary


verify_hloc_on_ray.__signature__ = VerifyOptions.signature_of(verify_hloc_on_ray, progress=False)
