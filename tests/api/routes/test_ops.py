"""/metrics and /admin/reload: counters after requests, reload success and failure, the token."""

from __future__ import annotations

import dataclasses
import threading
from typing import Any

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from app.scoring import ServedModel

from .. import fake
from ..conftest import MakeClient
from ..helpers import ADMIN_TOKEN, TestClient, assert_problem, nominal, perturbed

AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def samples(client: TestClient) -> dict[tuple[str, frozenset[tuple[str, str]]], float]:
    response = client.get("/metrics")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in text_string_to_metric_families(response.text)
        for s in family.samples
    }


def value(metrics: dict[tuple[str, frozenset[tuple[str, str]]], float], metric: str, **labels: str) -> float:
    return metrics.get((metric, frozenset(labels.items())), 0.0)


def versions(*outcomes: str | Exception, other: list[str | Exception] | None = None) -> fake.Source:
    """A source serving the given versions of the default model in turn (an exception: that
    load fails), and of the other model (another study) those of ``other``, if given."""
    queues: dict[str, list[str | Exception]] = {fake.NAME: list(outcomes), fake.OTHER: list(other or [])}

    def load(name: str, version: str | None) -> ServedModel:
        outcome = queues[name].pop(0)
        if isinstance(outcome, Exception):
            raise outcome
        return fake.served_model(outcome) if name == fake.NAME else fake.other_model(outcome)

    return fake.Source(load, [fake.NAME] if other is None else [fake.NAME, fake.OTHER])


def test_metrics_count_requests_trajectories_and_the_model(
    client: TestClient, served_model: ServedModel
) -> None:
    for _ in range(3):
        client.post("/v1/predict", json={"dh": nominal()})
    client.post("/v1/predict/batch", json={"dh": perturbed(5).tolist()})
    client.post("/v1/predict", json={"dh": []})
    client.get("/v2/models/other")
    client.get("/no/such/route")
    metrics = samples(client)
    route = {"route": "/v1/predict", "method": "POST"}
    assert value(metrics, "atgp_http_requests_total", **route, status="200") == 3
    assert value(metrics, "atgp_http_requests_total", **route, status="422") == 1
    assert value(metrics, "atgp_http_request_duration_seconds_count", **route, status="200") == 3
    assert value(metrics, "atgp_http_request_duration_seconds_sum", **route, status="200") > 0
    assert (
        value(metrics, "atgp_http_requests_total", route="/v2/models/{name}", method="GET", status="404") == 1
    )
    assert value(metrics, "atgp_http_requests_total", route="<unmatched>", method="GET", status="404") == 1
    assert value(metrics, "atgp_trajectories_scored_total") == 8
    assert value(metrics, "atgp_model_info", name=served_model.name, version=served_model.version) == 1
    assert value(metrics, "atgp_model_ready") == 1
    assert value(metrics, "atgp_model_reloads_total", trigger="startup", result="success") == 1


def test_each_app_has_its_own_registry(make_client: MakeClient) -> None:
    with make_client() as first, make_client() as second:
        first.post("/v1/predict", json={"dh": nominal()})
        assert value(samples(second), "atgp_trajectories_scored_total") == 0
        assert value(samples(first), "atgp_trajectories_scored_total") == 1


def test_reload_swaps_the_version(make_client: MakeClient) -> None:
    with make_client(source=versions("v1", "v2")) as client:
        assert client.get("/v1/model").json()["version"] == "v1"
        response = client.post("/admin/reload", headers=AUTH)
        assert response.status_code == 200
        assert response.json() == {
            "ok": True,
            "model": {"name": "ur5-atgp", "version": "v2"},
            "previous": {"name": "ur5-atgp", "version": "v1"},
            "models": [{"name": "ur5-atgp", "version": "v2", "state": "READY", "reason": ""}],
            "workers": {"generation": 1, "workers": 1, "switched": 1, "failed": [], "late": []},
        }
        assert client.post("/v1/predict", json={"dh": nominal()}).json()["model"]["version"] == "v2"
        assert client.get("/v2/health/ready").json()["last_reload"]["trigger"] == "http"
        metrics = samples(client)
        assert value(metrics, "atgp_model_info", name="ur5-atgp", version="v2") == 1
        assert value(metrics, "atgp_model_reloads_total", trigger="http", result="success") == 1


def test_a_failed_reload_keeps_the_old_model(make_client: MakeClient) -> None:
    with make_client(source=versions("v1", RuntimeError("bundle is corrupt"))) as client:
        response = client.post("/admin/reload", headers=AUTH)
        body = assert_problem(response, 503)
        assert "bundle is corrupt" in body["detail"] and "v1" in body["detail"]
        assert client.post("/v1/predict", json={"dh": nominal()}).json()["model"]["version"] == "v1"
        ready = client.get("/v2/health/ready")
        assert ready.status_code == 200
        assert ready.json()["ready"] is True and ready.json()["model"]["version"] == "v1"
        assert ready.json()["last_reload"]["ok"] is False
        assert ready.json()["last_reload"]["error"] == "ur5-atgp: RuntimeError: bundle is corrupt"
        assert value(samples(client), "atgp_model_reloads_total", trigger="http", result="failure") == 1


