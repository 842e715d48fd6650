"""Admission and limits on a real uvicorn server: concurrent large batches with single
predictions among them, stalled uploads, lying Content-Lengths, chunked bodies beyond the
limit, a client that hangs up while queued, and SIGTERM with batches in flight. Loopback
only; every client bounded in count and time. The served model is the fake one, made slow
(``tests.api.fake:create_slow_app``) where the test needs work that lasts; the memory targets are
bench/load.py's (docs/reliability.md), not asserted here."""

from __future__ import annotations

import contextlib
import io
import json
import re
import signal
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest

from app.api.proto import grpc_service_pb2 as pb
from app.api.proto.grpc_service_pb2_grpc import GRPCInferenceServiceStub
from app.domain.study import SPEC_STUDY

from .support import Server, free_port, metric, record

PREDICT = json.dumps({"dh": SPEC_STUDY.nominal_dh().tolist()}).encode()
JSON = {"content-type": "application/json"}
NPY = {"content-type": "application/x-npy"}


def npy(n: int) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.broadcast_to(SPEC_STUDY.nominal_dh(), (n, 10, 15)))
    return buffer.getvalue()


@contextlib.contextmanager
def serving(tmp_path: Path, delay_s: float = 0.0, **settings: str) -> Iterator[Server]:
    env = {f"ATGP_{k.upper()}": v for k, v in settings.items()}
    with Server(
        tmp_path, tmp_path, factory="tests.api.fake:create_slow_app", ATGP_FAKE_DELAY_S=str(delay_s), **env
    ) as srv:
        srv.wait_ready()
        yield srv
        if srv.proc is not None and srv.proc.poll() is None:
            _no_server_errors(srv)


def _no_server_errors(srv: Server) -> None:
    text = httpx.get(srv.base + "/metrics", timeout=10).text
    assert not [line for line in text.splitlines() if 'status="500"' in line]
    assert not [e for e in srv.log_entries() if e.get("level") == "error"], srv.log_text()


def _gauge(srv: Server, name: str, **labels: str) -> float:
    value = metric(httpx.get(srv.base + "/metrics", timeout=10).text, name, **labels)
    return 0.0 if value is None else value


