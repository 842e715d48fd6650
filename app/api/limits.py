"""Per-request work limits: blocking work off the event loop, with a deadline.

The memory budget (:mod:`app.api.admission`) sees what a body costs; it cannot see how long
the work will run. :func:`run_blocking` runs a blocking function in the thread pool for at
most ``ATGP_WORK_TIMEOUT_S`` (or a route's own limit) and answers 504 problem+json beyond
it, so that the request ends and the event loop and the other requests carry on.

Python cannot stop a thread: the function runs on after the deadline unless it checks
:func:`checkpoint` between steps (a long analysis should, every chunk), which raises once
its request has given up. Until the thread ends, the request's share of the memory budget
stays reserved (the memory is still in use), so runaway work throttles new admissions
instead of overcommitting the process.

    scores = await limits.run_blocking(request, score_batch, runtime, body)
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from contextvars import ContextVar
from typing import ParamSpec, TypeVar, cast

import anyio.to_thread
from fastapi import Request

from app.api.admission import Hold, hold_of
from app.api.errors import ApiProblem
from app.api.runtime import Runtime

__all__ = ["WorkCancelled", "checkpoint", "run_blocking", "run_blocking_for", "run_held"]

P = ParamSpec("P")
T = TypeVar("T")


class WorkCancelled(Exception):
    """Raised by :func:`checkpoint` in a worker thread whose request has given up on it."""


# The deadline of the work running in this thread (run_blocking's context, copied to the thread).
_expired: ContextVar[threading.Event | None] = ContextVar("atgp_work_expired", default=None)


def checkpoint() -> None:
    """In work run by :func:`run_blocking`: raise :class:`WorkCancelled` once its deadline has
    passed (the answer, a 504, is already on its way), so that the thread stops early."""
    expired = _expired.get()
    if expired is not None and expired.is_set():
        raise WorkCancelled("the request's work deadline has passed")


async def run_blocking(request: Request, func: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """``func(*args, **kwargs)`` in a worker thread for at most ``ATGP_WORK_TIMEOUT_S``; 504 beyond."""
    runtime = cast(Runtime, request.app.state.runtime)
    return await run_blocking_for(request, runtime.settings.work_timeout_s, func, *args, **kwargs)


async def run_blocking_for(
    request: Request, timeout_s: float, func: Callable[P, T], *args: P.args, **kwargs: P.kwargs
) -> T:
    """:func:`run_blocking` with a route's own limit of ``timeout_s`` seconds."""
    runtime = cast(Runtime, request.app.state.runtime)
    return await run_held(hold_of(request), runtime, timeout_s, func, *args, **kwargs)


async def run_held(
    hold: Hold | None, runtime: Runtime, timeout_s: float, func: Callable[P, T], *args: P.args, **kwargs: P.kwargs
) -> T:
    """:func:`run_blocking_for` for work that holds ``hold`` of the budget outside an HTTP
    request (gRPC's)."""
    loop = asyncio.get_running_loop()
    lock = threading.Lock()
    state = {"started": False, "abandoned": False}

    def job() -> T:
        with lock:
            if state["abandoned"]:  # given up before it started: never start it
                raise WorkCancelled("the request's work deadline has passed")
            state["started"] = True
        try:
            return func(*args, **kwargs)
        finally:
            if hold is not None:
                with contextlib.suppress(RuntimeError):  # the loop has closed: the process is exiting
                    loop.call_soon_threadsafe(hold.unpin)

    if hold is not None:
        hold.pin()  # the budget stays held until the thread ends, even after the request has
    expired = threading.Event()
    token = _expired.set(expired)  # run_sync runs the job in a copy of this context
    try:
        with anyio.move_on_after(timeout_s) as scope:
            return await anyio.to_thread.run_sync(job, abandon_on_cancel=True)
    finally:
        _expired.reset(token)
        expired.set()  # from now on, checkpoint() in the job raises
        with lock:
            if not state["started"] and not state["abandoned"]:
                state["abandoned"] = True
                if hold is not None:
                    hold.unpin()
    assert scope.cancelled_caught
    runtime.metrics.refused.labels(reason="work_timeout").inc()
    raise ApiProblem(
        504,
        "work-timeout",
        f"the request's work did not finish within its limit of {timeout_s:g} s (ATGP_WORK_TIMEOUT_S); "
        "send less work per request, or retry when the service is less busy",
    )
