"""The OpenAPI document: complete, valid references, an example for every body."""

from __future__ import annotations

from typing import Any

import pytest

from .helpers import TestClient


@pytest.fixture
def spec(client: TestClient) -> dict[str, Any]:
    response = client.get("/openapi.json")
    assert response.status_code == 200
    document: dict[str, Any] = response.json()
    return document


def _resolve(spec: dict[str, Any], schema: dict[str, Any]) -> list[dict[str, Any]]:
    """The component schemas a (possibly anyOf) schema refers to."""
    if "$ref" in schema:
        return [spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]]
    if "anyOf" in schema:
        return [s for option in schema["anyOf"] for s in _resolve(spec, option)]
    return [schema]


def _operations(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [(path, method, op) for path, ops in spec["paths"].items() for method, op in ops.items()]


def test_every_route_is_documented(spec: dict[str, Any]) -> None:
    documented = {(path, method) for path, method, _ in _operations(spec)}
    for path, method in [
        ("/v1/predict", "post"),
        ("/v1/predict/batch", "post"),
        ("/v1/model", "get"),
        ("/v1/schema", "get"),
        ("/v2/health/live", "get"),
        ("/v2/health/ready", "get"),
        ("/v2", "get"),
        ("/v2/models/{name}", "get"),
        ("/v2/models/{name}/ready", "get"),
        ("/v2/models/{name}/infer", "post"),
        ("/v2/models/{name}/versions/{version}/infer", "post"),
    ]:
        assert (path, method) in documented
    assert "/metrics" not in spec["paths"]


def test_every_reference_resolves(spec: dict[str, Any]) -> None:
    def walk(node: Any) -> None:
        if isinstance(node, dict):
            if "$ref" in node:
                name = node["$ref"].rsplit("/", 1)[1]
                assert (
                    node["$ref"].startswith("#/components/schemas/") and name in spec["components"]["schemas"]
                )
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(spec)
    assert "HTTPValidationError" not in spec["components"]["schemas"]


def test_every_body_has_an_example(spec: dict[str, Any]) -> None:
    for path, method, op in _operations(spec):
        if "requestBody" in op:
            json_body = op["requestBody"]["content"]["application/json"]
            assert "example" in json_body or "examples" in json_body, (path, method)
        for status, response in op["responses"].items():
            content = response.get("content", {})
            for media, body in content.items():
                if "schema" not in body or body["schema"].get("format") == "binary":
                    continue
                for schema in _resolve(spec, body["schema"]):
                    assert "examples" in schema or "example" in body, (path, method, status, media)


def test_the_path_parameters_are_declared(spec: dict[str, Any]) -> None:
    for path, method, op in _operations(spec):
        declared = {p["name"] for p in op.get("parameters", []) if p["in"] == "path"}
        wanted = {part[1:-1] for part in path.split("/") if part.startswith("{")}
        assert declared == wanted, (path, method)


def test_npy_bodies_are_documented(spec: dict[str, Any]) -> None:
    batch = spec["paths"]["/v1/predict/batch"]["post"]
    assert batch["requestBody"]["content"]["application/x-npy"]["schema"]["format"] == "binary"
    assert "application/x-npz" in batch["responses"]["200"]["content"]
    assert "x-npz" in batch["description"] and "header" in batch["description"]


def test_errors_are_documented_as_problems(spec: dict[str, Any]) -> None:
    predict = spec["paths"]["/v1/predict"]["post"]["responses"]
    for status in ("400", "413", "415", "422", "503"):
        assert predict[status]["content"]["application/problem+json"]["schema"] == {
            "$ref": "#/components/schemas/Problem"
        }


def test_docs_page(client: TestClient) -> None:
    response = client.get("/docs")
    assert response.status_code == 200 and "swagger" in response.text.lower()
