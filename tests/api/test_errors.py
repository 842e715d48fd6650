"""Problem rendering, and the promise behind it: no input makes the service answer 500."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from typing import Any
from urllib.parse import quote

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from app.api.errors import format_loc
from app.api.main import create_app
from app.api.settings import Settings
from app.scoring import ServedModel

from . import fake
from .fake import NAME
from .helpers import TestClient, nominal

ROUTES = [
    "/v1/predict",
    "/v1/predict/batch",
    f"/v2/models/{NAME}/infer",
    f"/v2/models/{NAME}/versions/fake-1/infer",
]
KEYS = ["dh", "tolerance_mm", "inputs", "outputs", "id", "parameters", "name", "shape", "datatype", "data"]
CONTENT_TYPES = [
    None,
    "application/json",
    "application/x-npy",
    "text/plain",
    "application/problem+json",
    "*/*",
]
fuzz = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def client(served_model: ServedModel, tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    app = create_app(Settings(store=tmp_path_factory.mktemp("store")), fake.serving(served_model))
    with TestClient(app, raise_server_exceptions=False) as test_client:
        yield test_client


def check(response: Any) -> None:
    """A 4xx with a machine-readable body: problem+json, or OIP's {"error"} under /v2."""
    assert 400 <= response.status_code < 500, (response.status_code, response.text[:500])
    body = response.json()
    path = response.request.url.path
    if path == "/v2" or path.startswith("/v2/"):  # under /v2 (not /v2x: that is no OIP route)
        assert set(body) == {"error"} and body["error"]
    else:
        assert response.headers["content-type"] == "application/problem+json"
        assert body["status"] == response.status_code and body["detail"]


numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.sampled_from([0, -1, 360, 361, 1e4, 1e5, 90.0, -90.0]),
)
json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=8)),
    lambda inner: st.one_of(
        st.lists(inner, max_size=6),
        st.dictionaries(st.one_of(st.sampled_from(KEYS), st.text(max_size=5)), inner, max_size=5),
    ),
    max_leaves=40,
)


def near_valid_dh(data: st.DataObject) -> Any:
    """A DH matrix with a few entries or the shape disturbed."""
    rows: list[list[Any]] = [list(row) for row in nominal()]
    for _ in range(data.draw(st.integers(0, 3))):
        t, j = data.draw(st.integers(0, 9)), data.draw(st.integers(0, 14))
        rows[t][j] = data.draw(json_values)
    if data.draw(st.booleans()):
        rows = rows[: data.draw(st.integers(0, 11))]
    return rows


@fuzz
@given(route=st.sampled_from(ROUTES), body=json_values, content_type=st.sampled_from(CONTENT_TYPES))
def test_arbitrary_json_is_never_a_500(
    client: TestClient, route: str, body: Any, content_type: str | None
) -> None:
    headers = {"Content-Type": content_type} if content_type else {}
    response = client.post(route, content=json.dumps(body), headers=headers)
    if response.status_code == 200:  # only a valid request can pass
        assert isinstance(body, dict)
        return
    check(response)


@fuzz
@given(data=st.data(), route=st.sampled_from(ROUTES))
def test_near_valid_requests_are_never_a_500(client: TestClient, data: st.DataObject, route: str) -> None:
    dh = near_valid_dh(data)
    if route.startswith("/v2"):
        shape = data.draw(st.sampled_from([[1, 10, 15], [2, 10, 15], [1, 150], [10, 15], [-1, 10, 15]]))
        datatype = data.draw(st.sampled_from(["FP32", "FP64", "BOOL", "BYTES", 3]))
        flat = data.draw(st.booleans())
        payload: Any = {
            "inputs": [
                {
                    "name": "dh",
                    "shape": shape,
                    "datatype": datatype,
                    "data": dh if not flat else [v for row in dh for v in row],
                }
            ]
        }
        if data.draw(st.booleans()):
            payload["parameters"] = {"tolerance_mm": data.draw(json_values)}
        if data.draw(st.booleans()):
            payload["outputs"] = [{"name": data.draw(st.sampled_from(["step_pass", "p_fail", "x", ""]))}]
    else:
        payload = {"dh": [dh] if route.endswith("batch") else dh}
        if data.draw(st.booleans()):
            payload["tolerance_mm"] = data.draw(json_values)
    response = client.post(route, content=json.dumps(payload), headers={"Content-Type": "application/json"})
    if response.status_code != 200:
        check(response)


