"""A memory budget for the work in flight, and a bounded queue in front of it.

Every request with a body larger than :data:`SMALL_BODY` is *admitted* before its body is
read: its cost in bytes is estimated from what it declares (Content-Length, or the NPY
header's shape and dtype, and the output it asks for), and it runs once the
:class:`Budget` (``ATGP_MEMORY_BUDGET_MB``) can hold that cost on top of what the admitted
requests hold. Until then it waits, first come first served, in a queue of at most
``ATGP_QUEUE_LENGTH`` requests for at most ``ATGP_QUEUE_TIMEOUT_S``, then gets a 503 with
``Retry-After``. A request that would not fit in the whole budget gets a 413 at once. A
queued request holds no body: uvicorn stops reading a connection whose request body the
app is not reading, so what waits is in the kernel's socket buffers, not in this process.

The admission itself happens in :mod:`app.api.guard`, the first time a route reads the body;
routes only say what they will answer with (:func:`declare_output`), or that their body
starts with a header of its own that says what it holds (:func:`declare_body`: an OIP binary
request's JSON, read first and costed by :mod:`app.api.binary`), and a route whose work
the body does not show (an analysis asked for in a small JSON body) reserves its own cost
(:func:`reserve`). A reservation is held until the response has been sent, and past it while
a worker thread abandoned at its deadline still runs (:mod:`app.api.limits`).

**The cost model** (:func:`estimate`) is linear in the body's bytes and its trajectories (or,
for JSON, its numbers), calibrated on the real server with ``bench/load.py calibrate``: one
request at a time against a fresh server process, its cost the peak resident memory
(``VmHWM``, reset through ``/proc/PID/clear_refs`` before the request) minus the resident
memory before it, for NPY (float64, float32) and JSON bodies (full precision, 3 decimals,
"1.0"), JSON / NPZ / summary answers, 1,000 to 100,000 trajectories. Its terms: the body is
held twice while it is read (the chunks and the joined bytes); a float32, big-endian or
Fortran-order NPY body is converted to float64 (1,200 bytes a trajectory); a JSON body is
parsed into Python floats in lists (~56 bytes a number with its float64 copy, which is 4 to
10 times the body's size depending on how the numbers are written); then the scores
(~800 bytes a trajectory) with the out-of-domain fallback (~1,450 bytes a trajectory when
every one is out of domain), then the answer (NPZ ~700 bytes, JSON
~9 kB a trajectory: Python lists, then the text). The estimate came to 1.04 to 1.5 times the
measured peak for every batch of 10,000 trajectories or more, the most for in-domain batches
answered as NPZ or summary (which do not need the fallback); the table is in
docs/reliability.md.

A JSON body's numbers are not known before it has arrived: while it does, it holds an upper
bound (as many numbers as its bytes allow at 4 bytes a number, at most the whole budget);
once it is in, :mod:`app.api.guard` counts its commas (at memory speed) and the hold is set
to what that many numbers cost, which is judged against the budget like any estimate.

The cost model, the budget and the per-request hold are one accounting of the same bytes:
what a request is estimated at is what it holds and what the budget counts.
"""

from __future__ import annotations

import asyncio
import ctypes
import io
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from fastapi import Request

from app.api.body import NPY
from app.api.errors import ApiProblem
from app.api.metrics import Metrics
from app.domain.study import SPEC_STUDY
from app.files.npzfile import read_npy_header
from app.scoring import numbers_per_step

__all__ = [
    "SMALL_BODY",
    "BodyCost",
    "Budget",
    "Hold",
    "Output",
    "answer_bytes",
    "body_cost",
    "declare_body",
    "declare_output",
    "estimate",
    "hold_of",
    "npy_header",
    "reserve",
    "retry_after",
]

Output = Literal["json", "npz", "binary", "summary"]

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
# Bodies up to this size are never queued: one trajectory's JSON is ~2.5 kB, and what so
# small a body can cost is far below the budget's resolution.
SMALL_BODY = 64 * 1024

