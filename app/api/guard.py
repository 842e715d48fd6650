"""The guard in front of every request: admission, the body timeout, and the drain.

:class:`GuardMiddleware` (pure ASGI, so the hot path pays a few µs) wraps each request's
``receive``. The first time a route reads a body larger than
:data:`~app.api.cost.SMALL_BODY`, the request is admitted against the memory budget
(:mod:`app.api.admission`): its cost estimated from Content-Length, or from the NPY header
and the bytes that carry it, read first. A JSON body holds an upper bound while it arrives,
then what its numbers (its commas, counted as it passes) cost; a chunked one is read up to
``SMALL_BODY`` first (a small body is never queued) and costed as the largest allowed until
it is in. While a request waits in the queue, its connection is watched: a client that hangs
up gives up its place at once. A client that sends ``Expect: 100-continue`` is not read at
all until admitted (uvicorn says "100 Continue" at the first read), so a refused one never
uploads its body; a refusal with the body still to come closes the connection.

The body must arrive within ``ATGP_BODY_TIMEOUT_S`` plus a second for every MiB received,
counting only the time spent waiting for the client (not the queue): past it the request is
answered 408 with ``Connection: close`` (uvicorn then closes the connection, and the partial
body is freed).

On SIGTERM or SIGINT (:func:`on_stop_signals`) the service drains: readiness turns 503,
queued requests and every new request but health and metrics get 503 with
``Connection: close``, the admitted ones run to completion for up to
``ATGP_DRAIN_TIMEOUT_S``, and then uvicorn's own shutdown proceeds (a second signal skips
the wait; uvicorn then gives stragglers app.api.server.SHUTDOWN_AFTER_DRAIN_S).
"""

from __future__ import annotations

import asyncio
import logging
import signal
from collections import deque
from collections.abc import Callable
from typing import Any

from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.admission import Budget, Hold, client_of, retry_after
from app.api.body import NPY, media_type
from app.api.cost import SMALL_BODY, BodyCost, body_cost, npy_header
from app.api.errors import ApiProblem, render
from app.api.metrics import Metrics
from app.api.settings import Settings

__all__ = ["Guard", "GuardMiddleware", "on_stop_signals"]

_log = logging.getLogger("atgp.guard")
_MiB = 2**20
# Served while draining: a load balancer must see readiness turn false, and metrics show it.
_SERVED_WHILE_DRAINING = frozenset({"/v2/health/ready", "/v2/health/live", "/metrics"})
_NEW, _READING, _DONE = 0, 1, 2  # a request's body: not read yet, being read, complete
# The body timeout grows by a second for every MiB that arrives (as Apache's mod_reqtimeout
# MinRate): a client that keeps sending is not cut because a busy server reads it slowly, and
# one that stalls or trickles is cut about ATGP_BODY_TIMEOUT_S after it stopped sending.
_SECONDS_PER_BYTE = 1 / 2**20


