"""Fixtures shared by the test modules."""

import pytest

from depthguided_torch.core import kdtree


@pytest.fixture(params=kdtree.BACKENDS)
def tree_backend(request, monkeypatch):
    """Each k-d tree backend of the CPU neighbour search in turn (pykdtree skipped where it is
    not installed)."""
    if request.param == "pykdtree":
        pytest.importorskip("pykdtree")
    monkeypatch.setattr(kdtree, "FORCED_BACKEND", request.param)
    return request.param
