"""Features and the pair pipeline: SIFT extraction and matching (:mod:`.features`), image reading
(:mod:`.images`), and images -> matches -> depth -> filter (:mod:`.pipeline`).

Imports :mod:`depthguided_torch.core` and :mod:`depthguided_torch.depth`.
"""
