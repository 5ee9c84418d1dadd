"""Depth: monocular depth models (:mod:`.sources`: ONNX families, torch modules) and depth files (:mod:`.files`).

Imports only :mod:`depthguided_torch.core`.
"""
