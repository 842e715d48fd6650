"""The guard: admission when a body is first read, the body timeout, a client leaving the queue,
the drain and the stop signals. Requests are driven as uvicorn would, through the ASGI calls
(the test client sends a body in one piece and cannot stall or hang up)."""

from __future__ import annotations

import asyncio
import io
import json
import os
import signal
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from app.api.admission import hold_of
from app.api.body import JSON, NPY, read_body
from app.api.cost import SMALL_BODY, body_cost
from app.api.guard import Guard, on_stop_signals
from app.api.main import create_app
from app.api.metrics import Metrics
from app.api.settings import Settings

from . import fake
from .helpers import TestClient, assert_problem, nominal

MiB = 2**20
Event = tuple[Any, ...]  # ("body", bytes, more_body) | ("sleep", seconds) | ("gone",)


def probe_app(tmp_path: Any, **settings: Any) -> FastAPI:
    """The service with one more route, /probe, that reads its body and says what it held."""
    app = create_app(Settings(store=tmp_path, **settings), source=fake.serving(fake.served_model()))

    async def probe(request: Request) -> JSONResponse:
        body = await read_body(request, 2**30)
        hold = hold_of(request)
        assert hold is not None
        return JSONResponse({"bytes": len(body), "held": hold.cost, "in_use": hold.budget.in_use})

    app.router.add_route("/probe", probe, methods=["POST"])
    return app


async def exchange(
    app: FastAPI, headers: Sequence[tuple[str, str]], script: list[Event], path: str = "/probe"
) -> tuple[int, dict[str, str], bytes]:
    """One POST through the ASGI interface: ``receive`` plays ``script`` (consuming it), then
    (as uvicorn) waits until the response has been sent and reports a disconnect."""
    events = script
    sent: list[dict[str, Any]] = []
    done = asyncio.Event()

    async def receive() -> dict[str, Any]:
        while events:
            event = events.pop(0)
            if event[0] == "sleep":
                await asyncio.sleep(event[1])
            elif event[0] == "gone":
                return {"type": "http.disconnect"}
            else:
                return {"type": "http.request", "body": event[1], "more_body": event[2]}
        await done.wait()
        return {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)
        if message["type"] == "http.response.body" and not message.get("more_body", False):
            done.set()

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [(k.encode(), v.encode()) for k, v in headers],
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 80),
        "state": {},
    }
    await app(scope, receive, send)
    start = sent[0]
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return start["status"], {k.decode(): v.decode() for k, v in start["headers"]}, body


def npy(n: int) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ones((n, 10, 15)))
    return buffer.getvalue()


def sized(media: str, body: bytes) -> list[tuple[str, str]]:
    return [("content-type", media), ("content-length", str(len(body)))]


def json_costs(body: bytes, declared: int | None, capacity: int = 2048 * MiB) -> tuple[int, int]:
    """What a JSON body holds while it arrives (an upper bound, at most the budget), and once
    it is in and its numbers are counted."""
    cost = body_cost(
        JSON,
        declared,
        body[:SMALL_BODY],
        output="json",
        max_body_bytes=128 * MiB,
        max_json_trajectories=10_000,
    )
    assert cost.recost is not None
    return min(cost.cost, capacity), cost.recost(len(body), body.count(b",") + 1)


def numbers(n: int) -> bytes:
    """A JSON body of ``n`` trajectories of 1.0s."""
    return json.dumps({"dh": [[[1.0] * 15] * 10] * n}).encode()


def refused(app: FastAPI, reason: str) -> float:
    metrics: Metrics = app.state.runtime.metrics
    return metrics.refused.labels(reason=reason)._value.get()


