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
