"""A run process's memory settings: the C allocator's thresholds for large batches (glibc only),
and Python's cyclic GC kept off the objects a run sets up.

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

``FrozenHeap``: after importing torch, torchrl and hydra and building and compiling a run there
are about 485k objects the cyclic GC tracks, and each of its full collections scans them all: on
the 2-core EPYC 0.2-0.5 s each, 0-5 of them in a Stanley lap of Kyalami (3.5 s at B = 1).
``gc.freeze`` (the documented interface) moves the objects alive at that point out of the GC's
scans; ``gc.unfreeze`` on exit gives them back, so a process that runs many laps (tests, sweeps)
collects them as before.
"""

from __future__ import annotations

import ctypes
import gc
import platform

__all__ = ["FrozenHeap", "keep_freed_memory", "TRIM_THRESHOLD_BYTES", "MMAP_THRESHOLD_BYTES"]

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


class FrozenHeap:
    """A context in which ``freeze()`` (once; later calls cost an attribute check) leaves the objects
    alive then out of the cyclic GC's scans until the context exits. Inside a context where
    something else froze the heap already, it changes nothing (that owner unfreezes)."""

    def __init__(self) -> None:
        self.frozen = False
        self._done = False

    def freeze(self) -> None:
        if self._done:
            return
        self._done = True
        if gc.get_freeze_count() == 0:
            gc.freeze()
            self.frozen = True

    def __enter__(self) -> "FrozenHeap":
        return self

    def __exit__(self, *exc) -> bool:
        if self.frozen:
            gc.unfreeze()
            self.frozen = False
        return False
