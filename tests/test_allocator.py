"""depthguided_torch.allocator: glibc's malloc keeps freed memory for reuse (large batched calls)."""

import ctypes.util

import pytest

import depthguided_torch as dg
from depthguided_torch import allocator


def test_applies_on_glibc_and_again():
    if allocator._libc() is None:
        pytest.skip("not glibc")
    assert dg.keep_freed_memory() is True
    assert dg.keep_freed_memory(8 * 2**20) is True  # idempotent, any threshold in range


def test_does_nothing_without_glibc(monkeypatch):
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    assert dg.keep_freed_memory() is False


@pytest.mark.parametrize("bad", [0, -1, 2**25 + 1, 1.5, True, "32M"])
def test_bad_threshold_names_the_argument(bad):
    with pytest.raises(dg.InvalidInputError, match="mmap_threshold"):
        dg.keep_freed_memory(bad)


def test_the_command_line_keeps_freed_memory(monkeypatch):
    from depthguided_torch.cli import dispatch

    calls = []
    monkeypatch.setattr(dispatch, "keep_freed_memory", lambda: calls.append(True) or True)
    with pytest.raises(SystemExit):
        dispatch.main(["--help"])
    assert calls == [True]
