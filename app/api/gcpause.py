"""Pausing the cyclic garbage collector while a request's Python lists of numbers are built."""

from __future__ import annotations

import gc
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["gc_paused"]

class _GcPauses:
    lock = threading.Lock()
    depth = 0
    reenable = False


@contextmanager
def gc_paused(pause: bool = True) -> Iterator[None]:
    """Pause the cyclic garbage collector inside the block (when ``pause``).

    Turning 10,000 trajectories into Python lists or back creates ~10^5 lists, and every 700
    container allocations start a collection: ``tolist()`` of a (10000, 10, 3) array took
    129 ms with the collector and 13 ms without. The lists hold only numbers (no cycles), so
    nothing is lost by collecting later. Process-wide, re-entrant and thread-safe: the first
    block in disables the collector if it was enabled, the last one out enables it again.
    """
    if not pause:
        yield
        return
    with _GcPauses.lock:
        if _GcPauses.depth == 0:
            _GcPauses.reenable = gc.isenabled()
            gc.disable()
        _GcPauses.depth += 1
    try:
        yield
    finally:
        with _GcPauses.lock:
            _GcPauses.depth -= 1
            if _GcPauses.depth == 0 and _GcPauses.reenable:
                gc.enable()
