"""The app factory and lifespan: loading at startup, failing to, SIGHUP, request ids, 404/405/500."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import os
import signal
from typing import Any

import numpy as np
import pytest

from app.api.main import _on_sighup, create_app
from app.api.settings import Settings
from app.bundles.store import BundleNotFound
from app.scoring import ServedModel

from . import fake
from .conftest import MakeClient
from .helpers import TestClient, assert_problem, nominal


def test_create_app_reads_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Any) -> None:
    monkeypatch.setenv("ATGP_STORE", str(tmp_path))
    monkeypatch.setenv("ATGP_TOLERANCE_MM", "2.5")
    with TestClient(create_app(source=fake.load())) as client:
        manifest = client.get("/v1/model").json()
        assert manifest["version"].startswith("fake-") and manifest["tolerance_mm"] == 2.5


def test_the_store_source_on_an_empty_store_leaves_the_app_live_not_ready(tmp_path: Any) -> None:
    with TestClient(create_app(Settings(store=tmp_path))) as client:
        assert client.get("/v2/health/live").status_code == 200
        ready = client.get("/v2/health/ready")
        assert ready.status_code == 503 and ready.json()["reason"]
        assert_problem(client.post("/v1/predict", json={"dh": nominal()}), 503)


def test_a_store_error_at_startup_is_the_reason(make_client: MakeClient) -> None:
    def load(name: str, version: str | None) -> ServedModel:
        raise BundleNotFound("no bundle named 'ur5' in model_store")

    with make_client(source=fake.Source(load)) as client:
        reason = client.get("/v2/health/ready").json()["reason"]
        assert reason == "model not ready: BundleNotFound: no bundle named 'ur5' in model_store"


@pytest.mark.parametrize(
    "broken",
    [
        {"tolerance_mm": 0.0},
        {"tolerance_mm": float("nan")},
        {"nominal_mm": np.zeros((9, 3))},
        {"surrogate": object()},
    ],
)
def test_a_model_that_cannot_serve_is_not_ready(
    make_client: MakeClient, served_model: ServedModel, broken: Any
) -> None:
    with make_client(source=fake.serving(dataclasses.replace(served_model, **broken))) as client:
        assert client.get("/v2/health/ready").status_code == 503


def test_unknown_routes_and_methods_are_problems(client: TestClient) -> None:
    assert_problem(client.get("/nope"), 404)
    assert_problem(client.get("/v1/predict/nope"), 404)
    response = client.get("/v1/predict")
    assert_problem(response, 405)
    assert response.headers["allow"] == "POST"
    assert_problem(client.put("/v1/schema"), 405)


def test_request_ids_are_echoed_or_made(client: TestClient) -> None:
    given = client.get("/v1/schema", headers={"X-Request-ID": "trace-42.a"})
    assert given.headers["x-request-id"] == "trace-42.a"
    made = client.get("/v1/schema", headers={"X-Request-ID": "bad id\twith spaces"})
    assert len(made.headers["x-request-id"]) == 32 and made.headers["x-request-id"] != "bad id\twith spaces"
    assert len(client.get("/nope").headers.get_list("x-request-id")) == 1


class _Exploding:
    """Scores the nominal trajectory (so it loads), raises on anything else: a bug."""

    def __init__(self, surrogate: Any) -> None:
        self.surrogate = surrogate

    def predict(self, dh: Any, return_std: bool = False) -> Any:
        if len(dh) != 1 or not np.allclose(dh[0], nominal()):
            raise ZeroDivisionError("a bug")
        return self.surrogate.predict(dh, return_std=return_std)

    def out_of_domain(self, dh: Any) -> Any:
        return self.surrogate.out_of_domain(dh)

    def fallback(self, dh: Any) -> Any:
        return self.surrogate.fallback(dh)


def test_a_bug_is_a_logged_500_problem_and_the_server_goes_on(
    settings: Settings, served_model: ServedModel, caplog: pytest.LogCaptureFixture
) -> None:
    model = dataclasses.replace(served_model, surrogate=_Exploding(served_model.surrogate))
    app = create_app(settings, fake.serving(model))
    with TestClient(app, raise_server_exceptions=False) as client:
        with caplog.at_level(logging.ERROR, logger="atgp.error"):
            response = client.post("/v1/predict/batch", json={"dh": [nominal(), nominal()]})
        body = assert_problem(response, 500)
        assert "a bug" not in response.text  # no internals leak
        assert response.headers["x-request-id"]
        (record,) = [r for r in caplog.records if r.name == "atgp.error"]
        assert record.exc_info is not None and record.exc_info[0] is ZeroDivisionError
        assert body["title"] == "Internal Server Error"
        assert client.post("/v1/predict", json={"dh": nominal()}).status_code == 200


def test_sighup_reloads_in_the_main_thread() -> None:
    reloads: list[str] = []

    async def reload() -> None:
        reloads.append("reloaded")

    async def main() -> None:
        remove = _on_sighup(reload)
        try:
            assert signal.getsignal(signal.SIGHUP) not in (
                signal.SIG_DFL,
                None,
            )  # else SIGHUP would kill pytest
            os.kill(os.getpid(), signal.SIGHUP)
            for _ in range(100):
                await asyncio.sleep(0.01)
                if reloads:
                    break
        finally:
            remove()

    asyncio.run(main())
    assert reloads == ["reloaded"]
    assert signal.getsignal(signal.SIGHUP) == signal.SIG_DFL


def test_sighup_is_skipped_off_the_main_thread(client: TestClient) -> None:
    """TestClient runs the lifespan in a worker thread: no handler, and no crash."""
    assert client.get("/v2/health/ready").status_code == 200
