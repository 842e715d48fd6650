"""Work limits: blocking work off the loop with a deadline, a 504 beyond it, the budget held
until the abandoned thread ends, cooperative cancellation, and a worker that stays healthy."""

from __future__ import annotations

import threading
import time
from typing import Any

from fastapi import Request
from fastapi.responses import JSONResponse

from app.api import limits
from app.api.main import create_app
from app.api.settings import Settings

from . import fake
from .helpers import TestClient, assert_problem, nominal, perturbed


def _until(condition: Any, seconds: float = 5) -> bool:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_a_batch_over_the_work_limit_is_504_and_the_service_carries_on(tmp_path: Any) -> None:
    model = fake.served_model(delay_s=1.0)
    app = create_app(Settings(store=tmp_path, work_timeout_s=0.2), source=fake.serving(model))
    budget = app.state.guard.budget
    body = {"dh": perturbed(100).tolist()}  # > 64 KiB: admitted against the budget
    with TestClient(app) as client:
        started = time.monotonic()
        problem = assert_problem(client.post("/v1/predict/batch", json=body), 504)
        assert time.monotonic() - started < 0.9 and "ATGP_WORK_TIMEOUT_S" in problem["detail"]
        assert budget.in_use > 0  # the abandoned thread still runs: its memory is still held
        assert client.post("/v1/predict", json={"dh": nominal()}).status_code == 200
        assert client.get("/v2/health/ready").status_code == 200
        assert _until(lambda: budget.in_use == 0)  # ... until it ends
        oip = client.post("/v2/models/ur5-atgp/infer", json=_infer(perturbed(2).tolist()))
        assert oip.status_code == 504 and set(oip.json()) == {"error"}
        metrics = client.get("/metrics").text
        assert 'atgp_requests_refused_total{reason="work_timeout"} 2.0' in metrics


def _infer(dh: Any) -> dict[str, Any]:
    return {"inputs": [{"name": "dh", "shape": [len(dh), 10, 15], "datatype": "FP64", "data": dh}]}


def test_work_within_its_limit_is_answered(tmp_path: Any) -> None:
    model = fake.served_model(delay_s=0.05)
    app = create_app(Settings(store=tmp_path, work_timeout_s=5), source=fake.serving(model))
    with TestClient(app) as client:
        response = client.post("/v1/predict/batch", json={"dh": perturbed(3).tolist()})
        assert response.status_code == 200 and response.json()["summary"]["n"] == 3


def test_a_job_that_checks_in_stops_soon_after_its_deadline(tmp_path: Any) -> None:
    app = create_app(Settings(store=tmp_path), source=fake.serving(fake.served_model()))
    steps: list[int] = []
    stopped = threading.Event()

    def analysis(n: int) -> int:
        try:
            for step in range(n):
                limits.checkpoint()
                steps.append(step)
                time.sleep(0.01)
            return n
        except limits.WorkCancelled:
            stopped.set()
            raise

    async def route(request: Request) -> JSONResponse:
        n = int(request.query_params["n"])
        return JSONResponse({"done": await limits.run_blocking_for(request, 0.2, analysis, n)})

    app.router.add_route("/analysis", route, methods=["POST"])
    with TestClient(app) as client:
        assert client.post("/analysis?n=3").json() == {"done": 3}
        steps.clear()
        assert_problem(client.post("/analysis?n=1000"), 504)
        assert stopped.wait(2) and len(steps) < 100  # stopped at the first check after the deadline


class Counting(fake.FakeSurrogate):
    """Exact kinematics that counts its predict calls (one per chunk of an analysis)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def predict(self, dh: Any, return_std: bool = False) -> Any:
        self.calls += 1
        time.sleep(0.02)  # a chunk's worth of a real model's time
        return super().predict(dh, return_std)


def _hang_up(base: str, path: str, body: dict[str, Any]) -> None:
    """POST ``body`` and hang up before the answer (the client's read timeout)."""
    import httpx

    try:
        httpx.post(base + path, json=body, timeout=httpx.Timeout(5, read=0.4))
    except httpx.ReadTimeout:
        return
    raise AssertionError("the request was answered before the client hung up")


def test_a_client_that_hangs_up_stops_its_analysis_and_frees_its_share(tmp_path: Any) -> None:
    """A real server and a real client that goes away mid-analysis: the analysis stops at its
    next chunk, its 128 MiB of the budget are given back, and the refusal is counted."""
    import dataclasses

    from .test_docs import live

    surrogate = Counting()
    model = dataclasses.replace(fake.served_model(), surrogate=surrogate)
    app = create_app(Settings(store=tmp_path, reliability_max_seconds=60), source=fake.serving(model))
    budget = app.state.guard.budget
    options = {"tolerance_mm": [1.35], "samples": 1_000_000, "method": "mc"}  # 31 chunks of 32,768
    with live(app) as base:
        _hang_up(base, "/v1/reliability", options)
        assert _until(lambda: budget.in_use == 0, 10)  # the thread has ended, its share is back
        stopped_at = surrogate.calls
        time.sleep(0.5)
        assert surrogate.calls == stopped_at < 20  # it stopped, far short of the 31 chunks
        import httpx

        metrics = httpx.get(base + "/metrics").text
    assert 'atgp_requests_refused_total{reason="client_gone"} 1.0' in metrics
    assert 'atgp_http_requests_total{method="POST",route="/v1/reliability",status="499"} 1.0' in metrics


def test_a_client_that_hangs_up_on_a_batch_frees_its_share(tmp_path: Any) -> None:
    from .test_docs import live

    model = fake.served_model(delay_s=1.0)
    app = create_app(Settings(store=tmp_path, work_timeout_s=30), source=fake.serving(model))
    budget = app.state.guard.budget
    with live(app) as base:
        _hang_up(base, "/v1/predict/batch", {"dh": perturbed(100).tolist()})  # > 64 KiB: admitted
        assert budget.in_use > 0  # the batch's predict still sleeps
        assert _until(lambda: budget.in_use == 0, 5)