def _until(condition: Callable[[], bool], seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, f"not {what} within {seconds} s"
        time.sleep(0.02)


class Exchange:
    """One request on a fresh connection: the first response, and when the server closed."""

    def __init__(self, port: int, data: bytes, *, wait_close: bool, timeout: float = 20) -> None:
        self.status: int | None = None
        self.head, self.body = b"", b""
        self.closed: float | None = None  # seconds from the send to the server's close
        with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
            start = time.monotonic()
            sock.sendall(data)
            buffer = b""
            with contextlib.suppress(ConnectionResetError):
                while b"\r\n\r\n" not in buffer or len(buffer) < self._length(buffer):
                    chunk = sock.recv(65536)
                    if not chunk:
                        self.closed = time.monotonic() - start
                        break
                    buffer += chunk
                if wait_close and self.closed is None:
                    while sock.recv(65536):
                        pass
                    self.closed = time.monotonic() - start
            if self.closed is None and wait_close:  # reset by the server
                self.closed = time.monotonic() - start
        self.head, _, rest = buffer.partition(b"\r\n\r\n")
        found = re.match(rb"HTTP/1\.1 (\d{3}) ", self.head)
        self.status = int(found.group(1)) if found else None
        self.body = rest[: self._length(buffer) - len(self.head) - 4] if self.head else b""

    @staticmethod
    def _length(buffer: bytes) -> int:
        """The whole first response's length, once its head is in (else more than ``buffer``)."""
        head, sep, _ = buffer.partition(b"\r\n\r\n")
        if not sep:
            return len(buffer) + 1
        found = re.search(rb"(?im)^content-length:\s*(\d+)", head)
        return len(head) + 4 + (int(found.group(1)) if found else 0)

    def header(self, name: str) -> str | None:
        found = re.search(rb"(?im)^" + name.encode() + rb":\s*(.*?)\r?$", self.head)
        return found.group(1).decode() if found else None

    def problem(self) -> dict[str, Any]:
        assert self.header("content-type") == "application/problem+json", self.head
        problem: dict[str, Any] = json.loads(self.body)
        return problem


def _post(head: str, length: int | None = None, chunked: bool = False) -> bytes:
    lines = [f"POST {head} HTTP/1.1", "Host: 127.0.0.1"]
    lines.append("Transfer-Encoding: chunked" if chunked else f"Content-Length: {length}")
    return ("\r\n".join(lines) + "\r\n").encode()


def _chunks(body: bytes, size: int = 1 << 16) -> bytes:
    parts = [
        b"%x\r\n%s\r\n" % (len(body[i : i + size]), body[i : i + size]) for i in range(0, len(body), size)
    ]
    return b"".join(parts) + b"0\r\n\r\n"


@pytest.mark.slow
def test_concurrent_large_batches_are_admitted_or_refused_while_single_predictions_flow(
    tmp_path: Path,
) -> None:
    """10 batches of 20,000 NPY trajectories at once against a budget that holds two: the two
    are scored (1.5 s each), the rest wait 0.5 s or find the queue full, and get 503 with
    Retry-After; every request is answered, and /v1/predict keeps answering 200 meanwhile."""
    body = npy(20_000)
    settings = {"memory_budget_mb": "170", "queue_timeout_s": "0.5", "queue_length": "3"}
    with serving(tmp_path, delay_s=1.5, **settings) as srv:
        outcomes: list[tuple[int | None, bool]] = []
        singles: list[int] = []
        stop = threading.Event()

        def batch() -> None:
            try:
                r = httpx.post(
                    srv.base + "/v1/predict/batch",
                    content=body,
                    headers={**NPY, "accept": "application/x-npz"},
                    timeout=30,
                )
            except httpx.HTTPError:
                outcomes.append((None, False))
                return
            if r.status_code == 200:
                with np.load(io.BytesIO(r.content), allow_pickle=False) as f:
                    outcomes.append((200, f["mean_mm"].shape == (20_000, 10, 3)))
            else:
                outcomes.append((r.status_code, r.status_code == 503 and r.headers.get("retry-after") == "1"))

        def single() -> None:
            with httpx.Client(base_url=srv.base, timeout=10) as client:
                while not stop.is_set():
                    singles.append(client.post("/v1/predict", content=PREDICT, headers=JSON).status_code)

        predictor = threading.Thread(target=single)
        predictor.start()
        clients = [threading.Thread(target=batch) for _ in range(10)]
        for thread in clients:
            thread.start()
        for thread in clients:
            thread.join(60)
        stop.set()
        predictor.join(15)
        statuses = Counter(status for status, _ in outcomes)
        record("concurrent batches (real server)", dict(statuses))
        assert len(outcomes) == 10 and all(ok for _, ok in outcomes), outcomes
        assert statuses[200] >= 2 and statuses[503] >= 1, statuses
        assert singles and set(singles) == {200}, Counter(singles)
        assert _gauge(srv, "atgp_memory_budget_in_use_bytes") == 0
        assert _gauge(srv, "atgp_admission_queue_length") == 0
        refusals = sum(
            _gauge(srv, "atgp_requests_refused_total", reason=r) for r in ("queue_full", "queue_timeout")
        )
        assert refusals == statuses[503]


@pytest.mark.slow
def test_stalled_uploads_are_cut(tmp_path: Path) -> None:
    """20 clients declare a 5 MB NPY body, send 200 kB of it and stop. Those admitted get 408
    when the body timeout passes; those queued get 503 at the queue timeout, or at once when
    the queue is full; each is closed after its answer. None stays connected."""
    body = npy(4_000)
    request = (
        _post("/v1/predict/batch", len(body)) + b"Content-Type: application/x-npy\r\n\r\n" + body[:200_000]
    )
    settings = {
        "memory_budget_mb": "300",
        "queue_length": "8",
        "queue_timeout_s": "0.5",
        "body_timeout_s": "1.5",
    }
    with serving(tmp_path, **settings) as srv:
        results: list[tuple[int | None, float | None]] = []

        def stall() -> None:
            exchange = Exchange(srv.port, request, wait_close=True)
            results.append((exchange.status, exchange.closed))

        threads = [threading.Thread(target=stall) for _ in range(20)]
        for thread in threads:
            thread.start()
        predict = httpx.post(srv.base + "/v1/predict", content=PREDICT, headers=JSON, timeout=10)
        for thread in threads:
            thread.join(30)
        statuses = Counter(status for status, _ in results)
        record("stalled uploads (real server)", dict(statuses))
        assert predict.status_code == 200
        assert len(results) == 20 and set(statuses) <= {408, 503} and statuses[408] >= 1, statuses
        assert all(closed is not None and closed < 1.5 + 0.2 + 3 for _, closed in results), results
        assert _gauge(srv, "atgp_requests_refused_total", reason="body_timeout") == statuses[408]
        assert _gauge(srv, "atgp_memory_budget_in_use_bytes") == 0


@pytest.mark.slow
def test_lying_lengths_and_chunked_bodies_beyond_the_limit_get_4xx(tmp_path: Path) -> None:
    body = npy(200)  # 240 kB: admitted against the budget
    npy_head = b"Content-Type: application/x-npy\r\n\r\n"
    json_head = b"Content-Type: application/json\r\n\r\n"
    cases = {
        # Content-Length beyond the body, the client waiting: the body never completes.
        "longer, JSON": (_post("/v1/predict", len(PREDICT) + 100) + json_head + PREDICT, 408),
        "longer, NPY": (_post("/v1/predict/batch", len(body) + 100) + npy_head + body, 408),
        # Content-Length short of the body: the NPY header promises more than the app gets, and
        # the rest is no HTTP request; uvicorn's parser may answer that first (plain text).
        "shorter, NPY": (_post("/v1/predict/batch", len(body) - 1000) + npy_head + body, 400),
        "chunked beyond the limit, NPY": (
            _post("/v1/predict/batch", chunked=True) + npy_head + _chunks(npy(1000)),
            413,
        ),
        "chunked beyond the limit, JSON": (
            _post("/v1/predict/batch", chunked=True) + json_head + _chunks(b" " * 600_000 + PREDICT),
            413,
        ),
        "chunked, NPY longer than its header": (
            _post("/v1/predict/batch", chunked=True) + npy_head + _chunks(body + b"\0" * 300),
            400,
        ),
    }
    with serving(tmp_path, body_timeout_s="1", max_body_bytes="500000") as srv:
        for name, (request, expected) in cases.items():
            exchange = Exchange(srv.port, request, wait_close=expected == 408)
            record("lying lengths, chunked beyond the limit (real server)", exchange.status)
            assert exchange.status == expected, (name, exchange.head, exchange.body[:300])
            if exchange.header("content-type") != "text/plain; charset=utf-8" or name != "shorter, NPY":
                assert exchange.problem()["status"] == expected
            if expected == 408:  # closed at once, the partial body dropped
                assert exchange.header("connection") == "close"
                assert exchange.closed is not None and exchange.closed < 1 + 3
        assert httpx.post(srv.base + "/v1/predict", content=PREDICT, headers=JSON).status_code == 200
        assert _gauge(srv, "atgp_memory_budget_in_use_bytes") == 0


@pytest.mark.slow
def test_a_client_that_hangs_up_while_queued_frees_its_place(tmp_path: Path) -> None:
    body = npy(20_000)  # ~82 MiB estimated as NPZ: the budget holds one
    with serving(tmp_path, delay_s=2, memory_budget_mb="100", queue_timeout_s="20") as srv:
        first: list[int] = []
        holder = threading.Thread(
            target=lambda: first.append(
                httpx.post(
                    srv.base + "/v1/predict/batch",
                    content=body,
                    headers={**NPY, "accept": "application/x-npz"},
                    timeout=30,
                ).status_code
            )
        )
        holder.start()
        _until(lambda: _gauge(srv, "atgp_memory_budget_in_use_bytes") > 0, 10, "the first batch admitted")
        sock = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
        sock.sendall(
            _post("/v1/predict/batch", len(body))
            + b"Accept: application/x-npz\r\nContent-Type: application/x-npy\r\n\r\n"
            + body[:100_000]
        )
        _until(lambda: _gauge(srv, "atgp_admission_queue_length") == 1, 10, "the second queued")
        sock.close()
        _until(lambda: _gauge(srv, "atgp_admission_queue_length") == 0, 2, "its place given up")
        assert _gauge(srv, "atgp_requests_refused_total", reason="client_gone") == 1
        holder.join(30)
        assert first == [200]
        _until(lambda: _gauge(srv, "atgp_memory_budget_in_use_bytes") == 0, 5, "the budget free")


@pytest.mark.slow
def test_sigterm_lets_admitted_batches_finish_and_refuses_new_work(tmp_path: Path) -> None:
    body = npy(1_000)
    with serving(tmp_path, delay_s=2, drain_timeout_s="20") as srv:
        answers: list[int] = []

        def batch() -> None:
            r = httpx.post(srv.base + "/v1/predict/batch", content=body, headers=NPY, timeout=30)
            answers.append(r.status_code if r.json().get("summary", {}).get("n") == 1000 else -1)

        threads = [threading.Thread(target=batch) for _ in range(4)]
        for thread in threads:
            thread.start()
        _until(lambda: _gauge(srv, "atgp_memory_budget_in_use_bytes") > 0, 10, "batches admitted")
        time.sleep(0.3)  # all four in the thread pool
        assert srv.proc is not None
        srv.proc.send_signal(signal.SIGTERM)
        _until(lambda: httpx.get(srv.base + "/v2/health/ready").status_code == 503, 2, "readiness 503")
        refused = httpx.post(srv.base + "/v1/predict", content=PREDICT, headers=JSON)
        assert refused.status_code == 503 and refused.headers["connection"] == "close"
        assert refused.json()["type"].endswith(":shutting-down") and refused.headers["retry-after"] == "1"
        for thread in threads:
            thread.join(30)
        assert answers == [200] * 4
        srv.proc.wait(20)
        drained = [e for e in srv.log_entries() if e.get("msg") == "draining"]
        assert drained and drained[0]["in_flight"] >= 4
        assert not [e for e in srv.log_entries() if e.get("level") == "error"], srv.log_text()


@pytest.mark.slow
def test_sigterm_drains_grpc_calls_as_it_does_requests(tmp_path: Path) -> None:
    port = free_port()
    dh = np.broadcast_to(SPEC_STUDY.nominal_dh(), (2, 10, 15)).astype("<f8")
    tensor = pb.ModelInferRequest.InferInputTensor(name="dh", datatype="FP64", shape=[2, 10, 15])
    request = pb.ModelInferRequest(model_name="ur5-atgp", inputs=[tensor], raw_input_contents=[dh.tobytes()])
    with serving(tmp_path, delay_s=2, drain_timeout_s="20", grpc_port=str(port)) as srv:
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        stub = GRPCInferenceServiceStub(channel)
        assert stub.ServerReady(pb.ServerReadyRequest(), timeout=10).ready
        answers: list[str] = []

        def infer() -> None:
            response = stub.ModelInfer(request, timeout=30)
            answers.append("ok" if list(response.outputs[0].shape) == [2, 10, 3] else "wrong")

        threads = [threading.Thread(target=infer) for _ in range(2)]
        for thread in threads:
            thread.start()
        time.sleep(0.8)  # both in the thread pool, scoring
        assert srv.proc is not None
        srv.proc.send_signal(signal.SIGTERM)
        _until(lambda: not stub.ServerReady(pb.ServerReadyRequest(), timeout=5).ready, 2, "gRPC readiness false")
        with pytest.raises(grpc.RpcError) as refused:
            stub.ModelInfer(request, timeout=10)
        assert refused.value.code() == grpc.StatusCode.UNAVAILABLE and "shutting down" in refused.value.details()
        for thread in threads:
            thread.join(30)
        assert answers == ["ok", "ok"]
        srv.proc.wait(20)
        channel.close()
        drained = [e for e in srv.log_entries() if e.get("msg") == "draining"]
        assert drained and drained[0]["in_flight"] >= 2
