"""The C allocator's thresholds for a process that steps large batches (glibc only).

A batched env step allocates its outputs anew every step (at B = 4096 about 9 MB, the reference
window alone [B, 40, 6] float64 7.9 MB) and frees the last step's. glibc's malloc returns freed
memory at the top of the heap to the OS once it exceeds its trim threshold (dynamic, about twice
the largest freed mmapped chunk), and the next step then faults the pages in again: on the 2-core
EPYC that was 4.5 of 13.2 ms of ``env.step`` at B = 4096 (dynamic plant, compiled), depending on
where the heap's top happened to lie (the same code measured 8.8 and 13.4 ms in two processes).
``keep_freed_memory`` raises the trim threshold and fixes the mmap threshold at its maximum, so
freed blocks stay mapped and are reused: the process keeps its peak footprint instead of
returning it between steps. ``mallopt`` is glibc's documented interface (``mallopt(3)``); off
glibc nothing changes.
"""

from __future__ import annotations

import ctypes
import platform

__all__ = ["keep_freed_memory", "TRIM_THRESHOLD_BYTES", "MMAP_THRESHOLD_BYTES"]

_M_TRIM_THRESHOLD = -1  # glibc's <malloc.h>
_M_MMAP_THRESHOLD = -3
#: freed memory at the heap's top is returned to the OS only beyond this
TRIM_THRESHOLD_BYTES = 1 << 30
#: blocks up to this come from the heap (reused) rather than from mmap (faulted in anew): glibc's
#: maximum on 64-bit
MMAP_THRESHOLD_BYTES = 32 << 20


def keep_freed_memory() -> bool:
    """Keep freed heap memory mapped for reuse (process-wide). Returns whether it applied: True on
    glibc where both thresholds were accepted, False elsewhere (nothing changed)."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the process's own libc
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)) and bool(mallopt(_M_MMAP_THRESHOLD,
                                                                                  MMAP_THRESHOLD_BYTES))
