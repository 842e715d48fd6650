"""``python -m app.api.server`` with timing counters around the pieces of the ``/v1`` routes.

    BENCH_COUNTERS=/tmp/counters.json python bench/instrumented_server.py

For ``bench/bench_service.py`` only. Before the server starts it wraps, by monkeypatching
the names the ``/v1`` handlers (:mod:`app.api.routes.v1`) call: ``read_body`` (the body
read, in the event loop), ``dh_from_json`` (JSON parsing and validation into the array),
``dh_from_npy`` (NPY decoding and bounds), ``check_dh`` (the study's bounds),
``Runtime.score`` (``app.scoring.score()``, counted), ``result_body``, ``batch_body`` and
``json_bytes`` (JSON response), ``npz_body`` (NPZ response), the ``/v1/predict`` handler
(``predict_one``: the route's work once FastAPI has solved its dependencies), the two
middlewares of the app (``RequestMiddleware``: request id, access log, metrics;
``GuardMiddleware``: drain and hang-up, each counted with all it wraps), and the whole ASGI
app for ``/v1/predict`` (Starlette's error middleware, the middlewares, routing, the route). Each counter adds up the CPU time of the
thread that runs the piece (``time.thread_time_ns()``: other processes do not count), the
wall time (``time.perf_counter_ns()``) and the calls. On SIGUSR1 it writes
``{"seq": n, "counters": {piece: [cpu_ns, wall_ns, calls]}}`` to ``$BENCH_COUNTERS``
(atomically; ``n`` counts the snapshots), so that the bench can take differences over one
wrk run or a few batches. A counter costs four clock reads, ~1 µs.

The CPU time of an ``async`` piece (``read_body``, the ASGI app) is the event loop's over
the piece's span, so it is the piece's own only while it does not wait; for ``/v1/predict``
it does not (a body of a few kB has arrived whole before the app is called).
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, TypeVar

from starlette.types import ASGIApp, Receive, Scope, Send

import app.api.main as api_main
from app.api import guard, logs, runtime, server
from app.api.routes import v1
from app.files.atomic import write_atomic

F = TypeVar("F", bound=Callable[..., Any])
COUNTERS: dict[str, list[int]] = {}


def _add(counter: list[int], cpu: int, wall: int) -> None:
    counter[0] += time.thread_time_ns() - cpu
    counter[1] += time.perf_counter_ns() - wall
    counter[2] += 1


def timed(name: str, fn: F) -> F:
    counter = COUNTERS.setdefault(name, [0, 0, 0])

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        cpu, wall = time.thread_time_ns(), time.perf_counter_ns()
        try:
            return fn(*args, **kwargs)
        finally:
            _add(counter, cpu, wall)

    return wrapper  # type: ignore[return-value]


def timed_async(name: str, fn: Callable[..., Awaitable[Any]]) -> Callable[..., Awaitable[Any]]:
    counter = COUNTERS.setdefault(name, [0, 0, 0])

    async def wrapper(*args: Any, **kwargs: Any) -> Any:
        cpu, wall = time.thread_time_ns(), time.perf_counter_ns()
        try:
            return await fn(*args, **kwargs)
        finally:
            _add(counter, cpu, wall)

    return wrapper


class TimedApp:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.counter = COUNTERS.setdefault("app", [0, 0, 0])

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] != "/v1/predict":
            await self.app(scope, receive, send)
            return
        cpu, wall = time.thread_time_ns(), time.perf_counter_ns()
        try:
            await self.app(scope, receive, send)
        finally:
            _add(self.counter, cpu, wall)


def snapshot(seq: list[int]) -> None:
    path = os.environ.get("BENCH_COUNTERS")
    if path:
        seq[0] += 1
        write_atomic(Path(path), json.dumps({"seq": seq[0], "counters": COUNTERS}).encode())


def main() -> None:
    v1.read_body = timed_async("read", v1.read_body)  # type: ignore[assignment]
    for name, attr in [
        ("parse", "dh_from_json"),
        ("npy", "dh_from_npy"),
        ("bounds", "check_dh"),
        ("fields", "result_body"),
        ("fields", "batch_body"),
        ("encode", "json_bytes"),
        ("npz", "npz_body"),
    ]:
        setattr(v1, attr, timed(name, getattr(v1, attr)))
    runtime.Runtime.score = timed("score", runtime.Runtime.score)  # type: ignore[method-assign]
    v1.predict_one = timed_async("handler", v1.predict_one)  # type: ignore[assignment]
    logs.RequestMiddleware.__call__ = timed_async("request_mw", logs.RequestMiddleware.__call__)  # type: ignore[method-assign]
    guard.GuardMiddleware.__call__ = timed_async("guard_mw", guard.GuardMiddleware.__call__)  # type: ignore[method-assign]
    create_app = api_main.create_app
    api_main.create_app = lambda *a, **k: TimedApp(create_app(*a, **k))  # type: ignore[assignment]
    seq = [0]
    signal.signal(signal.SIGUSR1, lambda *_: snapshot(seq))
    server.main()


if __name__ == "__main__":
    main()
