"""What the heap does with a chunk-sized block, for the tests of ``app.runs.heap`` and its workers."""

from __future__ import annotations

import ctypes
import platform

import numpy as np

GLIBC = platform.libc_ver()[0] == "glibc"  # the only libc whose thresholds app.runs.heap sets
BLOCK = 16 << 20  # bytes: a chunk's temporary is of this order (chunks of 65,536 trajectories)


class _MallInfo2(ctypes.Structure):  # glibc ≥ 2.33, malloc.h
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")
    ]


def freed_block() -> tuple[bool, bool]:
    """Allocate, write and free a 16 MB block in this thread: (whether it was a mapping of
    its own, whether the heaps still hold its memory free for the next block). Fresh pages
    every chunk is (True, False); memory kept for the next chunk is (False, True)."""
    mallinfo2 = ctypes.CDLL(None).mallinfo2
    mallinfo2.restype = _MallInfo2
    block = np.ones(BLOCK // 8)
    mapped = mallinfo2().hblkhd >= BLOCK
    del block
    return mapped, mallinfo2().fordblks >= BLOCK