class Guard:
    """One process's admission state: the budget, the requests in flight, the drain."""

    def __init__(self, settings: Settings, metrics: Metrics) -> None:
        self.settings = settings
        self.metrics = metrics
        self.budget = Budget(
            settings.memory_budget_mb * _MiB,
            settings.queue_length,
            settings.queue_timeout_s,
            metrics,
            client_share=settings.client_share if settings.api_keys_file is not None else None,
        )
        self.in_flight = 0
        self.draining = False

    def start_draining(self) -> None:
        if self.draining:
            return
        self.draining = True
        self.metrics.draining.set(1)
        self.budget.close(_shutting_down)
        _log.info("draining", extra={"in_flight": self.in_flight, "timeout_s": self.settings.drain_timeout_s})

    async def drained(self, timeout_s: float) -> bool:
        """Wait until no request is in flight (True) or ``timeout_s`` has passed (False)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while self.in_flight > 0:
            if loop.time() >= deadline:
                return False
            await asyncio.sleep(0.05)
        return True


def _shutting_down() -> ApiProblem:
    return ApiProblem(
        503,
        "shutting-down",
        "the server is shutting down; send the request again (another instance will take it)",
        headers={**retry_after(1), "Connection": "close"},
    )


class GuardMiddleware:
    def __init__(self, app: ASGIApp, guard: Guard) -> None:
        self.app = app
        self.guard = guard

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        guard = self.guard
        if guard.draining and scope["path"] not in _SERVED_WHILE_DRAINING:
            guard.budget.refuse("shutting_down")
            await render(Request(scope), _shutting_down())(scope, receive, send)
            return
        gate = _Gate(guard, scope, receive)
        scope["atgp.hold"] = gate.hold
        guard.in_flight += 1
        try:
            await self.app(scope, gate.receive, send)
        finally:
            guard.in_flight -= 1
            gate.hold.end()


class _Gate:
    """One request's ``receive``: admission before the body is read, then the body timeout."""

    __slots__ = ("_allowed", "_commas", "_guard", "_left", "_receive", "_received", "_recost", "_scope", "_stash", "_state", "hold")  # fmt: skip

    def __init__(self, guard: Guard, scope: Scope, receive: Receive) -> None:
        self.hold = Hold(guard.budget)
        self._guard = guard
        self._scope = scope
        self._receive = receive
        self._left = guard.settings.body_timeout_s  # seconds of waiting for the client left
        self._state = _NEW
        self._stash: deque[Message] = deque()  # messages read ahead (NPY header, watching)
        self._received = 0
        self._allowed: int | None = None  # most body bytes the estimate allows (chunked NPY)
        self._recost: BodyCost | None = None  # a JSON body: costed again once it is in
        self._commas = 0  # in a JSON body being costed: its numbers, less one

    async def receive(self) -> Message:
        if self._state == _DONE:
            return await self._receive()
        if self._state == _NEW:
            self._state = _READING
            await self._admit()
        message = self._stash.popleft() if self._stash else self._count(await self._timed())
        if message["type"] != "http.request" or not message.get("more_body", False):
            self._state = _DONE
            self._scope["atgp.body_read"] = True  # app.api.limits then watches for a hang-up
            if self._recost is not None and message["type"] == "http.request":
                await self._settle(self._recost)
        if self._allowed is not None and self._received > self._allowed:
            msg = f"the body holds more than the {self._allowed} bytes its NPY header promises"
            raise ApiProblem(400, "malformed-npy", msg, errors=[{"loc": ["body"], "msg": msg}])
        return message

    def _count(self, message: Message) -> Message:
        body = message.get("body", b"")
        self._received += len(body)
        self._left += len(body) * _SECONDS_PER_BYTE
        if self._recost is not None:
            self._commas += body.count(b",")  # at memory speed
        return message

    async def _settle(self, estimate: BodyCost) -> None:
        """The JSON body is in: hold what its numbers cost. Usually less than was held; more
        for numbers shorter than 4 bytes ("0,0,0"), which must then fit as well."""
        assert estimate.recost is not None
        cost = estimate.recost(self._received, self._commas + 1)
        if cost <= self.hold.cost:
            self.hold.shrink(cost)
        else:
            more = BodyCost(
                cost, f"a JSON body of {self._received:,} bytes holding {self._commas + 1:,} numbers"
            )
            await self._take(more, watch=False, extra=cost - self.hold.cost)

    async def _timed(self) -> Message:
        """The next message, within the time left for the body; 408 beyond it."""
        loop = asyncio.get_running_loop()
        start = loop.time()
        try:
            async with asyncio.timeout(self._left):
                return await self._receive()
        except TimeoutError:
            self._guard.budget.refuse("body_timeout")
            timeout = self._guard.settings.body_timeout_s
            raise ApiProblem(
                408,
                "body-timeout",
                f"the request body did not arrive within {timeout:g} s (ATGP_BODY_TIMEOUT_S) and a "
                f"second per MiB received; {self._received} bytes were received",
                errors=[{"loc": ["body"], "msg": "incomplete body"}],
                headers={"Connection": "close"},
            ) from None
        finally:
            self._left -= loop.time() - start

    async def _read_ahead(self, enough: Callable[[bytes], bool]) -> bytes:
        """Read messages into the stash until the body ends or ``enough(prefix)`` (the
        prefix kept is at most SMALL_BODY bytes), and return the prefix."""
        prefix = b""
        while True:
            message = self._count(await self._timed())
            self._stash.append(message)
            if message["type"] != "http.request":
                return prefix
            if len(prefix) < SMALL_BODY:
                prefix += message.get("body", b"")[: SMALL_BODY - len(prefix)]
            if not message.get("more_body", False) or enough(prefix):
                return prefix

    def _stashed_end(self) -> str | None:
        """How the stash ends the body: "body" (its last part), "gone" (a disconnect), or None."""
        last = self._stash[-1] if self._stash else None
        if last is None or (last["type"] == "http.request" and last.get("more_body", False)):
            return None
        return "body" if last["type"] == "http.request" else "gone"

    async def _admit(self) -> None:
        hold, settings = self.hold, self._guard.settings
        if hold.reserved:
            return
        hold.client = client_of(self._scope, hold.budget)
        declared, media, expects = _headers(self._scope)
        if declared is not None and declared <= SMALL_BODY:
            return

        def cost(prefix: bytes | None) -> BodyCost:
            if hold.coster is not None:
                return hold.coster(prefix, declared)
            return body_cost(
                media,
                declared,
                prefix,
                output=hold.output,
                max_body_bytes=settings.max_body_bytes,
                max_json_trajectories=settings.max_batch_json,
                shape=hold.shape,
                per_step_numbers=hold.per_step_numbers,
            )

        # A body whose first bytes say what it holds (an NPY header, a route's declared
        # header) is costed from them: they are read first.
        header_in: Callable[[bytes], bool] | None = None
        if hold.header_bytes is not None:
            wanted = min(hold.header_bytes, SMALL_BODY)
            header_in = lambda p: len(p) >= wanted  # noqa: E731
        elif media == NPY:
            header_in = lambda p: npy_header(p) is not None or len(p) >= SMALL_BODY  # noqa: E731
        if expects and declared is not None:
            # "Expect: 100-continue": the client sends its body only after uvicorn's "100
            # Continue", which the first read sends. So nothing is read (or watched) until
            # the request is admitted: a refused one never uploads its body.
            first = cost(None)
            if not await self._take(first, watch=False):
                return
            if header_in is None:
                self._recost = first  # count its numbers as it comes
                return
            prefix = await self._read_ahead(header_in)
            final = cost(prefix)
            if final.cost < hold.cost:
                hold.shrink(final.cost)
            elif final.cost > hold.cost:  # not float64 as first assumed: the difference too
                await self._take(final, watch=False, extra=final.cost - hold.cost)
            if final.recost is not None:  # it turned out to be JSON: count its numbers
                self._recost = final
                self._commas = sum(m.get("body", b"").count(b",") for m in self._stash)
            self._allowed = final.body_limit
            return
        prefix = b""
        if header_in is not None:
            prefix = await self._read_ahead(header_in)
        elif declared is None:
            prefix = await self._read_ahead(lambda p: len(p) >= SMALL_BODY)
        end = self._stashed_end()
        if end == "gone" or (end == "body" and declared is None and self._received <= SMALL_BODY):
            return  # nothing to admit: the route reads the disconnect, or a small body
        estimate = cost(prefix)
        self._allowed = estimate.body_limit
        if estimate.recost is not None:  # count the numbers, in what has arrived and what will
            self._recost = estimate
            self._commas = sum(m.get("body", b"").count(b",") for m in self._stash)
        await self._take(estimate, watch=True)

    async def _take(self, estimate: BodyCost, *, watch: bool, extra: int | None = None) -> bool:
        """Hold ``estimate`` (or ``extra`` more, to reach it) once the budget can, waiting in the
        queue if need be: 413 if it never could, 503 from the queue; False if the client left.
        A JSON body's estimate before it is in is an upper bound: it holds at most the whole
        budget, and is judged (and given back down) once its numbers are counted."""
        hold = self.hold
        budget = hold.budget
        cost = extra if extra is not None else estimate.cost
        bound = estimate.recost is not None
        if bound:
            cost = min(cost, budget.capacity if hold.client is None else budget.client_capacity)
        try:
            if not bound:
                budget.check(estimate.cost, estimate.what, hold.client)
            if budget.try_take(cost, hold.client) or await self._wait(cost, watch):
                hold.add(cost)
                return True
            return False
        except ApiProblem as problem:
            # Refused with the body still to come: close the connection after the answer, or
            # uvicorn would read the rest of it to throw it away, taking the bandwidth and CPU
            # of the admitted uploads (the answer still arrives: clients read it after the
            # failed write, as httpx and curl do; see docs/reliability.md).
            problem.headers["Connection"] = "close"
            raise

    async def _wait(self, cost: int, watch: bool) -> bool:
        """Wait for the budget (True once admitted); with ``watch``, watching the connection:
        one more message is read and stashed meanwhile, so a client that hangs up while
        queued gives up its place at once (False; the route then reads the disconnect)."""
        budget, client = self.hold.budget, self.hold.client
        if not watch:
            await budget.wait(cost, client)
            return True
        waiting = asyncio.ensure_future(budget.wait(cost, client))
        watching = asyncio.ensure_future(self._receive())
        try:
            await asyncio.wait((waiting, watching), return_when=asyncio.FIRST_COMPLETED)
            if watching.done():
                message = self._count(watching.result())
                self._stash.append(message)
                if message["type"] == "http.disconnect":
                    waiting.cancel()
                    await asyncio.gather(waiting, return_exceptions=True)  # its place is given up
                    budget.refuse("client_gone")
                    return False
            await waiting
            return True
        finally:
            for task in (waiting, watching):
                if not task.done():
                    task.cancel()