# -- admission ------------------------------------------------------------------------------------------
def test_a_large_body_is_admitted_at_its_estimate_and_released_after(tmp_path: Any) -> None:
    app = probe_app(tmp_path)
    small = b" " * SMALL_BODY
    large = numbers(100)  # 75 kB
    arriving, counted = json_costs(large, len(large))
    seen: list[int] = []

    async def test() -> None:
        status, _, body = await exchange(app, sized(JSON, small), [("body", small, False)])
        assert (status, json.loads(body)["held"]) == (200, 0)  # small bodies are never queued

        async def watch() -> None:
            while True:
                seen.append(app.state.guard.budget.in_use)
                await asyncio.sleep(0.005)

        watcher = asyncio.create_task(watch())
        parts: list[Event] = [("body", large[:1000], True), ("sleep", 0.05), ("body", large[1000:], False)]
        status, _, body = await exchange(app, sized(JSON, large), parts)
        watcher.cancel()
        assert (status, json.loads(body)["held"]) == (200, counted)
        assert max(seen) == arriving > counted  # an upper bound while it arrives
        assert app.state.guard.budget.in_use == 0

    asyncio.run(test())


def test_an_npy_body_is_costed_from_its_header(tmp_path: Any) -> None:
    app = probe_app(tmp_path)
    body = npy(1000)
    expected = body_cost(
        NPY, len(body), body, output="json", max_body_bytes=128 * MiB, max_json_trajectories=10
    )

    async def test() -> None:
        def parts(tail: bytes = b"") -> list[Event]:
            return [("body", body[:100], True), ("body", body[100:] + tail, False)]

        status, _, got = await exchange(app, sized(NPY, body), parts())
        assert (status, json.loads(got)) == (
            200,
            {"bytes": len(body), "held": expected.cost, "in_use": expected.cost},
        )
        # Chunked (no Content-Length): the header says how long it is, and it may not be longer.
        chunked = [("content-type", NPY)]
        status, _, got = await exchange(app, chunked, parts())
        assert (status, json.loads(got)["held"]) == (200, expected.cost)
        status, _, got = await exchange(app, chunked, parts(b"x"))
        assert status == 400 and "promises" in json.loads(got)["detail"]

    asyncio.run(test())


def test_a_chunked_json_body_is_costed_as_the_largest_until_it_is_in(tmp_path: Any) -> None:
    app = probe_app(tmp_path)
    body = numbers(300)
    arriving, counted = json_costs(body, None)
    seen: list[int] = []

    async def test() -> None:
        chunked = [("content-type", JSON)]
        status, _, got = await exchange(app, chunked, [("body", b"{", True), ("body", b"}", False)])
        assert (status, json.loads(got)["held"]) == (200, 0)  # small once it is in: never queued

        async def watch() -> None:
            while True:
                seen.append(app.state.guard.budget.in_use)
                await asyncio.sleep(0.005)

        watcher = asyncio.create_task(watch())
        parts: list[Event] = [
            ("body", body[: 2 * SMALL_BODY], True),
            ("sleep", 0.05),
            ("body", body[2 * SMALL_BODY :], False),
        ]
        status, _, got = await exchange(app, chunked, parts)
        watcher.cancel()
        assert (status, json.loads(got)["held"]) == (200, counted)
        assert max(seen) == arriving > counted

    asyncio.run(test())


def test_a_request_over_the_whole_budget_is_413(tmp_path: Any) -> None:
    app = probe_app(tmp_path, memory_budget_mb=16)
    body = npy(2000)  # ~35 MiB estimated: known from the header, before the data is read
    dense = numbers(1500)  # ~1.1 MB of JSON, ~31 MiB once its 225,000 numbers are counted

    async def test() -> None:
        script: list[Event] = [("body", body[:200], True), ("body", body[200:], False)]
        status, headers, got = await exchange(app, sized(NPY, body), script)
        assert status == 413 and headers["content-type"] == "application/problem+json"
        assert len(script) == 1 and headers["connection"] == "close"  # the data never read
        assert "ATGP_MEMORY_BUDGET_MB" in json.loads(got)["detail"]
        status, _, got = await exchange(app, sized(JSON, dense), [("body", dense, False)])
        assert status == 413 and "numbers" in json.loads(got)["detail"]
        assert refused(app, "over_budget") == 2 and app.state.guard.budget.in_use == 0

    asyncio.run(test())


