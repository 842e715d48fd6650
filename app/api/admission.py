"""A memory budget for the work in flight, and a bounded queue in front of it.

Every request with a body larger than :data:`~app.api.cost.SMALL_BODY` is *admitted* before
its body is read: its cost in bytes is estimated from what it declares (Content-Length, or the
NPY header's shape and dtype, and the output it asks for; :mod:`app.api.cost`), and it runs
once the :class:`Budget` (``ATGP_MEMORY_BUDGET_MB``) can hold that cost on top of what the
admitted requests hold. Until then it waits, first come first served, in a queue of at most
``ATGP_QUEUE_LENGTH`` requests for at most ``ATGP_QUEUE_TIMEOUT_S``, then gets a 503 with
``Retry-After``. A request that would not fit in the whole budget gets a 413 at once. A
queued request holds no body: uvicorn stops reading a connection whose request body the
app is not reading, so what waits is in the kernel's socket buffers, not in this process.

**Per client** (with API keys): one key may hold at most ``ATGP_CLIENT_SHARE`` of the budget
and have at most that share of the queue waiting. Its requests beyond its share wait for its
own to finish (the others' requests pass them in the queue: a waiter held back by its own
key's share holds back nobody else), and get the queue's 503 after ``ATGP_QUEUE_TIMEOUT_S``;
one that could never fit in the share gets a 413 at once. So one client cannot take the whole
budget or the whole queue from the others. Without keys every caller is one client: no share.

The admission itself happens in :mod:`app.api.guard`, the first time a route reads the body;
routes only say what they will answer with (:func:`declare_output`), or that their body
starts with a header of its own that says what it holds (:func:`declare_body`: an OIP binary
request's JSON, read first and costed by :mod:`app.api.binary`), and a route whose work
the body does not show (an analysis asked for in a small JSON body) reserves its own cost
(:func:`reserve`). A reservation is held until the response has been sent, and past it while
a worker thread abandoned at its deadline still runs (:mod:`app.api.limits`).
"""

from __future__ import annotations

import asyncio
import ctypes
import math
from collections import deque
from collections.abc import Callable
from typing import Any

from fastapi import Request

from app.api.cost import SPEC_NUMBERS_PER_STEP, SPEC_SHAPE, BodyCoster, Output
from app.api.errors import ApiProblem
from app.api.metrics import Metrics

__all__ = ["TRIM_AFTER_BYTES", "Budget", "Hold", "client_of", "declare_body", "declare_output", "hold_of", "reserve", "retry_after"]

_MiB = 2**20
# A request that held this much hands its freed memory back to the system when it ends
# (glibc's malloc_trim): freed NumPy buffers otherwise stay in the heap, so that the
# process's RSS ratchets up to the high-water mark of whatever batches overlapped
# (docs/reliability.md, the soak with batches).
TRIM_AFTER_BYTES = 64 * _MiB


def _malloc_trim() -> Callable[[], None] | None:
    # the process's own symbols (libc among them): find_library("c") would run ldconfig at import
    trim = getattr(ctypes.CDLL(None), "malloc_trim", None)  # glibc only: musl and macOS have none
    if trim is None:
        return None
    trim.argtypes = [ctypes.c_size_t]
    return lambda: trim(0)


_TRIM = _malloc_trim()


def retry_after(seconds: float) -> dict[str, str]:
    return {"Retry-After": str(max(1, math.ceil(seconds)))}


