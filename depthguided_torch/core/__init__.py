"""The filter core: the batched robust engine and the filters built on it.

- :mod:`.check`: input checks and the typed :class:`~.check.InvalidInputError`;
- :mod:`.geometry`: normalisation, DLT, transfer errors;
- :mod:`.robust`: the batched masked robust homography engine (RANSAC, LMedS, MAGSAC++), with
  :mod:`.homography_search` (its hypothesis search) and :mod:`.homography_refinement` (its
  DLT refinement);
- :mod:`.sampling`: counter-based minimal samples and the iteration bound of every robust search;
- :mod:`.magsac`: MAGSAC++'s loss and weights;
- :mod:`.epipolar`: the batched robust fundamental matrix and Sampson distances;
- :mod:`.parallax`: plane and parallax: fundamental matrices completed from a plane, and how well
  a model's parallax follows depth;
- :mod:`.lifting`: depth sampling and normalisation, pseudo-3D points;
- :mod:`.clustering`: per-image DBSCAN (the one CPU hop) and packing clusters into problems;
- :mod:`.neighbours`: the exact kNN search over matches (k-d tree on the CPU, grid elsewhere);
- :mod:`.consistency`: neighbour consensus and local motion checks;
- :mod:`.filter`: :func:`~.filter.depth_guided_filter`, its options and the paper's recipe;
- :mod:`.epipolar_local`: the ``"epipolar_local"`` strategy;
- :mod:`.filter_result`: :class:`~.filter_result.FilterResult`.

This layer imports nothing else of the package.
"""