def test_with_expect_100_continue_nothing_is_read_until_admitted(tmp_path: Any) -> None:
    app = probe_app(tmp_path, queue_timeout_s=0.2)
    budget = app.state.guard.budget
    body = npy(1000)
    float32 = io.BytesIO()
    np.save(float32, np.ones((1000, 10, 15), dtype="<f4"))

    def final(data: bytes) -> int:
        return body_cost(
            NPY, len(data), data, output="json", max_body_bytes=128 * MiB, max_json_trajectories=10
        ).cost

    async def test() -> None:
        expect = [*sized(NPY, body), ("expect", "100-continue")]
        assert budget.try_take(budget.capacity)
        script: list[Event] = [("body", body, False)]
        status, headers, _ = await exchange(app, expect, script)
        assert (status, len(script), headers["connection"]) == (503, 1, "close")  # never read: never sent
        budget.release(budget.capacity)
        for data in (body, float32.getvalue()):  # costed as float64 first, then from the header
            head = [*sized(NPY, data), ("expect", "100-continue")]
            status, _, got = await exchange(app, head, [("body", data, False)])
            assert (status, json.loads(got)["held"]) == (200, final(data))
        assert budget.in_use == 0

    asyncio.run(test())


# -- the queue and the body timeout --------------------------------------------------------------------
def test_time_in_the_queue_does_not_count_against_the_body_timeout(tmp_path: Any) -> None:
    app = probe_app(tmp_path, body_timeout_s=0.2, queue_timeout_s=5)
    budget = app.state.guard.budget
    body = b" " * (SMALL_BODY + 1)

    async def test() -> None:
        assert budget.try_take(budget.capacity)
        asyncio.get_running_loop().call_later(0.4, budget.release, budget.capacity)
        status, _, got = await exchange(app, sized(JSON, body), [("body", body, False)])
        assert status == 200, got

    asyncio.run(test())


def test_a_body_that_stalls_is_a_408_and_the_connection_closed(tmp_path: Any) -> None:
    app = probe_app(tmp_path, body_timeout_s=0.2)
    body = b" " * (SMALL_BODY + 1)

    async def test() -> None:
        for head in (sized(JSON, body), [("content-type", JSON), ("content-length", "10")]):
            script = [("body", body[:10], True), ("sleep", 30)]
            status, headers, got = await asyncio.wait_for(exchange(app, head, script), 5)
            assert (status, headers["connection"], headers["content-type"]) == (
                408,
                "close",
                "application/problem+json",
            )
            assert "ATGP_BODY_TIMEOUT_S" in json.loads(got)["detail"]
        assert refused(app, "body_timeout") == 2 and app.state.guard.budget.in_use == 0

    asyncio.run(test())


def test_a_body_that_keeps_coming_is_not_cut_at_the_base_timeout(tmp_path: Any) -> None:
    app = probe_app(tmp_path, body_timeout_s=0.2)
    part = b" " * (256 * 1024)  # each part that arrives allows a quarter of a second more

    async def test() -> None:
        script: list[Event] = []
        for _ in range(5):
            script += [("body", part, True), ("sleep", 0.1)]
        script.append(("body", b"", False))
        status, _, got = await exchange(
            app, [("content-type", JSON), ("content-length", str(5 * len(part)))], script
        )
        assert status == 200 and json.loads(got)["bytes"] == 5 * len(part)

    asyncio.run(test())


def test_a_client_that_leaves_the_queue_frees_its_place_at_once(tmp_path: Any) -> None:
    app = probe_app(tmp_path, queue_timeout_s=30)
    budget = app.state.guard.budget
    body = b" " * (SMALL_BODY + 1)

    async def test() -> None:
        assert budget.try_take(budget.capacity)
        script = [("sleep", 0.1), ("gone",)]
        status, _, _ = await asyncio.wait_for(exchange(app, sized(JSON, body), script), 5)
        assert status == 400  # incomplete-body, for nobody: the client is gone
        assert budget.queued == 0 and budget.in_use == budget.capacity
        assert refused(app, "client_gone") == 1

    asyncio.run(test())