def test_reload_after_a_failed_start_makes_the_app_ready(make_client: MakeClient) -> None:
    with make_client(source=versions(RuntimeError("empty store"), "v1")) as client:
        assert client.get("/v2/health/ready").status_code == 503
        assert client.post("/admin/reload", headers=AUTH).json()["previous"] is None
        assert client.get("/v2/health/ready").status_code == 200


@pytest.mark.parametrize(
    ("headers", "status"),
    [
        ({}, 401),
        ({"Authorization": ADMIN_TOKEN}, 401),
        ({"Authorization": "Basic dXNlcjpwYXNz"}, 401),
        ({"Authorization": "Bearer "}, 401),
        ({"Authorization": "Bearer wrong"}, 403),
        ({"Authorization": f"Bearer {ADMIN_TOKEN}x"}, 403),
    ],
)
def test_reload_requires_the_token(client: TestClient, headers: dict[str, str], status: int) -> None:
    response = client.post("/admin/reload", headers=headers)
    assert_problem(response, status)
    if status == 401:
        assert response.headers["www-authenticate"].startswith("Bearer")


def test_no_token_no_admin_route(make_client: MakeClient) -> None:
    with make_client(admin_token=None) as client:
        assert_problem(client.post("/admin/reload", headers=AUTH), 404)


class _Gate:
    """A surrogate that holds a batch mid-prediction until released."""

    def __init__(self, surrogate: Any) -> None:
        self.surrogate = surrogate
        self.entered = threading.Event()
        self.release = threading.Event()

    def predict(self, dh: Any, return_std: bool = False) -> Any:
        if len(dh) > 1:
            self.entered.set()
            assert self.release.wait(10)
        return self.surrogate.predict(dh, return_std=return_std)

    def out_of_domain(self, dh: Any) -> Any:
        return self.surrogate.out_of_domain(dh)

    def fallback(self, dh: Any) -> Any:
        return self.surrogate.fallback(dh)


def test_in_flight_requests_finish_with_the_model_they_started_with(
    make_client: MakeClient, served_model: ServedModel
) -> None:
    gate = _Gate(served_model.surrogate)
    loads = iter([dataclasses.replace(served_model, version="old", surrogate=gate), served_model])
    with make_client(source=fake.Source(lambda name, _: next(loads))) as client:
        result: dict[str, Any] = {}
        batch = threading.Thread(
            target=lambda: result.update(
                client.post("/v1/predict/batch", json={"dh": perturbed(3).tolist()}).json()
            )
        )
        batch.start()
        assert gate.entered.wait(10)
        assert client.post("/admin/reload", headers=AUTH).status_code == 200  # while the batch is in flight
        assert (
            client.post("/v1/predict", json={"dh": nominal()}).json()["model"]["version"]
            == served_model.version
        )
        gate.release.set()
        batch.join(10)
        assert result["model"]["version"] == "old"
        assert np.shape(result["mean_mm"]) == (3, 10, 3)


def test_a_reload_that_fails_for_one_model_leaves_the_others_swapped_in(make_client: MakeClient) -> None:
    source = versions("v1", "v2", other=["o1", RuntimeError("sha256 mismatch in regressors.joblib")])
    with make_client(source=source) as client:
        response = client.post("/admin/reload", headers=AUTH)
        body = assert_problem(response, 503)
        assert "ur10e-place: RuntimeError: sha256 mismatch" in body["detail"]
        assert "ur5-atgp v2" in body["detail"] and "ur10e-place o1" in body["detail"]  # what serves
        assert client.get("/v1/model").json()["version"] == "v2"  # the other model swapped in
        assert client.get(f"/v1/models/{fake.OTHER}").json()["version"] == "o1"  # the old one kept
        index = {e["name"]: e for e in client.post("/v2/repository/index").json()}
        assert index[fake.NAME] == {"name": fake.NAME, "version": "v2", "state": "READY", "reason": ""}
        assert index[fake.OTHER]["state"] == "READY" and index[fake.OTHER]["version"] == "o1"
        assert "reload failed, still serving" in index[fake.OTHER]["reason"]
        metrics = samples(client)
        assert value(metrics, "atgp_model_info", name=fake.NAME, version="v2") == 1
        assert value(metrics, "atgp_model_info", name=fake.NAME, version="v1") == 0
        assert value(metrics, "atgp_model_info", name=fake.OTHER, version="o1") == 1


def test_a_model_that_never_loaded_is_unavailable_and_the_rest_serve(make_client: MakeClient) -> None:
    with make_client(source=versions("v1", other=[RuntimeError("no latest pointer")])) as client:
        assert client.get("/v2/health/ready").status_code == 200  # the default serves
        assert client.post("/v1/predict", json={"dh": nominal()}).status_code == 200
        problem = assert_problem(client.get(f"/v1/models/{fake.OTHER}/schema"), 503)
        assert "no latest pointer" in problem["detail"]
        (entry,) = [e for e in client.post("/v2/repository/index").json() if e["name"] == fake.OTHER]
        assert entry["state"] == "UNAVAILABLE" and "no latest pointer" in entry["reason"]
        assert [e["name"] for e in client.post("/v2/repository/index", json={"ready": True}).json()] == [
            fake.NAME
        ]
