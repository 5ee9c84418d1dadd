"""Geometric verification for SfM pipelines: COLMAP databases and hloc match files.

The modules, one job each:

- :mod:`.errors`: the input errors of this layer (all :class:`~depthguided_torch.core.check.InvalidInputError`).
- :mod:`.pairs`: pairs files of image names (hloc's ``pairs.txt``), exhaustive pairs.
- :mod:`.verify`: the batched verification of a list of pairs (pure: no file I/O) -> inlier
  matches, F / E / H and COLMAP's two-view configuration per pair.
- :mod:`.colmap_db`: reading and writing a COLMAP database through pycolmap (the +0.5 pixel
  convention, transactions).
- :mod:`.hloc_io`: hloc's ``features.h5`` / ``matches.h5`` layout (h5py).
- :mod:`.distortion`: keypoints of cameras with lens distortion in their undistorted image, and
  F / H back in the raw pixels.
- :mod:`.image_depth`: depth per image: a folder of depth maps matched by image name, or a model.
- :mod:`.options`: the keyword options of the verification drivers (and of their Ray form),
  defined and checked once (:class:`~.options.VerifyOptions`).
- :mod:`.drivers`: :func:`verify_colmap_database` and :func:`verify_hloc` (read, verify in
  batches, write, resume, summary); :func:`plan_hloc`, the checks, resume and batches of a run in
  hloc mode, shared with the Ray form.
- :mod:`.reconstruct`: ``depthguided sfm``: images -> features -> matches -> verification ->
  database -> ``pycolmap.incremental_mapping``.

Importing this package loads neither pycolmap nor h5py: they are imported inside the functions
that use them (``pip install depthguided_torch[sfm]``).
"""
