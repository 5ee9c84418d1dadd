"""Depth: monocular depth models and depth files.

- :mod:`.sources`: the estimators (:class:`~.sources.OnnxDepth`, :class:`~.sources.TorchDepth`,
  :func:`~.sources.build_depth_estimator`);
- :mod:`.families`: the families' input and output conventions (:class:`~.families.FamilySpec`);
- :mod:`.processing`: pre- and post-processing as tensor functions;
- :mod:`.onnx_models`: onnxruntime sessions, family detection from the graph, providers;
- :mod:`.errors`: :class:`~.errors.DepthModelError` and :class:`~.errors.DepthModelNotFoundError`;
- :mod:`.files`: depth maps on disk.

Imports only :mod:`depthguided_torch.core`.
"""