# Calibrated costs (see the module docstring and docs/reliability.md), in bytes.
_FIXED = 16 * _MiB  # per request: buffers, the model's chunked temporaries, allocator slack
# Calibrated on SPEC's study, T × C = 10 × 15. A model of another study declares its shape
# (declare_output): a trajectory's array is then T·C float64s, and the per-step terms (the
# scores, the fallback, the answer) are T/10 of these, times the study's numbers per step
# over SPEC's 9 (16 with an orientation tolerance's rotation vectors and their std).
SPEC_SHAPE = (SPEC_STUDY.n_steps, SPEC_STUDY.n_columns)
SPEC_NUMBERS_PER_STEP = numbers_per_step(SPEC_STUDY)
_SCORES = 800  # mean, std (10 x 3 float64 each), deviation, p_fail (10 each), flags
# Scoring's out-of-domain fallback (app.scoring.score): a copy of each such trajectory and its
# physics positions. Costed as if every trajectory were out of domain: a body cannot say.
_FALLBACK = 1_450
# per trajectory; binary: the OIP binary tensors, one copy of each output as NPZ writes it
_OUTPUT = {"json": 9_000, "npz": 700, "binary": 700, "summary": 0}
_PER_NUMBER = 56  # a JSON number parsed: a Python float in a list, and its float64 copy
_MIN_BYTES_PER_NUMBER = 4  # "1.0," the shortest a client writes numbers (json.dumps: "1.0, ")
_NPY_HEADER = 128  # what numpy.save writes before the data of an (N, 10, 15) array


def estimate(
    body_bytes: int,
    *,
    output: Output = "json",
    npy: tuple[int, bool] | None = None,
    numbers: int | None = None,
    max_json_trajectories: int | None = None,
    shape: tuple[int, int] = SPEC_SHAPE,
    per_step_numbers: int = SPEC_NUMBERS_PER_STEP,
) -> int:
    """The bytes a request with a body of ``body_bytes`` will hold at its peak.

    ``npy`` is (trajectories, converted) for an NPY body: the count its header declares
    (exact; 0 for a body the route refuses before decoding it), and whether it must be
    converted to C-order native float64. Otherwise the body is costed as JSON, by its
    ``numbers`` (counted in the body once it is in; before that, as many as the bytes allow
    at 4 a number), of which at most ``max_json_trajectories`` trajectories can be answered.

    The body is held throughout, and twice while it is read (its chunks and the joined
    bytes); then comes the largest of the decoding (JSON: Python floats in lists), the
    scoring (the array, the scores, the out-of-domain fallback) and the answer. ``shape`` is
    the (T, C) of the route's model, ``per_step_numbers`` its outputs' numbers per step.
    """
    values = shape[0] * shape[1]
    per_step = _per_step(shape, per_step_numbers)
    scores = math.ceil(per_step * _SCORES)
    if npy is not None:
        n, converted = npy
        array = values * 8 if converted else 0
        decoding = 0
    else:
        if numbers is None:
            numbers = math.ceil(body_bytes / _MIN_BYTES_PER_NUMBER)
        n = math.ceil(numbers / values)
        if max_json_trajectories is not None:
            n = min(n, max_json_trajectories)
        array, decoding = values * 8, numbers * _PER_NUMBER
    scoring = n * (array + scores + math.ceil(per_step * _FALLBACK))
    answering = n * (array + scores + answer_bytes(output, shape, per_step_numbers))
    return _FIXED + body_bytes + max(body_bytes, decoding, scoring, answering)


def answer_bytes(output: Output, shape: tuple[int, int] = SPEC_SHAPE, per_step_numbers: int = SPEC_NUMBERS_PER_STEP) -> int:
    """One trajectory's answer as ``output``, for a model of ``shape`` (T, C) whose outputs
    have ``per_step_numbers`` numbers a step."""
    return math.ceil(_per_step(shape, per_step_numbers) * _OUTPUT[output])


