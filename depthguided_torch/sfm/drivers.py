"""The two verification drivers: a COLMAP database in place, and hloc match files to a new file.

Both read the pairs, verify them in batches with :func:`.verify.verify_pairs` (on the device, or
in a pool of CPU processes, the default on the CPU: :mod:`.processes`), and write the results;
both resume: work already done is kept unless ``overwrite=True``.

- :func:`verify_colmap_database` writes one ``pycolmap.TwoViewGeometry`` per pair. Pairs that
  already have one are skipped (resume) unless ``overwrite``. Keypoints of cameras with lens
  distortion are verified in their undistorted image (``undistort=True``, :mod:`.distortion`).
  Each batch is written in one transaction, so an interrupted run leaves every pair either
  verified or untouched. All names, keypoints and depth maps are checked before the first write.
- :func:`verify_hloc` writes a matches file in hloc's layout (the input's group names and
  dtypes) with rejected matches set to -1 and score 0. Pairs already in an existing ``out`` are
  kept and skipped unless ``overwrite``; ``out`` is written once, atomically, at the end (an
  interrupted run leaves it as it was).
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from .distortion import distorts, raw_models, undistort_keypoints
from .errors import (
    MissingKeypointsError,
    MissingMatchesError,
    SfmInputError,
    UnknownImageError,
)
from .options import VerifyOptions, check_depth_choice
from .processes import (
    auto_processes,
    planning_workers,
    processes_device,
    verified_batches,
)
from .verify import CONFIGS, PairInput, resolve_device

__all__ = ["HlocPlan", "ImageCache", "VerifyOptions", "VerifySummary", "depth_source", "plan_hloc", "progress_bar",
           "verify_colmap_database", "verify_hloc"]


@dataclass
class VerifySummary:
    """What a verification run did.

    Attributes:
        pairs: pairs considered (the pairs file's, or every matched pair of the database).
        verified: pairs verified and written now (degenerate ones included).
        skipped: pairs left as they were (already verified; resume).
        degenerate: verified pairs with fewer than ``min_num_inliers`` kept matches.
        seconds: wall time of the run.
        configs: verified pairs per configuration.
        matches, inliers: putative and kept matches over the verified pairs.
        out: where the results went.
    """

    pairs: int = 0
    verified: int = 0
    skipped: int = 0
    degenerate: int = 0
    seconds: float = 0.0
    configs: dict[str, int] = field(default_factory=lambda: {c: 0 for c in CONFIGS})
    matches: int = 0
    inliers: int = 0
    out: str = ""

    def as_dict(self) -> dict:
        return asdict(self)

    def add(self, results) -> None:
        """Count verified pairs (anything with ``config``, ``num_matches``, ``num_inliers``, e.g.
        :class:`~.verify.PairVerification`)."""
        for r in results:
            self.verified += 1
            self.degenerate += r.config == "DEGENERATE"
            self.configs[r.config] = self.configs.get(r.config, 0) + 1
            self.matches += r.num_matches
            self.inliers += r.num_inliers

    def line(self) -> str:
        """The closing line of ``depthguided match --pairs`` (:class:`~depthguided_torch.batch.BatchSummary`)."""
        from ..batch import BatchSummary

        return BatchSummary(succeeded=self.verified, failed=0, skipped=self.skipped).line(self.out)

    def details(self) -> str:
        kept = f"{self.inliers} of {self.matches} matches kept" if self.matches else "no matches"
        cfg = ", ".join(f"{v} {k}" for k, v in self.configs.items() if v)
        return f"{self.degenerate} degenerate; {kept}; {cfg or 'nothing verified'}; {self.seconds:.1f} s"


def depth_source(depth_dir=None, depth_model=None, image_dir=None, device=None, depth_family: str = "auto", point_depth=None):
    """None (2D mode), a :class:`~.image_depth.DepthFolder`, a :class:`~.image_depth.DepthModelRunner`,
    or ``point_depth`` itself: a callable ``(image name, keypoints (N, 2) in pixel centres, (width,
    height) or None) -> (N,)`` depth (NaN invalid), e.g. from LiDAR or a known model."""
    from .image_depth import DepthFolder, DepthModelRunner

    check_depth_choice(depth_dir, depth_model, point_depth)
    if point_depth is not None:
        return point_depth
    if depth_dir is not None:
        return DepthFolder(depth_dir)
    if depth_model is not None:
        return DepthModelRunner(depth_model, image_dir, device=resolve_device(device), family=depth_family)
    return None


def progress_bar(total: int, enabled: bool, desc: str):
    """A tqdm bar over ``total`` pairs, or None (disabled, or tqdm is not installed)."""
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is optional
        return None
    return tqdm(total=total, unit="pair", desc=desc)


class ImageCache:
    """Keypoints (and depth at them) of the most recently used images, computed once each.

    ``undistort(name, kpts)``: where given, the keypoints the verification sees (the camera's
    undistorted image, :mod:`.distortion`; None for a camera without distortion); depth is
    sampled at the raw keypoints, which :meth:`raw` returns (a depth map from ``depth`` is
    sampled there, by the cache, for the images it undistorts)."""

    def __init__(self, load: Callable[[str], tuple[np.ndarray, tuple[int, int] | None]], depth, size: int = 512,
                 undistort: Callable[[str, np.ndarray], np.ndarray | None] | None = None):
        self.load, self.depth, self.size, self.undistort = load, depth, size, undistort
        self.items: OrderedDict[str, tuple] = OrderedDict()

    def _item(self, name: str) -> tuple:
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        kpts, wh = self.load(name)
        d = self.depth(name, kpts, wh) if self.depth is not None else None
        seen = self.undistort(name, kpts) if self.undistort is not None else None
        if seen is not None and d is not None and np.ndim(d) == 2:  # a map: sampled here, at the raw keypoints
            from .image_depth import depth_at_keypoints

            d = depth_at_keypoints(d, kpts, None)
        self.items[name] = item = (kpts if seen is None else seen, d, kpts)
        if len(self.items) > self.size:
            self.items.popitem(last=False)
        return item

    def __call__(self, name: str):
        """``(keypoints the verification sees, depth at them or None)``."""
        kpts, d, _ = self._item(name)
        return kpts, d

    def raw(self, name: str) -> np.ndarray:
        """The image's keypoints as loaded (before undistortion)."""
        return self._item(name)[2]


#: batches of a window: the pairs of this many batches' worth are sorted by match count together
_WINDOW_BATCHES = 8


def _batches(items: list, counts: list[int], batch_size: int, batch_matches: int, workers: int = 1) -> list[list]:
    """Batches of at most ``batch_size`` pairs and ``batch_matches`` putative matches (a larger
    pair is a batch of its own): many small pairs share a call, whose fixed cost is most of
    theirs. With ``workers`` > 1 the budget is lowered to give every worker two batches at least
    where the pairs allow. Within windows of ``_WINDOW_BATCHES`` batches' worth the pairs are
    sorted by match count (less padding, while images stay local for the caches)."""
    from ..core.check import check_positive

    check_positive("batch_size", batch_size, integer=True)
    check_positive("batch_matches", batch_matches, integer=True)
    if workers > 1:
        batch_matches = max(1, min(batch_matches, -(-sum(counts) // (2 * workers))))
    out = []
    start = 0
    while start < len(items):
        end, total = start, 0
        while end < len(items) and end - start < _WINDOW_BATCHES * batch_size and (
                end == start or total + counts[end] <= _WINDOW_BATCHES * batch_matches):
            total += counts[end]
            end += 1
        batch, size = [], 0
        for i in sorted(range(start, end), key=lambda i: counts[i]):
            if batch and (len(batch) == batch_size or size + counts[i] > batch_matches):
                out.append(batch)
                batch, size = [], 0
            batch.append(items[i])
            size += counts[i]
        out.append(batch)
        start = end
    return out


@dataclass
class HlocPlan:
    """What a run in hloc mode does, decided before any work (:func:`plan_hloc`).

    Attributes:
        pairs: the pairs of the pairs file.
        todo: ``(group, first, second)`` of the pairs to verify (the group in the matches file, its
            two images in the group's order), in the pairs file's order.
        keep: groups of an existing ``out`` kept as they are (resume), sorted.
        skipped: pairs of the pairs file left as they were.
        batches: ``todo`` in batches (:func:`_batches`: sorted by match count within windows of 8 batches).
    """

    pairs: int
    todo: list[tuple[str, str, str]]
    keep: list[str]
    skipped: int
    batches: list[list[tuple[str, str, str]]]


def plan_hloc(features, matches, pairs, out, *, overwrite: bool = False, batch_size: int = VerifyOptions.batch_size,
              batch_matches: int = VerifyOptions.batch_matches,
              workers: int = 1, depth_dir=None) -> HlocPlan:
    """Plan a run in hloc mode (:func:`verify_hloc` and its Ray form), checking everything first.

    Checks: the input files exist, ``out`` is not ``matches``, every image of a pair is in
    ``features`` with keypoints, every pair is in ``matches`` (found as hloc's ``find_pair``), its
    match indices fit the keypoints, and ``depth_dir`` (a folder of depth maps, or None) has a
    map of every image. Pairs already in an existing ``out`` are kept unless ``overwrite``.
    Reads keypoint counts and matches only (no depth is computed). The batches: see
    :func:`_batches` (``workers``: how many verify them side by side).

    Raises:
        SfmInputError, UnknownImageError, MissingKeypointsError, MissingMatchesError,
        MissingDepthError, MatchIndexOverflowError, BadMatchesError.
    """
    from . import hloc_io
    from .image_depth import DepthFolder
    from .pairs import read_image_pairs

    for path, what in ((features, "features file"), (matches, "matches file")):
        if not os.path.isfile(os.fspath(path)):
            raise SfmInputError(f"{what} {os.fspath(path)!r} does not exist")
    out = os.fspath(out)
    if os.path.abspath(out) == os.path.abspath(os.fspath(matches)):
        raise SfmInputError(f"out {out!r} is the matches file itself; write the filtered matches to another file")
    pair_list = read_image_pairs(pairs)
    folder = DepthFolder(depth_dir) if depth_dir is not None else None
    ffile = hloc_io.open_h5(features, "features file")
    mfile = hloc_io.open_h5(matches, "matches file")
    try:
        previous = set()
        if os.path.exists(out) and not overwrite:
            with hloc_io.open_h5(out, "out file") as old:
                previous = set(_groups_with_matches(old))
        plan = []
        for n0, n1 in pair_list:
            for n in (n0, n1):
                if n not in ffile:
                    raise UnknownImageError(f"pairs file {os.fspath(pairs)!r}: image {n!r} is not in the features file {os.fspath(features)!r}")
                if "keypoints" not in ffile[n]:
                    raise MissingKeypointsError(f"features file {os.fspath(features)!r}: image {n!r} has no keypoints")
            key, rev = hloc_io.find_pair(mfile, n0, n1)
            plan.append((key, n1, n0) if rev else (key, n0, n1))
        if folder is not None:
            for n in sorted({n for _, a, b in plan for n in (a, b)}):
                folder.path(n)
        todo = [p for p in plan if p[0] not in previous]
        keep = sorted({p[0] for p in plan if p[0] in previous})
        sizes: dict[str, int] = {}
        counts = []
        for key, first, second in todo:
            for n in (first, second):
                if n not in sizes:
                    sizes[n] = len(hloc_io.read_keypoints(ffile, n))
            hm = hloc_io.read_group(mfile, key, first, second)
            hloc_io.check_matches(hm, sizes[first], sizes[second], f"matches file {os.fspath(matches)!r}")
            counts.append(int((hm.matches0 > -1).sum()))
    finally:
        ffile.close()
        mfile.close()
    return HlocPlan(len(pair_list), todo, keep, len(plan) - len(todo), _batches(todo, counts, batch_size, batch_matches, workers))


def verify_colmap_database(database, *, pairs=None, **options) -> VerifySummary:
    """Verify the matches of a COLMAP database with the filter and write its two-view geometries.

    Args:
        database: path of an existing COLMAP database (keypoints and matches imported, e.g. by hloc).
        pairs: optional pairs file of image names (``NAME0 NAME1`` per line); default: every matched pair.
        **options: the options of :class:`~.options.VerifyOptions`, checked before anything is read:
            ``depth_dir`` (folder of depth maps matched by image name, see :mod:`.image_depth`),
            ``depth_model`` (an ONNX monocular depth model, or a depth module, run over
            ``image_dir``), ``image_dir``, ``point_depth`` (or a callable ``(name, keypoints (N, 2),
            (width, height)) -> (N,)`` depth per keypoint), ``depth_family``; the filter's
            ``strategy`` (``"epipolar_local"``), ``method`` (``"magsac++"``), ``threshold`` (3 px),
            ``seed`` (0), ``filter_conf``; ``device`` (None: CUDA when available); ``batch_size``
            (256 pairs a batch at most) and ``batch_matches`` (60,000 putative matches a batch at
            most, see :func:`_batches`); ``processes`` (None: one per torch thread on the CPU where workers fork,
            else 1; 1: in this process; more: a pool of CPU processes verifying batches side by
            side; bit-identical results either way, see :mod:`.processes`);
            ``min_num_inliers`` (15: fewer kept matches make a pair ``DEGENERATE``, written with
            no inliers); ``undistort`` (True: the keypoints of cameras with lens distortion are
            verified in their undistorted image, F and H written as raw-pixel fits, see
            :mod:`.distortion`; False: the raw keypoints); ``overwrite`` (re-verify pairs that
            already have a two-view geometry; default: skip them); ``progress`` (a tqdm bar).
            Unknown options are errors.

    Returns:
        :class:`VerifySummary`.

    Raises:
        SfmInputError: an unknown or bad option.
        DatabaseNotFoundError, NotAColmapDatabaseError: no database at ``database``.
        UnknownImageError, MissingMatchesError: a pair of ``pairs`` is not in the database.
        MissingKeypointsError, MissingDepthError: an image of a pair has no keypoints / depth map.
        All before anything is written.
    """
    from . import colmap_db
    from .pairs import read_image_pairs

    opts = VerifyOptions.parse(options, "verify_colmap_database")
    t0 = time.perf_counter()
    dev = processes_device(opts.processes, opts.device)
    depth = depth_source(opts.depth_dir, opts.depth_model, opts.image_dir, dev, opts.depth_family, opts.point_depth)
    db = colmap_db.open_database(database)
    summary = VerifySummary(out=os.fspath(database))
    try:
        images = colmap_db.read_images(db)
        by_id = {im.image_id: im for im in images.values()}
        cameras = {int(c.camera_id): c for c in db.read_all_cameras()}
        matched = colmap_db.matched_pairs(db)
        if pairs is not None:
            keys = []
            for n0, n1 in read_image_pairs(pairs):
                for n in (n0, n1):
                    if n not in images:
                        raise UnknownImageError(f"pairs file {os.fspath(pairs)!r}: image {n!r} is not in the database "
                                                f"{os.fspath(database)!r} ({len(images)} images there)")
                a, b = images[n0].image_id, images[n1].image_id
                key = (min(a, b), max(a, b))
                if key not in matched:
                    raise MissingMatchesError(f"pairs file {os.fspath(pairs)!r}: the database has no matches of {n0!r} {n1!r}")
                keys.append(key)
        else:
            keys = sorted(matched)
        summary.pairs = len(keys)
        done = colmap_db.verified_pairs(database)
        todo = [k for k in keys if opts.overwrite or k not in done]
        summary.skipped = len(keys) - len(todo)
        # everything a pair needs is checked before the first write
        needed = sorted({i for k in todo for i in k})
        for i in needed:
            if not db.exists_keypoints(i) or db.num_keypoints_for_image(i) == 0:
                raise MissingKeypointsError(f"image {by_id[i].name!r} (id {i}) has no keypoints in the database "
                                            f"{os.fspath(database)!r}, but has matches to verify")
        if hasattr(depth, "path"):
            for i in needed:
                depth.path(by_id[i].name)
        K = {cid: colmap_db.intrinsics(c) for cid, c in cameras.items()}

        def load(name):
            im = images[name]
            cam = cameras[im.camera_id]
            return colmap_db.read_keypoints(db, im), (int(cam.width), int(cam.height))

        distorting = {cid for cid, c in cameras.items() if distorts(c)} if opts.undistort else set()

        def undistort(name, kpts):
            cid = images[name].camera_id
            return undistort_keypoints(cameras[cid], kpts) if cid in distorting else None

        cache = ImageCache(load, depth, undistort=undistort if distorting else None)

        def record(a, b, r):
            ia, ib = by_id[a], by_id[b]
            F, H = r.F, r.H
            if {ia.camera_id, ib.camera_id} & distorting and (F is not None or H is not None):
                F, H = raw_models((cache.raw(ia.name), cache.raw(ib.name)), (cache(ia.name)[0], cache(ib.name)[0]),
                                  r.inlier_matches, F, H, opts.threshold)
            return colmap_db.GeometryRecord(a, b, r.config, r.inlier_matches, F, r.E, H)

        bar = progress_bar(len(todo), opts.progress, "verifying")
        try:
            def read(batch):
                inputs = []
                for a, b in batch:
                    ia, ib = by_id[a], by_id[b]
                    (k0, d0), (k1, d1) = cache(ia.name), cache(ib.name)
                    m = np.asarray(db.read_matches(a, b), dtype=np.int64).reshape(-1, 2)
                    inputs.append(PairInput(k0, k1, m, d0, d1, K[ia.camera_id], K[ib.camera_id], name=f"{ia.name} {ib.name}"))
                return inputs

            batches = _batches(todo, [matched[k] for k in todo], opts.batch_size, opts.batch_matches, planning_workers(opts.device))
            workers = auto_processes(opts.processes, dev, len(batches))
            for batch, results in verified_batches(batches, read, device=dev, processes=workers, **opts.verify_kwargs()):
                records = [record(a, b, r) for (a, b), r in zip(batch, results)]
                colmap_db.write_geometries(db, records, overwrite=opts.overwrite)
                summary.add(results)
                if bar is not None:
                    bar.update(len(batch))
        finally:
            if bar is not None:
                bar.close()
    finally:
        db.close()
    summary.seconds = time.perf_counter() - t0
    return summary


def verify_hloc(features, matches, pairs, out, **options) -> VerifySummary:
    """Verify hloc matches and write a filtered matches file in hloc's layout.

    Args:
        features: hloc ``features.h5`` (``keypoints``, ``image_size`` per image).
        matches: hloc ``matches.h5`` (``matches0``, ``matching_scores0`` per pair).
        pairs: hloc pairs file (``NAME0 NAME1`` per line); each pair is looked up as hloc's ``find_pair``.
        out: the filtered matches file: the same group names and dtypes, rejected matches -1 and
            score 0 (degenerate pairs keep no match). hloc imports it with ``skip_geometric_verification=True``.
        **options: as :func:`verify_colmap_database` (:class:`~.options.VerifyOptions`; intrinsics
            are unknown here: no pair is ``CALIBRATED``).

    Returns:
        :class:`VerifySummary`.

    Raises:
        SfmInputError: an unknown or bad option; a missing or unreadable file; ``out`` is ``matches``.
        UnknownImageError, MissingKeypointsError: an image of a pair is not in ``features``.
        MissingMatchesError: a pair is not in ``matches``.
        MatchIndexOverflowError, BadMatchesError: matches that cannot index the keypoints (e.g. int16 with > 32767 keypoints).
        Nothing is written then.
    """
    from . import hloc_io

    opts = VerifyOptions.parse(options, "verify_hloc")
    t0 = time.perf_counter()
    dev = processes_device(opts.processes, opts.device)
    out = os.fspath(out)
    plan = plan_hloc(features, matches, pairs, out, overwrite=opts.overwrite, batch_size=opts.batch_size,
                     batch_matches=opts.batch_matches, workers=planning_workers(opts.device), depth_dir=opts.depth_dir)
    depth = depth_source(opts.depth_dir, opts.depth_model, opts.image_dir, dev, opts.depth_family, opts.point_depth)
    summary = VerifySummary(pairs=plan.pairs, skipped=plan.skipped, out=out)
    ffile = hloc_io.open_h5(features, "features file")
    mfile = hloc_io.open_h5(matches, "matches file")
    try:
        cache = ImageCache(lambda name: (hloc_io.read_keypoints(ffile, name), hloc_io.read_image_size(ffile, name)), depth)
        bar = progress_bar(len(plan.todo), opts.progress, "verifying")
        try:
            with hloc_io.MatchesWriter(out, keep_from=out if plan.keep else None, keep=plan.keep) as writer:
                groups = deque()  # the match groups of the batches read and not yet written, in order

                def read(batch):
                    inputs, hms = [], []
                    for key, first, second in batch:
                        (k0, d0), (k1, d1) = cache(first), cache(second)
                        hms.append(hloc_io.read_group(mfile, key, first, second))
                        inputs.append(PairInput(k0, k1, hms[-1].index_pairs(), d0, d1, name=f"{first} {second}"))
                    groups.append(hms)
                    return inputs

                workers = auto_processes(opts.processes, dev, len(plan.batches))
                for batch, results in verified_batches(plan.batches, read, device=dev, processes=workers, **opts.verify_kwargs()):
                    for hm, r in zip(groups.popleft(), results):
                        writer.add(hm.group, *hloc_io.filtered_matches(hm, r.inlier_mask))
                    summary.add(results)
                    if bar is not None:
                        bar.update(len(batch))
                writer.commit()
        finally:
            if bar is not None:
                bar.close()
    finally:
        ffile.close()
        mfile.close()
    summary.seconds = time.perf_counter() - t0
    return summary


verify_colmap_database.__signature__ = VerifyOptions.signature_of(verify_colmap_database)
verify_hloc.__signature__ = VerifyOptions.signature_of(verify_hloc)


def _groups_with_matches(hfile) -> list[str]:
    found = []

    def visit(name, obj):
        if hasattr(obj, "keys") and "matches0" in obj:
            found.append(name)

    hfile.visititems(visit)
    return found
