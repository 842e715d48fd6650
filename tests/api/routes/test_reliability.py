"""/v1/reliability and /v1/models/{name}/reliability: the CLI's document, the limits, errors,
and the work off the event loop."""

from __future__ import annotations

import dataclasses
import threading
from typing import Any

import pytest

from app.analysis.reliability import reliability
from app.api.routes import reliability as route
from app.domain.study import SPEC_STUDY, Study
from app.scoring import ServedModel

from .. import fake
from ..conftest import MakeClient
from ..helpers import TestClient, assert_problem, bearer, write_keys

OPTIONS = {"tolerance_mm": [1.35, 2.4], "samples": 20_000, "method": "auto", "sensitivity": True, "seed": 3}


def without_seconds(doc: dict[str, Any]) -> dict[str, Any]:
    return {**doc, "details": {k: v for k, v in doc["details"].items() if k != "seconds"}}


@pytest.mark.parametrize("path", ["/v1/reliability", "/v1/models/ur5-atgp/reliability"])
def test_the_document_of_atgp_reliability(client: TestClient, served_model: ServedModel, path: str) -> None:
    response = client.post(path, json=OPTIONS)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/json"
    doc = response.json()
    assert list(doc) == ["model", "study", "curve", "sensitivity", "details"]
    route.ReliabilityDocument.model_validate(doc)  # as documented in the OpenAPI schema
    assert [p["method"] for p in doc["curve"]] == ["mc", "is"]
    expected = reliability(served_model, [1.35, 2.4], 20_000, "auto", True, 3)
    assert without_seconds(doc) == without_seconds(expected)


def test_unknown_model_is_404(client: TestClient) -> None:
    body = assert_problem(client.post("/v1/models/other/reliability", json=OPTIONS), 404, ["path", "name"])
    assert "ur5-atgp" in body["detail"]


@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({"tolerance_mm": [0]}, ["body", "tolerance_mm", 0]),
        ({"tolerance_mm": [1.0, -2.0]}, ["body", "tolerance_mm", 1]),
        ({"tolerance_mm": []}, ["body", "tolerance_mm"]),
        ({"tolerance_mm": [2e6]}, ["body", "tolerance_mm", 0]),
        ({"samples": 0}, ["body", "samples"]),
        ({"samples": 50_001}, ["body", "samples"]),  # over ATGP_RELIABILITY_MAX_SAMPLES
        ({"samples": 100, "max_seconds": 31}, ["body", "max_seconds"]),  # over ATGP_RELIABILITY_MAX_SECONDS
        ({"max_seconds": 0}, ["body", "max_seconds"]),
        ({"method": "quasi"}, ["body", "method"]),
        ({"seed": -1}, ["body", "seed"]),
        ({"sensitivity": "yes please"}, ["body", "sensitivity"]),
        ({"samples": 100, "bogus": 1}, ["body", "bogus"]),
        ({"seed": False}, ["body", "seed"]),  # JSON's own types only
        ({"samples": "100"}, ["body", "samples"]),
    ],
)
def test_bad_options_are_422(make_client: MakeClient, body: dict[str, Any], loc: list[Any]) -> None:
    with make_client(reliability_max_samples=50_000, reliability_max_seconds=30) as client:
        assert_problem(client.post("/v1/reliability", json=body), 422, loc)


def test_non_finite_tolerance_and_bad_bodies(client: TestClient) -> None:
    for text in ('{"tolerance_mm": [NaN]}', '{"tolerance_mm": [Infinity]}'):
        response = client.post("/v1/reliability", content=text, headers={"Content-Type": "application/json"})
        assert response.status_code in (400, 422), response.text
        assert_problem(response, response.status_code)
    assert_problem(client.post("/v1/reliability", content=b"{", headers={"Content-Type": "application/json"}), 400)
    assert_problem(client.post("/v1/reliability", content=b"x", headers={"Content-Type": "text/plain"}), 415)


@pytest.mark.parametrize(
    "headers",
    [{}, {"Content-Type": "text/plain"}, {"Content-Type": "application/x-www-form-urlencoded"}],
)
def test_an_empty_body_of_another_type_starts_nothing(client: TestClient, headers: dict[str, str]) -> None:
    """What a web page's cross-site form post or plain fetch sends: refused before any work."""
    response = client.post("/v1/reliability", content=b"", headers=headers)
    assert_problem(response, 415, ["header", "content-type"])


def test_empty_body_means_the_defaults_and_the_time_limit_holds(make_client: MakeClient) -> None:
    """An empty JSON body: every default (10^6 samples, auto, 25 tolerances): far more than 0.3 s
    of work."""
    with make_client(reliability_max_seconds=0.3) as client:
        body = assert_problem(client.post("/v1/reliability", headers={"Content-Type": "application/json"}), 504)
        assert body["type"].endswith(":work-timeout") and "within 0.3 s" in body["detail"]
        assert client.get("/v2/health/ready").status_code == 200  # and the worker stays healthy


def test_a_study_without_uncertainty_has_no_sensitivity(make_client: MakeClient, served_model: ServedModel) -> None:
    fixed = Study.from_dict({**SPEC_STUDY.to_dict(), "name": "fixed", "uncertainty": {}})
    model = dataclasses.replace(served_model, study=fixed)
    with make_client(source=fake.serving(model)) as client:
        body = {"tolerance_mm": [1.0], "samples": 100, "sensitivity": True}
        problem = assert_problem(client.post("/v1/reliability", json=body), 422, ["body", "sensitivity"])
        assert "no uncertain column" in problem["detail"]
        assert assert_problem(client.post("/v1/reliability", json={**body, "sensitivity": False, "method": "is"}), 422)


