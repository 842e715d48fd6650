"""The OpenAPI document: every route of every served model, its study's shapes and bounds as
JSON Schema keywords, valid references, an example for every body, rebuilt on reload."""

from __future__ import annotations

import json
from typing import Any

import jsonschema_rs
import numpy as np
import pytest

from app.domain.kinematics import COLUMNS
from app.domain.study import SPEC_STUDY
from app.scoring import outputs_of

from . import fake
from .conftest import MakeClient
from .helpers import TestClient

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance

VERSION = "fake-1"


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


def _validator(spec: dict[str, Any], schema: dict[str, Any]) -> Any:
    """A JSON Schema (2020-12) validator of ``schema`` with the document's components."""
    return jsonschema_rs.Draft202012Validator({**schema, "components": spec["components"]})


def _body_schema(spec: dict[str, Any], path: str, media: str = "application/json") -> dict[str, Any]:
    schema: dict[str, Any] = spec["paths"][path]["post"]["requestBody"]["content"][media]["schema"]
    return schema


def test_every_route_of_every_model_is_documented(spec: dict[str, Any]) -> None:
    documented = {(path, method) for path, method, _ in _operations(spec)}
    wanted = [
        ("/v1/predict", "post"),
        ("/v1/predict/batch", "post"),
        ("/v1/model", "get"),
        ("/v1/schema", "get"),
        ("/v1/models", "get"),
        ("/v2/health/live", "get"),
        ("/v2/health/ready", "get"),
        ("/v2", "get"),
        ("/v2/repository/index", "post"),
        ("/admin/reload", "post"),
        ("/v1/reliability", "post"),
    ]
    for name in (fake.NAME, fake.OTHER):
        wanted += [
            (f"/v1/models/{name}/reliability", "post"),
            (f"/v1/models/{name}", "get"),
            (f"/admin/models/{name}/manifest", "get"),
            (f"/v1/models/{name}/schema", "get"),
            (f"/v1/models/{name}/predict", "post"),
            (f"/v1/models/{name}/predict/batch", "post"),
        ]
        for prefix in (f"/v2/models/{name}", f"/v2/models/{name}/versions/{VERSION}"):
            wanted += [(prefix, "get"), (f"{prefix}/ready", "get"), (f"{prefix}/infer", "post")]
    assert sorted(documented) == sorted(wanted)
    assert not any("{" in path for path in spec["paths"])  # every path concrete
    op_ids = [op["operationId"] for _, _, op in _operations(spec)]
    assert len(op_ids) == len(set(op_ids))


def test_every_reference_resolves(spec: dict[str, Any]) -> None:
    def walk(node: Any) -> None:
        if isinstance(node, dict):
            if "$ref" in node:
                name = node["$ref"].rsplit("/", 1)[1]
                assert (
                    node["$ref"].startswith("#/components/schemas/") and name in spec["components"]["schemas"]
                ), node["$ref"]
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(spec)
    assert "HTTPValidationError" not in spec["components"]["schemas"]


def test_every_body_has_an_example_that_its_schema_accepts(spec: dict[str, Any]) -> None:
    for path, method, op in _operations(spec):
        if "requestBody" in op:
            json_body = op["requestBody"]["content"]["application/json"]
            (schema,) = _resolve(spec, json_body["schema"])
            examples = [json_body["example"]] if "example" in json_body else schema.get("examples", [])
            assert examples, (path, method)
            for example in examples:
                assert _validator(spec, json_body["schema"]).is_valid(example), (path, method)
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
        assert declared == set(), (path, method)  # names and versions are written into the paths


def test_the_study_s_shape_and_bounds_are_keywords(spec: dict[str, Any]) -> None:
    schemas = spec["components"]["schemas"]
    trajectory = schemas[f"PredictRequest_{fake.NAME}"]["properties"]["dh"]
    assert (trajectory["minItems"], trajectory["maxItems"]) == (10, 10)
    row = trajectory["items"]
    assert (row["minItems"], row["maxItems"], row["items"]) == (15, 15, False)
    columns = {c["title"]: c for c in row["prefixItems"]}
    assert list(columns) == list(COLUMNS)
    assert columns["theta1"] | {"description": ""} == {
        "type": "number", "title": "theta1", "minimum": -360.0, "maximum": 360.0, "description": ""
    }  # fmt: skip
    assert (columns["a2"]["exclusiveMinimum"], columns["a2"]["maximum"]) == (0.0, 10_000.0)
    other = schemas[f"PredictRequest_{fake.OTHER}"]["properties"]["dh"]
    assert other["minItems"] == other["maxItems"] == 8
    a2 = {c["title"]: c for c in other["items"]["prefixItems"]}["a2"]
    assert (a2["minimum"], a2["exclusiveMaximum"]) == (-10_000.0, 0.0)  # the sign rule: a2 < 0