def _per_step(shape: tuple[int, int], per_step_numbers: int) -> float:
    """The per-step terms of a model of ``shape`` against SPEC's, which they are calibrated on."""
    return shape[0] / SPEC_STUDY.n_steps * per_step_numbers / SPEC_NUMBERS_PER_STEP


def npy_header(prefix: bytes) -> tuple[int, tuple[int, ...], np.dtype[Any], bool] | None:
    """(header length, shape, dtype, Fortran order) from the start of an NPY body; None while
    ``prefix`` is too short to hold the header, or when it is no NPY header (the route will
    say why)."""
    stream = io.BytesIO(prefix)
    try:
        shape, fortran, dtype = read_npy_header(stream)
    except Exception:  # too short so far, or malformed: numpy raises ValueError and others
        return None
    return stream.tell(), shape, dtype, fortran


def _npy_trajectories(shape: tuple[int, ...], dtype: np.dtype[Any], expected: tuple[int, int]) -> int:
    """The trajectories an NPY header declares that the batch routes will decode (0 for an
    array they refuse on its header: not of the ``expected`` (T, C), or of another dtype)."""
    if (
        len(shape) != 3
        or shape[1:] != expected
        or dtype.kind != "f"
        or dtype.itemsize not in (4, 8)
    ):
        return 0
    return shape[0]


@dataclass(frozen=True)
class BodyCost:
    """A body's estimated cost; for a chunked body, also what is known of its size."""

    cost: int
    what: str  # for the 413: what the cost is for
    body_limit: int | None = None  # chunked NPY: the bytes its header promises, at most
    recost: Callable[[int, int], int] | None = None  # JSON: the cost from (its bytes, its numbers)


def body_cost(
    media: str | None,
    declared: int | None,
    prefix: bytes | None,
    *,
    output: Output,
    max_body_bytes: int,
    max_json_trajectories: int,
    shape: tuple[int, int] = SPEC_SHAPE,
    per_step_numbers: int = SPEC_NUMBERS_PER_STEP,
) -> BodyCost:
    """The estimate for a body of ``media`` type and ``declared`` length (None: chunked, of
    unknown length), whose first bytes are ``prefix`` (what has arrived of it, at least its
    NPY header when it is NPY). A JSON body is costed for as many numbers as its size allows
    (a chunked one as the largest allowed), and ``recost`` gives its estimate once it is in
    and its numbers have been counted. ``prefix`` None: nothing has been read
    yet (the client waits for "100 Continue"), and an NPY body is taken to be what
    ``numpy.save`` writes, C-order native float64, until its header says otherwise.
    ``shape`` is the (T, C) of the model the route serves, ``per_step_numbers`` its outputs'
    numbers per step."""
    size = declared if declared is not None else max_body_bytes
    values = shape[0] * shape[1]
    if media == NPY:
        n, dtype, limit, converted = 0, np.dtype(np.float64), None, False
        header = npy_header(prefix) if prefix is not None else None
        if prefix is None:
            n = max(0, size - _NPY_HEADER) // (values * 8)
        elif header is not None:
            length, array_shape, dtype, fortran = header
            if declared is None:  # the header says how long the body is
                size = limit = length + math.prod(array_shape) * dtype.itemsize
            data = max(0, size - length) // (values * dtype.itemsize)
            n = min(_npy_trajectories(array_shape, dtype, shape), data)
            converted = fortran or dtype != np.float64  # np.float64 is the native byte order
        what = f"{n:,} {dtype.name} trajectories from NPY, answered as {output}"
        cost = estimate(size, output=output, npy=(n, converted), shape=shape, per_step_numbers=per_step_numbers)
        return BodyCost(cost, what, body_limit=limit)

    def json_cost(size: int, numbers: int | None = None) -> int:
        return estimate(
            size,
            output=output,
            numbers=numbers,
            max_json_trajectories=max_json_trajectories,
            shape=shape,
            per_step_numbers=per_step_numbers,
        )

    what = f"a JSON body of {size:,} bytes, answered as {output}"
    return BodyCost(json_cost(size), what, recost=json_cost)