class Budget:
    """Bytes of estimated cost that admitted requests may hold at once; the rest wait in FIFO
    order. With a ``client_share``, each client (an API key's name; None: not counted) may
    hold at most that share of it and of the queue. Single event loop: every method runs on
    the loop that serves the requests."""

    def __init__(
        self,
        capacity: int,
        queue_length: int,
        queue_timeout_s: float,
        metrics: Metrics,
        client_share: float | None = None,
    ) -> None:
        self.capacity = capacity
        self.queue_length = queue_length
        self.queue_timeout_s = queue_timeout_s
        self.in_use = 0
        self.client_share = client_share
        self.client_capacity = capacity if client_share is None else int(client_share * capacity)
        self.client_queue = queue_length if client_share is None else max(1, int(client_share * queue_length))
        self.held: dict[str, int] = {}  # bytes held per client
        self._queued: dict[str, int] = {}  # requests waiting per client
        self._metrics = metrics
        self._waiters: deque[tuple[int, asyncio.Future[None], str | None]] = deque()
        self._closed: Callable[[], ApiProblem] | None = None
        self._trimming = False
        metrics.budget_bytes.set(capacity)
        self._update()

    @property
    def queued(self) -> int:
        return len(self._waiters)

    def refuse(self, reason: str) -> None:
        self._metrics.refused.labels(reason=reason).inc()

    def check(self, cost: int, what: str, client: str | None = None) -> None:
        """413 when ``cost`` would not fit even in an empty budget, or in ``client``'s share."""
        if client is not None and self.client_share is not None and self.capacity >= cost > self.client_capacity:
            self.refuse("over_share")
            raise ApiProblem(
                413,
                "over-share",
                f"this request needs an estimated {cost / _MiB:,.0f} MiB ({what}), more than one API key's share "
                f"of the memory budget, {self.client_capacity / _MiB:,.0f} MiB (ATGP_CLIENT_SHARE × "
                "ATGP_MEMORY_BUDGET_MB): send fewer trajectories per request, or ask for NPZ or summary_only",
                errors=[{"loc": ["body"], "msg": f"estimated {cost} bytes, share {self.client_capacity} bytes"}],
            )
        if cost > self.capacity:
            self.refuse("over_budget")
            raise ApiProblem(
                413,
                "over-budget",
                f"this request needs an estimated {cost / _MiB:,.0f} MiB ({what}), more than the whole memory "
                f"budget of {self.capacity / _MiB:,.0f} MiB (ATGP_MEMORY_BUDGET_MB): send fewer trajectories "
                "per request, or ask for NPZ or summary_only",
                errors=[{"loc": ["body"], "msg": f"estimated {cost} bytes, budget {self.capacity} bytes"}],
            )

    def _within_share(self, cost: int, client: str | None) -> bool:
        return client is None or self.held.get(client, 0) + cost <= self.client_capacity

    def try_take(self, cost: int, client: str | None = None) -> bool:
        """Take ``cost`` now if it fits (and in ``client``'s share), and nobody waits before it
        for the budget (a waiter held back by its own client's share does not count)."""
        if self.in_use + cost > self.capacity or not self._within_share(cost, client):
            return False
        if any(self._within_share(c, who) for c, _, who in self._waiters):
            return False
        self._take(cost, client)
        self._update()
        return True

    def _take(self, cost: int, client: str | None) -> None:
        self.in_use += cost
        if client is not None:
            self.held[client] = self.held.get(client, 0) + cost

    async def wait(self, cost: int, client: str | None = None) -> None:
        """Take ``cost`` once it fits, in turn; 503 with Retry-After when the queue (or
        ``client``'s share of it) is full, after ``queue_timeout_s``, or when the server starts
        shutting down meanwhile. If the caller is cancelled (its client went away), its place
        is given up."""
        if self._closed is not None:
            raise self._closed()
        if len(self._waiters) >= self.queue_length:
            self.refuse("queue_full")
            raise self._busy(f"{len(self._waiters)} requests are already waiting (ATGP_QUEUE_LENGTH)")
        if client is not None and self._queued.get(client, 0) >= self.client_queue:
            self.refuse("queue_full")
            raise self._busy(
                f"{self._queued[client]} requests of the API key {client!r} are already waiting, its share of "
                "the queue (ATGP_CLIENT_SHARE × ATGP_QUEUE_LENGTH)"
            )
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        entry = (cost, future, client)
        self._waiters.append(entry)
        if client is not None:
            self._queued[client] = self._queued.get(client, 0) + 1
        self._update()
        try:
            async with asyncio.timeout(self.queue_timeout_s):
                await future
        except BaseException as exc:
            if future.done() and not future.cancelled() and future.exception() is None:
                self.release(cost, client)  # granted just as the wait ended: give it back
            elif entry in self._waiters:
                self._dequeue(entry)
                self._grant()  # the head may have been the one blocking the others
                self._update()
            if isinstance(exc, TimeoutError):
                self.refuse("queue_timeout")
                raise self._busy(f"waited {self.queue_timeout_s:g} s (ATGP_QUEUE_TIMEOUT_S)") from None
            raise

    def _dequeue(self, entry: tuple[int, asyncio.Future[None], str | None]) -> None:
        self._waiters.remove(entry)
        client = entry[2]
        if client is not None:
            self._queued[client] -= 1
            if not self._queued[client]:
                del self._queued[client]

    def release(self, cost: int, client: str | None = None) -> None:
        self.in_use -= cost
        if client is not None:
            self.held[client] -= cost
            if not self.held[client]:
                del self.held[client]
        self._grant()
        self._update()
        if cost >= TRIM_AFTER_BYTES and _TRIM is not None and not self._trimming:
            self._trimming = True  # one trim at a time, in a thread: it walks the whole heap
            asyncio.get_running_loop().run_in_executor(None, _TRIM).add_done_callback(self._trimmed)

    def _trimmed(self, _: object) -> None:
        self._trimming = False

    def close(self, problem: Callable[[], ApiProblem]) -> None:
        """Refuse every waiting request, and any that would wait from now on, with ``problem()``."""
        self._closed = problem
        while self._waiters:
            entry = self._waiters[0]
            self._dequeue(entry)
            if not entry[1].done():
                entry[1].set_exception(problem())
        self._update()

    def _grant(self) -> None:
        """Admit the waiters in order while they fit: one held back by its own client's share
        is passed over, the first that the budget cannot hold stops the others behind it (a
        large request is not starved by smaller ones)."""
        for entry in list(self._waiters):
            cost, future, client = entry
            if not self._within_share(cost, client):
                continue
            if self.in_use + cost > self.capacity:
                break
            self._dequeue(entry)
            if not future.done():
                self._take(cost, client)
                future.set_result(None)

    def _busy(self, why: str) -> ApiProblem:
        return ApiProblem(
            503,
            "busy",
            f"the memory budget ({self.capacity / _MiB:,.0f} MiB, ATGP_MEMORY_BUDGET_MB) is held by other "
            f"requests and {why}; retry later",
            headers=retry_after(self.queue_timeout_s),
        )

    def _update(self) -> None:
        self._metrics.budget_in_use.set(self.in_use)
        self._metrics.queue_length.set(len(self._waiters))


