"""Keep freed memory in the process for reuse (glibc's ``mallopt``).

A training step allocates and frees the same large temporaries again and again: a sweep of 42
dynamics models has 4 MB gradients and autograd buffers. glibc's allocator hands blocks above
its mmap threshold (128 KB, adjusted upwards at run time) straight back to the operating system
when they are freed, and trims the top of its heap once more than a few MB lie free there; the
next step then page-faults the same memory back in, zero-filled. Measured by
``benchmarks/model_sweep.py`` (42 models, 2 threads, t-Adam's temporaries already kept): 289
page faults per training step with glibc's defaults (``--system-allocator``), 11.5 with the
thresholds raised, and the batched epochs 12 % faster (1.45 s against 1.62 s for two; in an
earlier version with more parameters, 388 and 11.6 faults, 1.63 s against 2.02 s).

:func:`retain_freed_memory` raises both thresholds, as the allocators that PyTorch's CPU
performance guides recommend (jemalloc, tcmalloc) do by default. The ``bumarl`` command calls it
before it runs an experiment, and so do the benchmarks; a script that drives the library itself
may call it first. The cost is that the process keeps its high-water mark of memory until it
exits (the peak, which the runs report, does not change).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
import sys
import warnings

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

LARGEST_REUSED = 64 * 2**20
"""Blocks up to this size (bytes) come from the heap and are reused; larger ones are mapped."""
KEPT_FREE = 2**30
"""Free memory (bytes) at the top of the heap that is kept rather than returned."""


def retain_freed_memory(largest_reused: int = LARGEST_REUSED, kept_free: int = KEPT_FREE) -> bool:
    """Set glibc's mmap and trim thresholds; return whether both were set.

    A no-op returning False where the C library is not glibc (macOS, musl, Windows). If glibc
    refuses one of the two, the other is still set and a RuntimeWarning names the refused one.
    """
    for name, value in (("largest_reused", largest_reused), ("kept_free", kept_free)):
        if not 0 < value < 2**31:
            raise ValueError(f"{name} must lie in (0, 2**31) bytes, got {value}")
    if sys.platform != "linux" or platform.libc_ver()[0] != "glibc":
        return False
    path = ctypes.util.find_library("c")
    if path is None:
        return False
    libc = ctypes.CDLL(path)
    # mallopt returns 1 on success; setting either threshold turns off glibc's own adjustment.
    refused = [
        name
        for name, option, value in (
            ("largest_reused (M_MMAP_THRESHOLD)", _M_MMAP_THRESHOLD, largest_reused),
            ("kept_free (M_TRIM_THRESHOLD)", _M_TRIM_THRESHOLD, kept_free),
        )
        if libc.mallopt(option, value) != 1
    ]
    if refused:
        warnings.warn(f"glibc refused {' and '.join(refused)}", RuntimeWarning, stacklevel=2)
    return not refused