def hold_one_analysis(monkeypatch: pytest.MonkeyPatch) -> tuple[threading.Event, threading.Event]:
    """Make the next analyses wait for ``release`` after setting ``started``."""
    started, release = threading.Event(), threading.Event()
    real = route.reliability

    def held(*args: Any, **kwargs: Any) -> dict[str, Any]:
        started.set()
        assert release.wait(30)
        return real(*args, **kwargs)

    monkeypatch.setattr(route, "reliability", held)
    return started, release


def test_runs_off_the_event_loop_and_one_at_a_time(client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    """While an analysis runs, the service answers other requests; a second analysis gets 429."""
    started, release = hold_one_analysis(monkeypatch)
    result: dict[str, Any] = {}
    worker = threading.Thread(target=lambda: result.update(r=client.post("/v1/reliability", json={**OPTIONS, "samples": 1000})))
    worker.start()
    try:
        assert started.wait(30)
        assert client.get("/v2/health/live").status_code == 200  # the event loop is free
        busy = assert_problem(client.post("/v1/reliability", json=OPTIONS), 429)
        assert "ATGP_RELIABILITY_CONCURRENCY" in busy["detail"]
    finally:
        release.set()
        worker.join(60)
    assert result["r"].status_code == 200
    assert client.post("/v1/reliability", json={**OPTIONS, "samples": 1000}).status_code == 200  # free again


def test_an_analysis_holds_its_share_of_the_memory_budget(make_client: MakeClient, monkeypatch: pytest.MonkeyPatch) -> None:
    """An analysis reserves ANALYSIS_BYTES: over the whole budget it is a 413 at once, and while
    one runs in a budget too small for two, the next waits in the queue and gets 503."""
    with make_client(memory_budget_mb=64) as client:
        problem = assert_problem(client.post("/v1/reliability", json=OPTIONS), 413)
        assert "a reliability analysis" in problem["detail"]
    started, release = hold_one_analysis(monkeypatch)
    with make_client(memory_budget_mb=200, queue_timeout_s=0.5, reliability_concurrency=2) as client:
        result: dict[str, Any] = {}
        small = {**OPTIONS, "samples": 1000}
        worker = threading.Thread(target=lambda: result.update(r=client.post("/v1/reliability", json=small)))
        worker.start()
        try:
            assert started.wait(30)
            busy = client.post("/v1/reliability", json=small)
            assert_problem(busy, 503)
            assert "Retry-After" in busy.headers
        finally:
            release.set()
            worker.join(60)
        assert result["r"].status_code == 200
        assert client.post("/v1/reliability", json=small).status_code == 200  # its share was given back


def test_a_named_model_of_another_study(client: TestClient, other_model: ServedModel) -> None:
    response = client.post(f"/v1/models/{other_model.name}/reliability", json={"tolerance_mm": [2.0], "samples": 500})
    assert response.status_code == 200, response.text
    doc = response.json()
    assert doc["model"] == {"name": other_model.name, "version": other_model.version}
    assert doc["study"] == "ur10e-place" and len(doc["details"]["nominal_mm"]) == 8


def test_one_key_runs_at_most_its_share_of_the_analyses(
    make_client: MakeClient, monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    """Two analyses at a time, half each key's: mes's second waits its turn (429), while
    scada's runs beside mes's first."""
    keys = write_keys(tmp_path / "keys.json", {"mes": ["analyze"], "scada": ["analyze"]})
    running, release = threading.Semaphore(0), threading.Event()
    real = route.reliability

    def held(*args: Any, **kwargs: Any) -> dict[str, Any]:
        running.release()
        assert release.wait(30)
        return real(*args, **kwargs)

    monkeypatch.setattr(route, "reliability", held)
    small = {**OPTIONS, "samples": 1000}
    settings = {"reliability_concurrency": 2, "client_share": 0.5, "api_keys_file": tmp_path / "keys.json"}
    with make_client(**settings) as client:
        results: dict[str, Any] = {}

        def post(name: str) -> None:
            results[name] = client.post("/v1/reliability", json=small, headers=bearer(keys[name]))

        threads = [threading.Thread(target=post, args=(name,)) for name in ("mes", "scada")]
        try:
            threads[0].start()
            assert running.acquire(timeout=30)
            busy = client.post("/v1/reliability", json=small, headers=bearer(keys["mes"]))
            problem = assert_problem(busy, 429)
            assert "'mes'" in problem["detail"] and "ATGP_CLIENT_SHARE" in problem["detail"]
            assert busy.headers["Retry-After"] == "5"
            threads[1].start()
            assert running.acquire(timeout=30)  # both analyses run at once
        finally:
            release.set()
            for thread in threads:
                thread.join(60)
        assert results["mes"].status_code == 200 and results["scada"].status_code == 200


def test_options_past_the_limits_are_422_from_the_worker_thread(make_client: MakeClient) -> None:
    """The analysis's own checks run in its thread: their 422 reaches the client as it is."""
    with make_client(reliability_max_samples=2000, reliability_max_seconds=10) as client:
        body = assert_problem(client.post("/v1/reliability", json={"samples": 5000}), 422, ["body", "samples"])
        assert "ATGP_RELIABILITY_MAX_SAMPLES" in body["detail"]
        assert_problem(client.post("/v1/reliability", json={"samples": 1000, "max_seconds": 11.0}), 422, ["body", "max_seconds"])