def _headers(scope: Scope) -> tuple[int | None, str | None, bool]:
    """(Content-Length, media type, Expect: 100-continue) of a request; None for a length
    that is absent or not a number."""
    length: int | None = None
    kind: str | None = None
    expects = False
    for name, value in scope["headers"]:
        if name == b"content-length":
            text = value.decode("latin-1")
            length = int(text) if text.isdigit() else None
        elif name == b"content-type":
            kind = media_type(value.decode("latin-1"))
        elif name == b"expect":
            expects = value.lower() == b"100-continue"
    return length, kind, expects


def on_stop_signals(guard: Guard) -> Callable[[], None]:
    """Drain on SIGTERM and SIGINT, then pass the signal on to the handler that was there
    (uvicorn's, which shuts the server down); a second signal passes on at once. Returns the
    function that puts the previous handlers back. A no-op off the main thread (tests)."""
    loop = asyncio.get_running_loop()
    signals = (signal.SIGTERM, signal.SIGINT)
    previous: dict[int, Any] = {}
    tasks: set[asyncio.Task[None]] = set()

    def forward(sig: int) -> None:
        handler = previous[sig]
        if callable(handler):
            handler(sig, None)
        else:  # no Python handler before ours: the default action
            signal.signal(sig, handler)
            signal.raise_signal(sig)

    async def drain_then_forward(sig: int) -> None:
        timeout = guard.settings.drain_timeout_s
        if not await guard.drained(timeout):
            _log.warning("drain timeout", extra={"in_flight": guard.in_flight, "timeout_s": timeout})
        forward(sig)

    def handle(sig: int) -> None:
        if guard.draining:
            forward(sig)
            return
        guard.start_draining()
        task = loop.create_task(drain_then_forward(sig))
        tasks.add(task)
        task.add_done_callback(tasks.discard)

    def restore() -> None:
        for sig, handler in previous.items():
            loop.remove_signal_handler(sig)
            signal.signal(sig, handler)

    try:
        for sig in signals:
            handler = signal.getsignal(sig)
            loop.add_signal_handler(sig, handle, sig)
            previous[sig] = handler
    except (NotImplementedError, RuntimeError, ValueError) as exc:  # e.g. not the main thread
        _log.debug("no drain on stop signals", extra={"reason": str(exc)})
        restore()
        return lambda: None
    return restore