# (the body's first bytes, None before any has arrived; its Content-Length) → its estimate
BodyCoster = Callable[[bytes | None, int | None], BodyCost]


def retry_after(seconds: float) -> dict[str, str]:
    return {"Retry-After": str(max(1, math.ceil(seconds)))}


class Budget:
    """Bytes of estimated cost that admitted requests may hold at once; the rest wait in FIFO
    order. Single event loop: every method runs on the loop that serves the requests."""

    def __init__(self, capacity: int, queue_length: int, queue_timeout_s: float, metrics: Metrics) -> None:
        self.capacity = capacity
        self.queue_length = queue_length
        self.queue_timeout_s = queue_timeout_s
        self.in_use = 0
        self._metrics = metrics
        self._waiters: deque[tuple[int, asyncio.Future[None]]] = deque()
        self._closed: Callable[[], ApiProblem] | None = None
        self._trimming = False
        metrics.budget_bytes.set(capacity)
        self._update()

    @property
    def queued(self) -> int:
        return len(self._waiters)

    def refuse(self, reason: str) -> None:
        self._metrics.refused.labels(reason=reason).inc()

    def check(self, cost: int, what: str) -> None:
        """413 when ``cost`` would not fit even in an empty budget."""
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

    def try_take(self, cost: int) -> bool:
        """Take ``cost`` now if it fits and nobody is waiting before it."""
        if self._waiters or self.in_use + cost > self.capacity:
            return False
        self.in_use += cost
        self._update()
        return True

    async def wait(self, cost: int) -> None:
        """Take ``cost`` once it fits, in turn; 503 with Retry-After when the queue is full,
        after ``queue_timeout_s``, or when the server starts shutting down meanwhile. If the
        caller is cancelled (its client went away), its place is given up."""
        if self._closed is not None:
            raise self._closed()
        if len(self._waiters) >= self.queue_length:
            self.refuse("queue_full")
            raise self._busy(f"{len(self._waiters)} requests are already waiting (ATGP_QUEUE_LENGTH)")
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        entry = (cost, future)
        self._waiters.append(entry)
        self._update()
        try:
            async with asyncio.timeout(self.queue_timeout_s):
                await future
        except BaseException as exc:
            if future.done() and not future.cancelled() and future.exception() is None:
                self.release(cost)  # granted just as the wait ended: give it back
            elif entry in self._waiters:
                self._waiters.remove(entry)
                self._grant()  # the head may have been the one blocking the others
                self._update()
            if isinstance(exc, TimeoutError):
                self.refuse("queue_timeout")
                raise self._busy(f"waited {self.queue_timeout_s:g} s (ATGP_QUEUE_TIMEOUT_S)") from None
            raise

    def release(self, cost: int) -> None:
        self.in_use -= cost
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
            _, future = self._waiters.popleft()
            if not future.done():
                future.set_exception(problem())
        self._update()

    def _grant(self) -> None:
        while self._waiters and self.in_use + self._waiters[0][0] <= self.capacity:
            cost, future = self._waiters.popleft()
            if not future.done():
                self.in_use += cost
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
    worker thread still runs for it (``pin``), when the last such thread ends."""

    __slots__ = (
        "budget", "cost", "coster", "ended", "header_bytes", "output", "per_step_numbers", "pins", "reserved", "shape"
    )

    def __init__(self, budget: Budget) -> None:
        self.budget = budget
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
            self.budget.release(extra)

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
            self.budget.release(cost)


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
    budget.check(hold.cost + cost, what)
    hold.reserved = True
    if not budget.try_take(cost):
        await budget.wait(cost)
    hold.add(cost)