@fuzz
@given(
    body=st.binary(max_size=400), content_type=st.sampled_from(CONTENT_TYPES), route=st.sampled_from(ROUTES)
)
def test_arbitrary_bytes_are_never_a_500(
    client: TestClient, body: bytes, content_type: str | None, route: str
) -> None:
    headers = {"Content-Type": content_type} if content_type else {}
    check(client.post(route, content=body, headers=headers))


npy_arrays = hnp.arrays(
    dtype=st.one_of(
        hnp.floating_dtypes(endianness="?"),
        hnp.integer_dtypes(),
        hnp.boolean_dtypes(),
        hnp.complex_number_dtypes(),
    ),
    shape=st.sampled_from([(1, 10, 15), (2, 10, 15), (0, 10, 15), (10, 15), (1, 10, 14), (3,), ()]),
)


@fuzz
@given(
    array=npy_arrays,
    cut=st.integers(0, 64),
    query=st.sampled_from(["", "?tolerance_mm=1", "?summary_only=1"]),
)
def test_arbitrary_npy_is_never_a_500(
    client: TestClient, array: np.ndarray[Any, Any], cut: int, query: str
) -> None:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    raw = buffer.getvalue()
    body = raw[: len(raw) - cut] if cut else raw
    response = client.post(
        "/v1/predict/batch" + query, content=body, headers={"Content-Type": "application/x-npy"}
    )
    if response.status_code != 200:
        check(response)
    else:
        assert array.dtype.kind == "f" and array.ndim == 3 and array.shape[1:] == (10, 15) and cut == 0


@fuzz
@given(
    path=st.text(st.characters(exclude_categories=("Cc", "Cs")), max_size=20),
    method=st.sampled_from(["GET", "POST", "PUT", "DELETE", "PATCH", "OPTIONS"]),
)
def test_arbitrary_routes_are_never_a_500(client: TestClient, path: str, method: str) -> None:
    # Percent-encoded, so that every generated path reaches the server as a path: raw, a
    # leading "//" or a space the client strips would be read as a host instead.
    response = client.request(method, "/" + quote(path.lstrip("/"), safe="/"))
    if response.status_code >= 400:
        check(response)


def test_the_server_keeps_serving_after_errors(client: TestClient) -> None:
    for _ in range(3):
        check(client.post("/v1/predict", content=b"{", headers={"Content-Type": "application/json"}))
        assert client.post("/v1/predict", json={"dh": nominal()}).status_code == 200


@pytest.mark.parametrize(
    ("loc", "text"),
    [
        (["body", "dh", 0, 3], "body.dh[0][3]"),
        (["query", "tolerance_mm"], "query.tolerance_mm"),
        (["inputs", 0, "data", 7], "inputs[0].data[7]"),
        ([], "body"),
    ],
)
def test_format_loc(loc: list[Any], text: str) -> None:
    assert format_loc(loc) == text


@pytest.mark.parametrize(
    ("kind", "status", "slug"),
    [
        ("BadInput", 422, "invalid-input"),
        ("BadFile", 422, "invalid-input"),
        ("BundleRefused", 503, "bundle-refused"),
        ("Unavailable", 503, "unavailable"),
        ("WorkTimeout", 504, "work-timeout"),
    ],
)
def test_every_atgp_error_is_a_problem_by_its_class(kind: str, status: int, slug: str) -> None:
    """Errors of the tree that reach the edge are mapped in one place (app.api.errors), a
    bug stays a logged 500; under /v2 both take OIP's body."""
    from fastapi import FastAPI

    import app.errors
    from app.api.errors import ApiProblem, install_handlers

    error = getattr(app.errors, kind)
    assert issubclass(ApiProblem, app.errors.AtgpError)
    service = FastAPI()
    install_handlers(service)

    @service.get("/fails")
    @service.get("/v2/fails")
    def fails() -> None:
        raise error("what is wrong,\n  and where")

    @service.get("/bug")
    def bug() -> None:
        raise ValueError("a bug")

    with TestClient(service, raise_server_exceptions=False) as test_client:
        response = test_client.get("/fails")
        assert response.status_code == status
        assert response.headers["content-type"] == "application/problem+json"
        body = response.json()
        assert body["type"] == f"urn:ur5-atgp:problem:{slug}" and body["detail"] == "what is wrong, and where"
        oip = test_client.get("/v2/fails")
        assert oip.status_code == (400 if status == 422 else status)
        assert oip.json() == {"error": "what is wrong, and where"}
        assert test_client.get("/bug").status_code == 500