class Hold:
    """What one request holds of the budget. Released when the request ends, or, while a
    worker thread still runs for it (``pin``), when the last such thread ends. ``client`` is
    the API key's name whose share it counts against (None: none)."""

    __slots__ = (
        "budget", "client", "cost", "coster", "ended", "header_bytes", "output", "per_step_numbers", "pins", "reserved",
        "shape",
    )  # fmt: skip

    def __init__(self, budget: Budget) -> None:
        self.budget = budget
        self.client: str | None = None
        self.cost = 0
        self.pins = 0
        self.ended = False
        self.reserved = False  # a route reserved its cost: the body needs no estimate
        self.output: Output = "json"
        self.shape: tuple[int, int] = SPEC_SHAPE  # the (T, C) of the route's model
        self.per_step_numbers = SPEC_NUMBERS_PER_STEP  # its outputs' numbers per step
        # A body that starts with a header of its own (declare_body): its length, and its coster.
        self.header_bytes: int | None = None
        self.coster: BodyCoster | None = None

    def add(self, cost: int) -> None:
        self.cost += cost

    def shrink(self, cost: int) -> None:
        """Give back what is held beyond ``cost`` (a reservation made before the size was known)."""
        if cost < self.cost:
            extra, self.cost = self.cost - cost, cost
            self.budget.release(extra, self.client)

    def pin(self) -> None:
        self.pins += 1

    def unpin(self) -> None:
        self.pins -= 1
        self._release_if_done()

    def end(self) -> None:
        self.ended = True
        self._release_if_done()

    def _release_if_done(self) -> None:
        if self.ended and self.pins == 0 and self.cost:
            cost, self.cost = self.cost, 0
            self.budget.release(cost, self.client)


def hold_of(request: Request) -> Hold | None:
    """The request's hold (None outside :class:`app.api.guard.GuardMiddleware`, e.g. a bare app)."""
    hold = request.scope.get("atgp.hold")
    return hold if isinstance(hold, Hold) else None


def declare_output(
    request: Request, output: Output, shape: tuple[int, int] | None = None, per_step_numbers: int | None = None
) -> None:
    """Tell the admission what the route will answer with, before it reads the body; the
    default is JSON, the dearest. (``/v1/predict/batch``: NPZ, or summary_only.) ``shape``
    is the (T, C) of the model the route serves (default: SPEC's), ``per_step_numbers`` its
    outputs' numbers per step (:func:`app.scoring.numbers_per_step`; default SPEC's)."""
    hold = hold_of(request)
    if hold is not None:
        hold.output = output
        if shape is not None:
            hold.shape = shape
        if per_step_numbers is not None:
            hold.per_step_numbers = per_step_numbers


def declare_body(request: Request, header_bytes: int, coster: BodyCoster) -> None:
    """Tell the admission that the body starts with a header of ``header_bytes`` saying what
    the rest holds (an OIP binary request's JSON), and how to cost it: the header is read
    first (at most SMALL_BODY bytes of it), as an NPY header is, and ``coster(prefix,
    declared length)`` is the estimate."""
    hold = hold_of(request)
    if hold is not None:
        hold.header_bytes = header_bytes
        hold.coster = coster


async def reserve(request: Request, cost: int, what: str) -> None:
    """Hold ``cost`` more bytes of the budget for this request, waiting in the queue if need
    be (413 if it could never fit, 503 after the queue timeout), until the request ends.

    For work the body does not show (e.g. an analysis of a million samples asked for in a
    small JSON body). Call it before the work starts; ``what`` names the cost in the 413.
    The body's own estimate is then skipped: include the body in ``cost``.
    """
    hold = hold_of(request)
    if hold is None:
        return
    budget = hold.budget
    hold.client = client_of(request.scope, budget)
    budget.check(hold.cost + cost, what, hold.client)
    hold.reserved = True
    if not budget.try_take(cost, hold.client):
        await budget.wait(cost, hold.client)
    hold.add(cost)


def client_of(scope: Any, budget: Budget) -> str | None:
    """The client whose share a request counts against: its API key's name, when the budget
    has shares (None otherwise, or before the request was authenticated)."""
    if budget.client_share is None:
        return None
    principal = scope.get("atgp.principal")  # app.api.deps.authorize's
    name = getattr(principal, "name", None)
    return name if isinstance(name, str) else None