def test_a_queued_request_gets_503_with_retry_after(tmp_path: Any) -> None:
    app = probe_app(tmp_path, queue_timeout_s=0.1)
    budget = app.state.guard.budget
    body = b" " * (SMALL_BODY + 1)

    async def test() -> None:
        assert budget.try_take(budget.capacity)
        status, headers, got = await exchange(app, sized(JSON, body), [("body", body, False)])
        assert (status, headers["retry-after"]) == (503, "1")
        assert json.loads(got)["type"].endswith(":busy")
        assert budget.queued == 0 and refused(app, "queue_timeout") == 1

    asyncio.run(test())


# -- the drain ------------------------------------------------------------------------------------------
def test_draining_refuses_new_work_and_turns_readiness_false(tmp_path: Any) -> None:
    app = create_app(Settings(store=tmp_path), source=fake.serving(fake.served_model()))
    with TestClient(app) as client:
        assert client.get("/v2/health/ready").status_code == 200
        app.state.guard.start_draining()
        refused = assert_problem(client.post("/v1/predict", json={"dh": nominal()}), 503)
        assert refused["type"].endswith(":shutting-down")
        response = client.get("/v1/schema")
        assert response.status_code == 503 and response.headers["connection"] == "close"
        assert response.headers["retry-after"] == "1"
        oip = client.post("/v2/models/ur5-atgp/infer", json={})
        assert oip.status_code == 503 and set(oip.json()) == {"error"}
        ready = client.get("/v2/health/ready")
        assert ready.status_code == 503 and ready.json()["reason"] == "shutting down"
        assert ready.json()["ready"] is False and ready.json()["model"] is not None
        assert client.get("/v2/health/live").status_code == 200
        metrics = client.get("/metrics").text
        assert (
            "atgp_draining 1.0" in metrics
            and 'atgp_requests_refused_total{reason="shutting_down"} 3.0' in metrics
        )


def test_drained_waits_for_the_requests_in_flight(tmp_path: Any) -> None:
    app = probe_app(tmp_path)
    guard: Guard = app.state.guard
    body = b"{}"

    async def test() -> None:
        request = asyncio.create_task(
            exchange(app, sized(JSON, body), [("sleep", 0.3), ("body", body, False)])
        )
        await asyncio.sleep(0.05)
        assert guard.in_flight == 1 and not await guard.drained(0.05)
        assert await guard.drained(2) and request.done() and guard.in_flight == 0

    asyncio.run(test())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_drains_then_passes_on(tmp_path: Any, sig: signal.Signals) -> None:
    guard = Guard(Settings(store=tmp_path, drain_timeout_s=5), Metrics())
    forwarded: list[int] = []

    def uvicorns(signum: int, frame: object) -> None:  # stands in for uvicorn's handler
        forwarded.append(signum)

    original = signal.signal(sig, uvicorns)

    async def until(condition: Any) -> None:
        for _ in range(200):
            if condition():
                return
            await asyncio.sleep(0.01)

    async def test() -> None:
        restore = on_stop_signals(guard)
        try:
            guard.in_flight = 1  # a request in flight: the signal waits for it
            os.kill(os.getpid(), sig)
            await until(lambda: guard.draining)
            assert guard.draining and forwarded == []
            guard.in_flight = 0
            await until(lambda: forwarded)
            assert forwarded == [sig]
            os.kill(os.getpid(), sig)  # a second one passes on at once
            await until(lambda: len(forwarded) == 2)
            assert forwarded == [sig, sig]
        finally:
            restore()

    try:
        asyncio.run(test())
        assert signal.getsignal(sig) is uvicorns  # put back
    finally:
        signal.signal(sig, original)
