"""BLAS and LAPACK on one thread, from any Python thread.

Every matrix of the surrogate is small (p ≤ ~25 features, n ≤ ~130 training points,
k-row chunks), where a multi-threaded OpenBLAS only adds synchronisation, and on a loaded
machine its spinning threads cost 10-100× (a 126 × 126 solve took 57 ms instead of
0.2 ms). Running single-threaded also makes a fit independent of the core count:
OpenBLAS's threaded LAPACK rounds differently with each thread count, and the
ill-conditioned kernel matrices (noise ~1e-12 of the signal) turn that into ~1e-9 mm in
the predictions.
"""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from threadpoolctl import ThreadpoolController

__all__ = ["single_threaded_blas"]

_blas_lock = threading.Lock()
_blas_state: dict[str, Any] = {"setters": None, "saved": None, "limiter": None, "depth": 0}


def _openblas_thread_setters() -> list[tuple[Any, Any]] | None:
    """(get, set) of every loaded pthreads OpenBLAS, or None to fall back on threadpoolctl.

    OpenBLAS's thread count is process-wide. threadpoolctl lets only the first Python
    thread that set it change it again (others are ignored), so a limit taken in a worker
    thread would silently do nothing; calling OpenBLAS's own setter, serialised by the
    lock and depth count of :func:`single_threaded_blas`, works from any thread.
    """
    setters = []
    for lib in ThreadpoolController().lib_controllers:
        if lib.user_api != "blas":
            continue
        if lib.internal_api != "openblas" or getattr(lib, "threading_layer", "") != "pthreads":
            return None
        dll = ctypes.CDLL(lib.filepath)
        for prefix, suffix in (("", ""), ("scipy_", "64_"), ("scipy_", "")):
            get = getattr(dll, f"{prefix}openblas_get_num_threads{suffix}", None)
            put = getattr(dll, f"{prefix}openblas_set_num_threads{suffix}", None)
            if get is not None and put is not None:
                get.restype, put.restype = ctypes.c_int, None
                put.argtypes = [ctypes.c_int]
                setters.append((get, put))
                break
        else:
            return None
    return setters


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run BLAS and LAPACK on one thread inside the block.

    Process-wide (OpenBLAS has one thread setting), re-entrant and thread-safe: the first
    block to enter, from any thread, sets the limit; the last to leave restores the
    previous setting.
    """
    with _blas_lock:
        if _blas_state["depth"] == 0:
            if _blas_state["setters"] is None:
                _blas_state["setters"] = _openblas_thread_setters() or []
            if _blas_state["setters"]:
                _blas_state["saved"] = [get() for get, _ in _blas_state["setters"]]
                for _, put in _blas_state["setters"]:
                    put(1)
            else:
                _blas_state["limiter"] = ThreadpoolController().limit(limits=1, user_api="blas")
        _blas_state["depth"] += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_state["depth"] -= 1
            if _blas_state["depth"] == 0:
                if _blas_state["limiter"] is not None:
                    _blas_state["limiter"].restore_original_limits()
                    _blas_state["limiter"] = None
                else:
                    for (_, put), n in zip(_blas_state["setters"], _blas_state["saved"], strict=True):
                        put(n)