def test_the_request_schemas_accept_what_the_service_accepts(spec: dict[str, Any], client: TestClient) -> None:
    """At and around every column's bounds, the schema and the service agree."""
    for name, study in ((fake.NAME, fake.served_model().study), (fake.OTHER, fake.OTHER_STUDY)):
        path = f"/v1/models/{name}/predict"
        validator = _validator(spec, _body_schema(spec, path))
        low, high, _, _ = study.bounds
        for j in range(study.n_columns):
            for value in (low[j], high[j], np.nextafter(low[j], -np.inf), np.nextafter(high[j], np.inf), 0.0):
                dh = study.nominal_dh()
                dh[3, j] = value
                body = {"dh": dh.tolist()}
                accepted = client.post(path, json=body).status_code == 200
                assert validator.is_valid(body) is accepted, (name, study.columns[j], value)


def test_fp32_tensor_bounds_are_those_of_the_numbers_that_round_into_bounds(
    spec: dict[str, Any], client: TestClient
) -> None:
    path = f"/v2/models/{fake.NAME}/infer"
    validator = _validator(spec, _body_schema(spec, path))
    j = COLUMNS.index("d1")
    for value in (1e-46, 7.1e-46, 360.0000152, 360.0000153, 10_000.0004, 10_000.0005):
        for column in (j, 0):
            data = fake.served_model().study.nominal_dh()
            data[0, column] = value
            body = {"inputs": [{"name": "dh", "shape": [1, 10, 15], "datatype": "FP32", "data": data.ravel().tolist()}]}
            accepted = client.post(path, json=body).status_code == 200
            assert validator.is_valid(body) is accepted, (column, value)


def test_the_response_schemas_are_the_output_table(spec: dict[str, Any], client: TestClient) -> None:
    for name in (fake.NAME, fake.OTHER):
        schema = spec["components"]["schemas"][f"PredictResponse_{name}"]
        assert set(schema["required"]) == {"model", "tolerance_mm", "nominal_mm", *(o.name for o in OUTPUTS)}
        p_fail = schema["properties"]["p_fail"]
        assert (p_fail["items"]["minimum"], p_fail["items"]["maximum"]) == (0.0, 1.0)
        study = fake.served_model().study if name == fake.NAME else fake.OTHER_STUDY
        body = client.post(f"/v1/models/{name}/predict", json={"dh": study.nominal_dh().tolist()}).json()
        validator = jsonschema_rs.Draft202012Validator({**schema, "components": spec["components"]})
        assert validator.is_valid(body)
        batch = client.post(f"/v1/models/{name}/predict/batch", json={"dh": [study.nominal_dh().tolist()]}).json()
        assert _validator(spec, {"$ref": f"#/components/schemas/BatchResponse_{name}"}).is_valid(batch)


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


def test_the_document_follows_the_served_models(make_client: MakeClient) -> None:
    served = fake.served_model()
    loads = iter([fake.serving(served), fake.serving(served, fake.other_model("o2"))])

    class Changing(fake.Source):
        def plan(self, settings: Any) -> Any:
            self.current = next(loads)
            return self.current.plan(settings)

        def load(self, settings: Any, name: str, version: str | None) -> Any:
            return self.current.load(settings, name, version)

    with make_client(source=Changing(lambda *_: served)) as client:
        first = client.get("/openapi.json").json()
        assert f"/v1/models/{fake.OTHER}/predict" not in first["paths"]
        assert client.get("/openapi.json").json() == first  # the same catalog, the same document
        assert client.post("/admin/reload").status_code == 200
        second = client.get("/openapi.json").json()
        assert f"/v2/models/{fake.OTHER}/versions/o2/infer" in second["paths"]


def test_without_a_default_model_the_unnamed_routes_are_generic(make_client: MakeClient) -> None:
    with make_client(source=fake.failing("empty store")) as client:
        document = client.get("/openapi.json").json()
    assert [p for p in document["paths"] if "/models/" in p] == []  # no model, no named paths
    assert _body_schema(document, "/v1/predict") == {"$ref": "#/components/schemas/PredictRequest"}
    assert "PredictRequest" in document["components"]["schemas"]
    json.dumps(document)  # plain JSON


def test_docs_page(client: TestClient) -> None:
    response = client.get("/docs")
    assert response.status_code == 200 and "swagger" in response.text.lower()
