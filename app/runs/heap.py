"""glibc's heap thresholds fixed for a run, so that a chunk's temporaries reuse the memory the last chunk freed.

glibc returns free memory at the top of a heap to the system whenever more than its trim
threshold is free there, and adapts that threshold (and the mmap threshold) to the last
large block freed; Dask's nannies also set ``MALLOC_TRIM_THRESHOLD_=65536`` in the workers
they spawn. Either way a chunk's temporaries of some MB came back as fresh zeroed pages
every chunk: 2 million trajectories in one process took 72,000 minor faults and 0.9 s of
system time in 8.4 s, against 31,000 and 0.2 s in 7.5 s with these thresholds (blocks
over 32 MB still get their own mapping, and at most 128 MB stays free in a heap).
docs/cluster.md ("What the workers need") has what Dask's setting cost a worker's chunks.
"""

from __future__ import annotations

import ctypes

__all__ = ["keep_freed_memory"]

# glibc's mallopt parameters (malloc.h), and the values a run keeps
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_TRIM_BYTES, _MMAP_BYTES = 128 << 20, 32 << 20


def keep_freed_memory() -> bool:
    """Fix this process's heap thresholds (every thread's heap; glibc only: False
    elsewhere, where nothing changes). Called by every ``atgp`` command but ``serve`` (whose
    memory is budgeted as measured with glibc's defaults) and by every cluster worker when
    it loads a bundle."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (or no dynamic libc): its own defaults
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_BYTES) and mallopt(_M_TRIM_THRESHOLD, _TRIM_BYTES))
