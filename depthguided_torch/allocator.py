"""Process memory settings for large batched calls on the CPU.

A batched call (many pairs in one :func:`~depthguided_torch.depth_guided_filter` call) makes
temporaries of tens of megabytes. glibc's ``malloc`` serves those from fresh ``mmap`` pages and
returns them to the system when they are freed, so every call touches new pages and pays a page
fault for each (costly in a virtual machine). Measured on this project's 2-core VM (64 pairs of
100-2,000 matches in one call, ``benchmarks/bench_strategies.py --keep-freed-memory``): the call
took 1.2-1.4 s with freed memory kept for reuse against 1.3-1.9 s without, and the batch's 2D
neighbour query 131 ms against 140-530 ms; one call per pair barely changed.

:func:`keep_freed_memory` tells glibc to keep freed memory for reuse. It changes the whole
process (the resident size stays near its peak), so the library never calls it by itself: the
``depthguided`` command line does, and a program that filters large batches may. Elsewhere (no
glibc: macOS, Windows, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

from .core.check import InvalidInputError

__all__ = ["keep_freed_memory"]

#: glibc's ``mallopt`` parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: glibc's largest mmap threshold on 64-bit systems (``DEFAULT_MMAP_THRESHOLD_MAX``): blocks up to
#: this size then come from the heap, where freed memory is reused
_MAX_MMAP_THRESHOLD = 32 * 2**20
#: the largest value ``mallopt`` takes (an ``int``)
_INT_MAX = 2**31 - 1


def _libc():
    """glibc's ``libc`` with ``mallopt``, or None."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "gnu_get_libc_version") else None
    except OSError:
        return None


def keep_freed_memory(mmap_threshold: int = _MAX_MMAP_THRESHOLD) -> bool:
    """Keep freed memory for reuse in this process (glibc's ``malloc``): blocks of up to
    ``mmap_threshold`` bytes (at most 32 MiB, glibc's limit) come from the heap instead of fresh
    ``mmap`` pages, and the heap is not trimmed back to the system.

    Returns True where the settings were applied, False where the C library is not glibc.
    Process-wide and not undone; the resident size then stays near its peak.
    """
    if isinstance(mmap_threshold, bool) or not isinstance(mmap_threshold, int) or not 0 < mmap_threshold <= _MAX_MMAP_THRESHOLD:
        raise InvalidInputError(f"mmap_threshold must be an int in (0, {_MAX_MMAP_THRESHOLD}] bytes, got {mmap_threshold!r}")
    libc = _libc()
    if libc is None:
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, _INT_MAX))
