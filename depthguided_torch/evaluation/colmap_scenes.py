"""COLMAP databases from pycolmap's synthetic-dataset generator, with their ground truth.

Used by ``benchmarks/bench_verify.py`` and the SfM tests: keypoints, matches (a share of them
outliers), 2D noise, no two-view geometries (the generator writes the true ones; they are
cleared so that a verifier has something to do), and what the generator's reconstruction says
about every keypoint: its 3D point and its depth. Needs pycolmap (``pip install
'depthguided_torch[sfm]'``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["exact_depth", "point3D_ids", "synthetic_database", "true_match_mask", "true_rows"]


def synthetic_database(path, *, images: int = 8, points: int = 300, inlier_ratio: float = 0.6, noise: float = 0.7,
                       prior_focal: bool = True, seed: int = 1, radial: float = 0.0):
    """Write a database of ``images`` views of one camera (focal 1280 px, 1024 x 768: SIMPLE_PINHOLE,
    or SIMPLE_RADIAL with distortion ``radial`` where it is not 0) seeing ``points`` 3D points,
    ``inlier_match_ratio = inlier_ratio``, 2D noise ``noise`` px, and no two-view geometries;
    returns the ground-truth ``pycolmap.Reconstruction``. The generator's points project into
    the middle half of the image: ``radial = 1`` moves its keypoints by 7 px (median), 11 px at most."""
    from ..sfm.colmap_db import pycolmap_module

    pycolmap = pycolmap_module()
    pycolmap.set_random_seed(seed)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig = 1, 1, images
    o.num_points3D = points
    o.inlier_match_ratio = inlier_ratio
    if radial:
        o.camera_model_id, o.camera_params = pycolmap.CameraModelId.SIMPLE_RADIAL, [1280.0, 512.0, 384.0, float(radial)]
    else:
        o.camera_model_id, o.camera_params = pycolmap.CameraModelId.SIMPLE_PINHOLE, [1280.0, 512.0, 384.0]
    o.camera_has_prior_focal_length = prior_focal
    with pycolmap.Database.open(str(path)) as db:
        rec = pycolmap.synthesize_dataset(o, db)
        if noise:
            n = pycolmap.SyntheticNoiseOptions()
            n.point2D_stddev = noise
            pycolmap.synthesize_noise(n, rec, db)
        db.clear_two_view_geometries()
    return rec


def point3D_ids(rec, image_id) -> np.ndarray:
    """``(N,)`` point3D id of every keypoint of an image (-1 without one); keypoint ``j`` of the
    database is ``points2D[j]`` of the reconstruction."""
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in rec.images[image_id].points2D], dtype=np.int64)


def true_rows(ids_a: np.ndarray, ids_b: np.ndarray, rows) -> np.ndarray:
    """Which match rows ``(i, j)`` join keypoints of the same 3D point, given both images' ids."""
    m = np.asarray(rows, dtype=np.int64).reshape(-1, 2)
    return (ids_a[m[:, 0]] >= 0) & (ids_a[m[:, 0]] == ids_b[m[:, 1]])


def true_match_mask(rec, a, b, matches) -> np.ndarray:
    """Which rows ``(i, j)`` of ``matches`` between images ``a`` and ``b`` observe the same 3D point."""
    return true_rows(point3D_ids(rec, a), point3D_ids(rec, b), matches)


def exact_depth(rec) -> dict:
    """``{name: (N,) float32}``: each keypoint's 3D point depth in its camera, NaN without a point."""
    out = {}
    for im in rec.images.values():
        pose = im.cam_from_world()
        out[im.name] = np.array([(pose * rec.points3D[p.point3D_id].xyz)[2] if p.has_point3D() else np.nan for p in im.points2D],
                                dtype=np.float32)
    return out
