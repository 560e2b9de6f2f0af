import gc
import platform
import subprocess
import sys
import weakref

import pytest

from glc_torchrl.allocator import FrozenHeap, keep_freed_memory

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# a "step" that allocates 80 blocks of 1 MB, writes them and frees them; prints the page faults of
# the second step (the first maps the blocks)
_STEPS = """
import resource, sys, torch
if sys.argv[1] == "keep":
    from glc_torchrl.allocator import keep_freed_memory
    assert keep_freed_memory()
faults = []
for _ in range(2):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    blocks = [torch.empty((1 << 20) // 8, dtype=torch.float64).fill_(1.0) for _ in range(80)]
    del blocks
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(faults[1])
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _STEPS, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


def test_keep_freed_memory_says_whether_it_applied():
    assert keep_freed_memory() is GLIBC


@pytest.mark.skipif(not GLIBC, reason="the thresholds are glibc's")
def test_freed_blocks_stay_mapped_for_the_next_step():
    """glibc alone returns the freed 80 MB to the OS until its dynamic thresholds have grown, so
    the second step faults its 20,480 pages (4 kB) in again; with keep_freed_memory the blocks are
    reused. Fresh processes: the thresholds are process-wide."""
    returned, kept = _faults("default"), _faults("keep")
    assert returned > 10_000, f"default glibc: {returned} page faults in the second step (the check needs them)"
    assert kept < returned / 4, f"kept: {kept} page faults in the second step, default {returned}"


class _Node:
    def __init__(self):
        self.other = None


def _cycle() -> "weakref.ref":
    a, b = _Node(), _Node()
    a.other, b.other = b, a  # a reference cycle: only the cyclic GC frees it
    return weakref.ref(a)


def test_a_frozen_heap_leaves_what_was_alive_out_of_the_gc_and_gives_it_back():
    gc.collect()
    assert gc.get_freeze_count() == 0
    with FrozenHeap() as heap:
        assert gc.get_freeze_count() == 0  # nothing frozen before freeze()
        before = _cycle()  # unreachable garbage alive at freeze(): frozen with the rest
        heap.freeze()
        frozen = gc.get_freeze_count()
        assert frozen > 0 and heap.frozen
        heap.freeze()  # once: a second call changes nothing
        assert gc.get_freeze_count() == frozen
        after = _cycle()  # garbage made later is collected as usual
        gc.collect()
        assert after() is None
        assert before() is not None
        with FrozenHeap() as inner:  # inside a frozen heap: it neither freezes nor unfreezes
            inner.freeze()
            assert not inner.frozen
        assert gc.get_freeze_count() == frozen
    assert gc.get_freeze_count() == 0 and not heap.frozen
    gc.collect()
    assert before() is None  # back in the GC's view: collected
