"""Bad input, by class, against the service on a trained bundle (in process).

Every generated case is judged by :mod:`.oracle`, which decides from the request alone
whether it is valid: a valid one must get 200 with exactly what :func:`app.scoring.score`
computes, an invalid one a 4xx with a machine-readable body (problem+json; OIP's
``{"error"}`` under /v2), never a 5xx; and after every case the service must answer a good
request byte for byte as before. Each case is counted under its class (``support.record``);
``ATGP_ROBUSTNESS_COUNTS=<file>`` writes the counts out (docs/reliability.md).

tests/api/test_errors.py already throws arbitrary JSON, bytes, NPY arrays and paths at the
routes and asserts "no 500"; these go wider (every slot of a valid request, extreme numbers,
duplicate keys, content types, truncation, limits, NPY headers) and assert the exact outcome.
"""

from __future__ import annotations

import copy
import io
import json
import math
import os
import pickle
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context
from hypothesis.extra import numpy as hnp

from app.api.main import create_app
from app.api.settings import Settings
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY, Study, load_study
from app.domain.uncertainty import sample_dh
from app.scoring import ServedModel, score

from . import oracle
from .support import TestClient, record

MAX_BATCH = 4  # batch limits of the service under test: small, so that limits are reachable
MAX_NPY = 6
SMALL_BODY = 16_384  # body limit of the "oversized" client

# Cases per class: 40 keeps CI quick; the table in docs/reliability.md comes from a larger run.
EXAMPLES = int(os.environ.get("ATGP_ROBUSTNESS_EXAMPLES", "40"))
fuzz = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
    database=None,
)

# The service serves two bundles of different studies (tests/conftest.py: two_study_store):
# "default" (SPEC's, 10 × 15, the default model) and "ur10e-place" (8 × 15, a2 and a3 < 0).
OTHER_STUDY_FILE = Path(__file__).resolve().parents[1] / "fixtures" / "ur10e-place.study.json"
STUDIES: dict[str, Study] = {"default": SPEC_STUDY, "ur10e-place": load_study(OTHER_STUDY_FILE)}
SHAPES_OF = {name: oracle.Shape.of(study) for name, study in STUDIES.items()}
GOOD_ROWS: dict[str, list[list[list[float]]]] = {
    name: sample_dh(MAX_BATCH + 2, 5, study=study).tolist() for name, study in STUDIES.items()
}
# Route keys: the unnamed routes of the default model, the same model by name, the other model.
PATHS = {
    "predict": "/v1/predict",
    "batch": "/v1/predict/batch",
    "infer": "/v2/models/default/infer",
    "infer_v": "/v2/models/default/versions/{version}/infer",
    "named_predict": "/v1/models/default/predict",
    "named_batch": "/v1/models/default/predict/batch",
    "other_predict": "/v1/models/ur10e-place/predict",
    "other_batch": "/v1/models/ur10e-place/predict/batch",
    "other_infer": "/v2/models/ur10e-place/infer",
    "other_infer_v": "/v2/models/ur10e-place/versions/{version}/infer",
}
BATCH_ROUTES = st.sampled_from(["batch", "named_batch", "other_batch"])


def kind(route: str) -> str:
    """predict, batch or infer."""
    return route.removeprefix("named_").removeprefix("other_").removesuffix("_v")


def model_of(route: str) -> str:
    return "ur10e-place" if route.startswith("other_") else "default"


def shape_of(route: str) -> oracle.Shape:
    return SHAPES_OF[model_of(route)]


class Service:
    """A TestClient on the trained bundles plus everything needed to judge its answers."""

    def __init__(self, client: TestClient, models: dict[str, ServedModel]) -> None:
        self.client = client
        self.models = models
        self.routes = {
            key: path.format(version=models[model_of(key)].version) for key, path in PATHS.items()
        }
        self.good = json.dumps({"dh": SPEC_STUDY.nominal_dh().tolist()}).encode()
        self.reference = self.post("predict", self.good).content

    @property
    def model(self) -> ServedModel:
        return self.models["default"]

    def post(
        self, route: str, body: bytes | str, content_type: str | None = "application/json", **kw: Any
    ) -> Any:
        headers = kw.pop("headers", {})
        if content_type is not None:
            headers["Content-Type"] = content_type
        path = self.routes.get(route, route)
        shown = body[:300] if isinstance(body, bytes | str) else "<stream>"
        if currently_in_test_context():
            note(f"POST {path} {headers} {kw.get('params', '')} {shown!r}")
        return self.client.post(path, content=body, headers=headers, **kw)

    def expect(self, route: str, body: bytes | str, query_tol: str | None = None) -> oracle.Expected | None:
        doc, shape = oracle.parse(body), shape_of(route)
        if kind(route) == "predict":
            return oracle.predict(doc, shape)
        if kind(route) == "batch":
            return oracle.batch(doc, MAX_BATCH, shape, query_tol)
        return oracle.infer(doc, MAX_BATCH, shape)

    def judge(self, input_class: str, route: str, response: Any, expected: oracle.Expected | None) -> None:
        """The case's verdict, then a good request answered exactly as before."""
        record(input_class, response.status_code)
        if expected is None:
            assert_refused(response, route)
        else:
            assert response.status_code == 200, (response.status_code, response.text[:600])
            self.assert_scored(route, response, expected)
        after = self.post("predict", self.good)
        assert after.status_code == 200 and after.content == self.reference

    def assert_scored(self, route: str, response: Any, expected: oracle.Expected) -> None:
        want = score(self.models[model_of(route)], expected.dh, expected.tolerance_mm)
        body = response.json()
        if kind(route) == "infer":
            n = len(expected.dh)
            assert [o["name"] for o in body["outputs"]] == list(expected.outputs)
            for out in body["outputs"]:
                np.testing.assert_array_equal(np.reshape(out["data"], out["shape"]), getattr(want, out["name"]))
                assert out["shape"][0] == n
            assert body["parameters"]["tolerance_mm"] == want.tolerance_mm
            return
        index = 0 if kind(route) == "predict" else slice(None)
        assert body["tolerance_mm"] == want.tolerance_mm
        for field in oracle.OUTPUTS:
            np.testing.assert_array_equal(np.asarray(body[field]), getattr(want, field)[index])
        if kind(route) == "batch":
            assert body["summary"] == want.summary.as_dict()


def assert_refused(response: Any, route: str) -> None:
    """A 4xx with the right machine-readable body."""
    assert 400 <= response.status_code < 500, (response.status_code, response.text[:600])
    body = response.json()
    if kind(route) == "infer":
        assert response.headers["content-type"] == "application/json"
        assert set(body) == {"error"} and isinstance(body["error"], str) and body["error"]
    else:
        assert response.headers["content-type"] == "application/problem+json"
        assert set(body) == {"type", "title", "status", "detail", "instance", "errors"}
        assert body["status"] == response.status_code and body["detail"]


def _service(store: Path, **limits: Any) -> Iterator[Service]:
    models = {name: load_served_model(store, name) for name in STUDIES}
    app = create_app(Settings(store=store, max_batch_json=MAX_BATCH, max_batch_npy=MAX_NPY, **limits))
    with TestClient(app, raise_server_exceptions=False) as client:
        yield Service(client, models)


@pytest.fixture(scope="module")
def service(two_study_store: Path) -> Iterator[Service]:
    yield from _service(two_study_store)


@pytest.fixture(scope="module")
def small_service(two_study_store: Path) -> Iterator[Service]:
    yield from _service(two_study_store, max_body_bytes=SMALL_BODY)


# -- building requests -----------------------------------------------------------------------------
ROUTES = st.sampled_from(list(PATHS))
_RAW = "\x00RAW{}\x00"


def render(doc: Any, raws: list[str]) -> str:
    """JSON text of ``doc`` with each ``_RAW.format(i)`` string replaced by ``raws[i]`` verbatim."""
    text = json.dumps(doc)
    for i, raw in enumerate(raws):
        text = text.replace(json.dumps(_RAW.format(i)), raw)
    return text


@st.composite
def valid_doc(draw: st.DrawFn, route: str) -> Any:
    """A valid request for ``route`` (trajectories of its model's study, optional fields drawn)."""
    good, shape = GOOD_ROWS[model_of(route)], shape_of(route)
    n = draw(st.integers(1, MAX_BATCH if kind(route) != "predict" else 1))
    first = draw(st.integers(0, len(good) - n))
    rows = copy.deepcopy(good[first : first + n])  # tests edit their documents in place
    tol = draw(st.none() | st.sampled_from([0.5, 1.0, 1.35, 2.0]))
    if kind(route) == "predict":
        doc: dict[str, Any] = {"dh": rows[0]}
    elif kind(route) == "batch":
        doc = {"dh": rows}
    else:
        flat = draw(st.booleans())
        tensor = {
            "name": "dh",
            "shape": [n, shape.steps, shape.width],
            "datatype": draw(st.sampled_from(["FP64", "FP32"])),
            "data": np.ravel(rows).tolist() if flat else rows,
        }
        doc = {"inputs": [tensor]}
        if draw(st.booleans()):
            doc["id"] = draw(st.text(st.characters(codec="ascii"), max_size=8))
        if draw(st.booleans()):
            doc["outputs"] = [
                {"name": name} for name in draw(st.lists(st.sampled_from(oracle.OUTPUTS), min_size=1))
            ]
        if tol is not None:
            doc["parameters"] = {"tolerance_mm": tol}
        return doc
    if tol is not None:
        doc["tolerance_mm"] = tol
    return doc


def number_slots(route: str, doc: Any) -> list[tuple[Any, ...]]:
    """Paths to every number of a valid request: DH entries, tolerances, OIP shape entries."""
    slots: list[tuple[Any, ...]] = []
    steps, width = shape_of(route).steps, shape_of(route).width
    if kind(route) in ("predict", "batch"):
        dh = doc["dh"] if kind(route) == "batch" else [doc["dh"]]
        for i in range(len(dh)):
            for t in range(steps):
                slots += [(("dh", i, t, j) if kind(route) == "batch" else ("dh", t, j)) for j in range(width)]
        slots.append(("tolerance_mm",))
    else:
        tensor = doc["inputs"][0]
        data = tensor["data"]
        if isinstance(data[0], list):
            slots += [
                ("inputs", 0, "data", i, t, j)
                for i in range(len(data))
                for t in range(steps)
                for j in range(width)
            ]
        else:
            slots += [("inputs", 0, "data", k) for k in range(len(data))]
        slots += [("inputs", 0, "shape", k) for k in range(3)]
        slots.append(("parameters", "tolerance_mm"))
    return slots


def set_path(doc: Any, path: tuple[Any, ...], value: Any) -> None:
    target = doc
    for key in path[:-1]:
        if isinstance(key, str) and key not in target:
            target[key] = {}
        target = target[key]
    target[path[-1]] = value


def structure_slots(route: str) -> list[tuple[Any, ...]]:
    """Paths of the structural fields (whose type can be wrong as a whole)."""
    if kind(route) in ("predict", "batch"):
        first = ("dh", 0) if kind(route) == "batch" else ("dh",)
        return [(), ("dh",), first, (*first, 0), (*first, 0, 0), ("tolerance_mm",)]
    return [
        (),
        ("inputs",),
        ("inputs", 0),
        ("inputs", 0, "name"),
        ("inputs", 0, "shape"),
        ("inputs", 0, "datatype"),
        ("inputs", 0, "data"),
        ("inputs", 0, "parameters"),
        ("parameters",),
        ("outputs",),
        ("id",),
    ]


def replace(doc: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    set_path(doc, path, value)
    return doc


# -- 1. any JSON value ------------------------------------------------------------------------------
KEYS = ["dh", "tolerance_mm", "inputs", "outputs", "id", "parameters", "name", "shape", "datatype", "data"]
json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.floats()
    | st.integers(min_value=-(10**40), max_value=10**40)
    | st.text(max_size=12),
    lambda inner: (
        st.lists(inner, max_size=16)
        | st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=6), inner, max_size=6)
    ),
    max_leaves=120,
)


@fuzz
@given(route=ROUTES, value=json_values)
def test_any_json_value(service: Service, route: str, value: Any) -> None:
    body = json.dumps(value)
    service.judge("any JSON value", route, service.post(route, body), service.expect(route, body))


# -- 2. NaN, ±Infinity and friends, in any number's place -------------------------------------------
NON_FINITE = [
    "NaN",
    "-NaN",
    "Infinity",
    "-Infinity",
    "+Infinity",
    "nan",
    "inf",
    "-inf",
    "1e999",
    "-1e999",
    "Inf",
]


@fuzz
@given(data=st.data(), route=ROUTES)
def test_non_finite_numbers(service: Service, data: st.DataObject, route: str) -> None:
    doc = data.draw(valid_doc(route))
    slots = number_slots(route, doc)
    picked = data.draw(st.lists(st.sampled_from(slots), min_size=1, max_size=3, unique=True))
    if slots[-1] not in picked and data.draw(st.booleans()):
        picked.append(slots[-1])  # the tolerance, half the time
    raws = [data.draw(st.sampled_from(NON_FINITE)) for _ in picked]
    for i, path in enumerate(picked):
        set_path(doc, path, _RAW.format(i))
    body = render(doc, raws)
    expected = service.expect(route, body)
    assert expected is None  # the oracle agrees that none of these can be valid
    service.judge("NaN / ±Infinity", route, service.post(route, body), expected)


# -- 3. huge, tiny and boundary numbers ---------------------------------------------------------------
EXTREME_TEXTS = [
    "0", "-0", "0.0", "-0.0", "5e-324", "-5e-324", "2.2250738585072014e-308", "1e-310", "1e-400", "-1e-400",
    "1.7976931348623157e308", "-1.7976931348623157e308", "1e308", "1.8e308", "9007199254740993",
    "9223372036854775808", "18446744073709551616", "1" + "0" * 30, "1" + "0" * 400, "-" + "9" * 400,
    "360", "-360", "360.0", "360.0000000000001", "-360.0000000000001", "359.99999999999994",
    "360.00000000000000000001", "-360.00000000000000000001", "10000", "10000.000000000002",
    "9999.999999999998", "10000.0000000000000000001", "0." + "0" * 400 + "1", "1e-7", "1E+2", "12.5e-1",
    "1.35", "1e6", "1000000.0000000001", "1e154", "1.3407807929942596e154", "1.35e154", "1e300",
]  # fmt: skip
numeric_texts = (
    st.sampled_from(EXTREME_TEXTS)
    | st.floats(allow_nan=False, allow_infinity=False).map(repr)
    | st.floats(min_value=-400, max_value=400).map(repr)
    | st.floats(min_value=0, max_value=2e4).map(repr)
    | st.integers(min_value=-(10**40), max_value=10**40).map(str)
)


@fuzz
@given(data=st.data(), route=ROUTES)
def test_huge_tiny_and_boundary_numbers(service: Service, data: st.DataObject, route: str) -> None:
    doc = data.draw(valid_doc(route))
    slots = number_slots(route, doc)
    picked = data.draw(st.lists(st.sampled_from(slots), min_size=1, max_size=5, unique=True))
    if slots[-1] not in picked and data.draw(st.booleans()):
        picked.append(slots[-1])  # the tolerance, one slot among ~150, half the time
    raws = [data.draw(numeric_texts) for _ in picked]
    for i, path in enumerate(picked):
        set_path(doc, path, _RAW.format(i))
    body = render(doc, raws)
    service.judge(
        "huge / tiny / boundary numbers", route, service.post(route, body), service.expect(route, body)
    )


# -- 4. strings, booleans, null, objects and lists where numbers or fields belong ----------------------
wrong_typed = (
    st.sampled_from(
        ["1.0", "90", "", "NaN", "dh", "FP64", True, False, None, [], [1.0], {}, {"v": 1}, [[]], 0]
    )
    | st.text(max_size=6)
    | st.lists(st.integers(-3, 3), max_size=3)
)


@fuzz
@given(data=st.data(), route=ROUTES)
def test_wrong_types(service: Service, data: st.DataObject, route: str) -> None:
    doc = data.draw(valid_doc(route))
    path = data.draw(st.sampled_from(number_slots(route, doc) + structure_slots(route) * 20))
    doc = replace(doc, path, data.draw(wrong_typed))
    body = json.dumps(doc)
    service.judge("wrong types", route, service.post(route, body), service.expect(route, body))


# -- 5. wrong shapes, nested wrong --------------------------------------------------------------------
def _tile(shape: list[int], study: Study = SPEC_STUDY) -> Any:
    """Nested lists of the given shape, filled with a study's nominal DH values where they fit."""
    flat = study.nominal_dh().ravel()
    size = math.prod(shape)
    values = [float(flat[k % flat.size]) for k in range(size)]
    out: Any = values
    for dim in reversed(shape[1:]):
        out = [out[k : k + dim] for k in range(0, len(out), dim)] if dim else [[] for _ in range(len(out))]
    return out if shape else 90.0


shapes = st.lists(st.sampled_from([0, 1, 2, 8, 9, 10, 11, 14, 15, 16, 150]), min_size=0, max_size=4).filter(
    lambda s: math.prod(s) <= 3000
)


@st.composite
def ragged(draw: st.DrawFn, value: Any) -> Any:
    """One list somewhere in ``value`` made one longer, one shorter, or wrapped a level deeper."""
    if not isinstance(value, list) or not value:
        return value
    value = json.loads(json.dumps(value))
    target = value
    while isinstance(target[0], list) and draw(st.booleans()):
        target = target[draw(st.integers(0, len(target) - 1))]
        if not target:
            return value
    k = draw(st.integers(0, len(target) - 1))
    how = draw(st.sampled_from(["longer", "shorter", "deeper"]))
    if how == "longer":
        target.insert(k, target[k])
    elif how == "shorter":
        del target[k]
    else:
        target[k] = [target[k]]
    return value


@fuzz
@given(data=st.data(), route=ROUTES)
def test_wrong_shapes(service: Service, data: st.DataObject, route: str) -> None:
    doc = data.draw(valid_doc(route))
    shape = data.draw(shapes)
    study = STUDIES[data.draw(st.sampled_from(list(STUDIES)))]  # often the other model's values
    if kind(route) in ("predict", "batch"):
        value = data.draw(st.sampled_from([_tile(shape, study), doc["dh"]]))
        doc["dh"] = data.draw(ragged(value)) if data.draw(st.booleans()) else value
    else:
        tensor = doc["inputs"][0]
        declared = data.draw(st.sampled_from([shape, tensor["shape"]]))
        tensor["shape"] = declared
        sent = data.draw(
            st.sampled_from([shape, tensor["shape"], [math.prod(shape)], [len(np.ravel(tensor["data"])) + 1]])
        )
        tensor["data"] = _tile(sent, study)
        if data.draw(st.booleans()):
            tensor["data"] = data.draw(ragged(tensor["data"]))
    body = json.dumps(doc)
    service.judge(
        "wrong shapes / nested wrong", route, service.post(route, body), service.expect(route, body)
    )


# -- 6. duplicated keys -------------------------------------------------------------------------------
def _object_text(pairs: list[tuple[str, Any]]) -> str:
    return (
        "{"
        + ", ".join(f"{json.dumps(k)}: {v if isinstance(v, _Text) else json.dumps(v)}" for k, v in pairs)
        + "}"
    )


class _Text(str):
    """JSON text to embed verbatim."""


@fuzz
@given(data=st.data(), route=ROUTES)
def test_duplicated_keys(service: Service, data: st.DataObject, route: str) -> None:
    doc = data.draw(valid_doc(route))
    other = data.draw(valid_doc(route))
    pairs: list[tuple[str, Any]] = list(doc.items())
    extra_keys = list(doc) + list(other) + ["tolerance_mm"]
    for _ in range(data.draw(st.integers(1, 4))):
        key = data.draw(st.sampled_from(extra_keys))
        value = data.draw(st.sampled_from([other.get(key), doc.get(key), "x", -1.0, None, 1.25]))
        pairs.insert(data.draw(st.integers(0, len(pairs))), (key, value))
    if kind(route) == "infer" and data.draw(st.booleans()):
        # A duplicate inside the tensor object too.
        tensor = doc["inputs"][0]
        inner = [
            *tensor.items(),
            (
                data.draw(st.sampled_from(list(tensor))),
                data.draw(st.sampled_from(["dh", "FP32", [1, 10, 15], 3])),
            ),
        ]
        pairs = [(k, _Text("[" + _object_text(inner) + "]")) if k == "inputs" else (k, v) for k, v in pairs]
    body = _object_text(pairs)
    service.judge("duplicated keys", route, service.post(route, body), service.expect(route, body))


# -- 7. content types --------------------------------------------------------------------------------
CONTENT_TYPES = [
    None, "", "application/json", "APPLICATION/JSON", "application/json; charset=utf-8", "application/json;",
    "application/vnd.api+json", "application/problem+json", "text/json", "text/plain", "application/xml",
    "multipart/form-data; boundary=x", "application/x-www-form-urlencoded", "application/octet-stream",
    "application/x-npy", "application/x-npz", "*/*", "application/json garbage", "json", "application/",
    "application/json; charset=utf-16", "application/json; charset=latin-1", "+json", "Application/Problem+JSON",
    ";", "application/json, text/plain", "application/jsonx", " application/json ",
]  # fmt: skip
header_text = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=30)


def _accepted(route: str, content_type: str | None) -> set[str]:
    """Media types each route accepts, as the service normalises them (lower case, +json is JSON)."""
    media = None
    if content_type and content_type.split(";", 1)[0].strip():
        media = content_type.split(";", 1)[0].strip().lower()
        media = "application/json" if media.endswith("+json") else media
    if kind(route) == "infer":
        return {media or "application/json"} & {"application/json", "application/octet-stream"}
    return {media} & ({"application/json", "application/x-npy"} if kind(route) == "batch" else {"application/json"})


@fuzz
@given(data=st.data(), route=ROUTES, content_type=st.sampled_from(CONTENT_TYPES) | header_text)
def test_content_types(service: Service, data: st.DataObject, route: str, content_type: str | None) -> None:
    body = json.dumps(data.draw(valid_doc(route)))
    response = service.post(route, body, content_type=content_type)
    accepted = _accepted(route, content_type)
    if not accepted:
        assert response.status_code == 415
    expected = service.expect(route, body) if accepted - {"application/x-npy"} else None
    service.judge("content types", route, response, expected)


# -- 8. truncated bodies ------------------------------------------------------------------------------
@fuzz
@given(data=st.data(), route=ROUTES, npy=st.booleans())
def test_truncated_bodies(service: Service, data: st.DataObject, route: str, npy: bool) -> None:
    if npy:
        route = data.draw(BATCH_ROUTES)
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(GOOD_ROWS[model_of(route)][: data.draw(st.integers(1, MAX_NPY))]))
        full = buffer.getvalue()
    else:
        full = json.dumps(data.draw(valid_doc(route))).encode()
    body = full[: data.draw(st.integers(0, len(full) - 1))]
    response = service.post(route, body, content_type="application/x-npy" if npy else "application/json")
    assert response.status_code == 400, response.text[:300]
    service.judge("truncated bodies", route, response, None)


# -- 9. oversized: body and batch limits --------------------------------------------------------------
def _chunks(body: bytes, size: int) -> Iterator[bytes]:
    for k in range(0, len(body), size):
        yield body[k : k + size]


@fuzz
@given(
    data=st.data(),
    route=ROUTES,
    padding=st.integers(0, 2 * SMALL_BODY),
    streamed=st.booleans(),
    n=st.integers(1, MAX_BATCH + 2),
)
def test_oversized_bodies_and_batches(
    small_service: Service, data: st.DataObject, route: str, padding: int, streamed: bool, n: int
) -> None:
    doc = data.draw(valid_doc(route))
    good, shape = GOOD_ROWS[model_of(route)], shape_of(route)
    if kind(route) == "batch":
        doc["dh"] = good[:n]
    elif kind(route) == "infer":
        doc["inputs"][0].update(shape=[n, shape.steps, shape.width], data=np.ravel(good[:n]).tolist())
    body = (json.dumps(doc) + " " * padding).encode()  # trailing whitespace is still valid JSON
    content: Any = _chunks(body, 4096) if streamed else body
    response = small_service.post(route, content)
    expected = small_service.expect(route, body)
    if len(body) > SMALL_BODY or (kind(route) != "predict" and n > MAX_BATCH):
        assert response.status_code == 413, response.text[:300]
        expected = None
    small_service.judge("oversized bodies / batches", route, response, expected)


@settings(fuzz, max_examples=max(10, EXAMPLES // 3))
@given(route=ROUTES, depth=st.integers(1, 200_000), where=st.sampled_from(["top", "dh", "data"]))
def test_deep_nesting(service: Service, route: str, depth: int, where: str) -> None:
    nest = "[" * depth + "]" * depth
    body = {
        "top": nest,
        "dh": '{"dh": ' + nest + "}",
        "data": '{"inputs": [{"name": "dh", "shape": [1, 10, 15], "datatype": "FP64", "data": '
        + nest
        + "}]}",
    }[where]
    service.judge("deep nesting", route, service.post(route, body), service.expect(route, body))


# -- 10. NPY files: dtype, shape, byte order, order, version, header, pickles --------------------------
npy_dtypes = (
    hnp.floating_dtypes(endianness="?", sizes=(16, 32, 64))
    | hnp.floating_dtypes(endianness="?", sizes=(32, 64))
    | hnp.integer_dtypes(endianness="?")
    | hnp.unsigned_integer_dtypes(endianness="?")
    | hnp.complex_number_dtypes(endianness="?")
    | hnp.boolean_dtypes()
    | hnp.datetime64_dtypes(endianness="?")
    | hnp.timedelta64_dtypes(endianness="?")
    | hnp.unicode_string_dtypes(max_len=4)
    | hnp.byte_string_dtypes(max_len=4)
    | st.sampled_from(
        [np.dtype([("a", "<f8")]), np.dtype(("<f8", (2,))), np.dtype("V8"), np.dtype(np.longdouble)]
    )
)
npy_shapes = st.sampled_from(
    [(1, 10, 15), (2, 10, 15), (MAX_NPY, 10, 15), (MAX_NPY + 1, 10, 15), (0, 10, 15), (10, 15), (1, 15, 10),
     (1, 10, 14), (1, 10, 15, 1), (150,), (), (1, 1, 10, 15), (1, 8, 15), (3, 8, 15), (0, 8, 15)]
)  # fmt: skip
_MODEL_OF_SHAPE = {(s.steps, s.width): name for name, s in SHAPES_OF.items()}


@st.composite
def npy_values(draw: st.DrawFn, dtype: np.dtype[Any], shape: tuple[int, ...]) -> np.ndarray[Any, Any]:
    model = _MODEL_OF_SHAPE.get(tuple(shape[1:])) if len(shape) == 3 else None
    if dtype.kind == "f" and model is not None and draw(st.booleans()):
        base = np.resize(np.asarray(GOOD_ROWS[model]), shape).astype(dtype)  # valid values of that study
        if base.size and draw(st.booleans()):  # a few entries anything at all
            for _ in range(draw(st.integers(1, 3))):
                base[tuple(draw(st.integers(0, s - 1)) for s in shape)] = draw(
                    st.floats(width=8 * min(dtype.itemsize, 8))
                )
        return base
    if dtype.kind == "V":  # hypothesis cannot fill void, structured or subarray dtypes
        return np.zeros(shape, dtype)
    return draw(hnp.arrays(dtype, shape))


@fuzz
@given(
    data=st.data(),
    dtype=npy_dtypes,
    shape=npy_shapes,
    fortran=st.booleans(),
    version=st.sampled_from([(1, 0), (2, 0), (3, 0)]),
)
def test_npy_dtype_shape_byte_order_version(
    service: Service,
    data: st.DataObject,
    dtype: np.dtype[Any],
    shape: tuple[int, ...],
    fortran: bool,
    version: tuple[int, int],
) -> None:
    route = data.draw(BATCH_ROUTES)
    model = shape_of(route)
    if data.draw(st.booleans()):  # half the files have an acceptable dtype and shape
        dtype = data.draw(hnp.floating_dtypes(endianness="?", sizes=(32, 64)))
        shape = (data.draw(st.integers(1, MAX_NPY)), model.steps, model.width)
    array = data.draw(npy_values(dtype, shape))
    if fortran:
        array = np.asfortranarray(array)
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, array, version=version, allow_pickle=False)
    response = service.post(route, buffer.getvalue(), content_type="application/x-npy")
    expected = None
    with np.errstate(all="ignore"):
        valid = (
            dtype.kind == "f" and dtype.itemsize in (4, 8) and dtype.fields is None and version != (3, 0)
            and len(shape) == 3 and shape[1:] == (model.steps, model.width) and 1 <= shape[0] <= MAX_NPY
            and oracle.in_bounds(array.astype(np.float64), model)
        )  # fmt: skip
    if valid:
        expected = oracle.Expected(np.ascontiguousarray(array, dtype=np.float64), None)
    service.judge("NPY: dtype / shape / byte order / version", route, response, expected)


DESCRS = [
    "'<f8'",
    "'>f8'",
    "'<f4'",
    "'|O'",
    "'<U4'",
    "'<f2'",
    "'f8'",
    "'<i8'",
    "'x'",
    "[('a', '<f8')]",
    "('<f8', (15,))",
    "1",
    "None",
    "'<f8' '<f8'",
]
SHAPES = ["(1, 10, 15)", "(2, 10, 15)", "(-1, 10, 15)", "(1.0, 10, 15)", "(True, 10, 15)", "(10**30, 10, 15)",
          "(1, 10, 15, 0)", "[1, 10, 15]", "(1, -10, -15)", "()", "'(1, 10, 15)'", "(1, 10, 15" ]  # fmt: skip
ORDERS = ["False", "True", "0", "'no'", "None"]
GARBAGE_HEADERS = [
    "{}", "[]", "'descr'", "{'descr': '<f8'}", "__import__('os').system('touch /tmp/atgp-pwned')",
    "{'descr': '<f8', 'fortran_order': False, 'shape': (1, 10, 15), 'extra': 1}", "(" * 300 + ")" * 300,
    "{'descr': '<f8', 'fortran_order': False, 'shape': (1, 10, 15)} + 1", "\x00\xff", "{'descr': '<f8', " * 50,
]  # fmt: skip


@st.composite
def npy_header_files(draw: st.DrawFn) -> tuple[bytes, bool]:
    """Hand-written NPY headers; returns the file and whether it is a valid one."""
    good_descr, good_shape, good_order = "'<f8'", "(1, 10, 15)", "False"
    if draw(st.booleans()):
        text = draw(st.sampled_from(GARBAGE_HEADERS))
        valid = False
        n, itemsize = 1, 8
    else:
        descr, shape, order = (
            draw(st.sampled_from(DESCRS)),
            draw(st.sampled_from(SHAPES)),
            draw(st.sampled_from(ORDERS)),
        )
        text = f"{{'descr': {descr}, 'fortran_order': {order}, 'shape': {shape}, }}"
        valid = (
            descr in ("'<f8'", "'>f8'", "'<f4'", "'f8'")
            # (True, 10, 15): numpy's header parser accepts it, numpy.load then fails; the service
            # refuses it (400 malformed-npy, tests/api/test_decode.py), so it is no valid file
            and shape in (good_shape, "(2, 10, 15)")
            and order in ("False", "True")
        )
        n = 2 if shape == "(2, 10, 15)" else 1
        itemsize = 4 if descr == "'<f4'" else 8
        del good_descr, good_order
    header = text.encode("latin-1")
    version = draw(st.sampled_from([(1, 0), (2, 0), (3, 0), (0, 9), (9, 9)]))
    magic = b"\x93NUMPY" + bytes(version)
    length_size = 2 if version == (1, 0) else 4
    pad = (-(len(magic) + length_size + len(header) + 1)) % 64
    header += b" " * pad + b"\n"
    file = magic + len(header).to_bytes(length_size, "little") + header
    valid = valid and version in ((1, 0), (2, 0))
    payload_dtype = {"'<f8'": "<f8", "'>f8'": ">f8", "'<f4'": "<f4", "'f8'": "=f8"}
    data_valid = draw(st.booleans())
    if valid and data_valid:
        descr_text = text.split("'descr': ", 1)[1].split(",", 1)[0]
        values = np.resize(np.asarray(GOOD_ROWS["default"], dtype=np.float64), (n, 10, 15))
        if "True" in text.split("'fortran_order': ", 1)[1][:5]:
            values = np.asfortranarray(values)
        file += values.astype(payload_dtype[descr_text]).tobytes(order="A")
    else:
        file += bytes(draw(st.integers(0, 3)) * 150 * itemsize * n + draw(st.sampled_from([0, 1, -1])) % 7)
        valid = False if not data_valid else valid
    return file, valid and data_valid


@fuzz
@given(case=npy_header_files())
def test_npy_headers(service: Service, case: tuple[bytes, bool]) -> None:
    file, valid = case
    response = service.post("batch", file, content_type="application/x-npy")
    expected = None
    if valid:
        with io.BytesIO(file) as f:
            expected = oracle.Expected(np.ascontiguousarray(np.load(f), dtype=np.float64), None)
    service.judge("NPY: hand-written headers", "batch", response, expected)


class _Trap:
    """Unpickling this creates ``marker``: proof that the service unpickled a request."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (os.mkdir, (self.marker,))


@settings(fuzz, max_examples=max(10, EXAMPLES // 3))
@given(
    protocol=st.integers(0, pickle.HIGHEST_PROTOCOL),
    wrap=st.sampled_from(["object npy", "raw pickle", "npz"]),
    shape=st.sampled_from([(1, 10, 15), (1,), ()]),
)
def test_pickles_are_never_unpickled(
    service: Service,
    tmp_path_factory: pytest.TempPathFactory,
    protocol: int,
    wrap: str,
    shape: tuple[int, ...],
) -> None:
    marker = tmp_path_factory.mktemp("trap") / "unpickled"
    objects = np.empty(shape, dtype=object)
    objects[...] = _Trap(str(marker))
    buffer = io.BytesIO()
    if wrap == "object npy":
        np.save(buffer, objects, allow_pickle=True)
    elif wrap == "raw pickle":
        pickle.dump(objects, buffer, protocol=protocol)
    else:
        np.savez(buffer, dh=objects)
    response = service.post("batch", buffer.getvalue(), content_type="application/x-npy")
    assert response.status_code in (400, 422)
    assert not marker.exists(), "the service unpickled a request body"
    # The control: the same bytes do run code when unpickled.
    if wrap == "object npy":
        np.load(io.BytesIO(buffer.getvalue()), allow_pickle=True)
        assert marker.exists()
    service.judge("NPY: pickles inside", "batch", response, None)


# -- 11. query parameters ---------------------------------------------------------------------------
query_values = st.sampled_from(
    ["1", "1.35", "0", "-1", "nan", "NaN", "inf", "-inf", "1e400", "1e-400", "5e-324", "1e6", "1e7", "1e300",
     "", " ", "1_000", "0x10", "1,5", "１", "true", "1e", "%00", "\u0661"]
) | st.text(max_size=8)  # fmt: skip


PLAIN_DECIMAL = re.compile(r"[0-9]+(\.[0-9]+)?([eE][+-]?[0-9]+)?")


@fuzz
@given(
    data=st.data(),
    tol=query_values,
    summary=st.sampled_from([None, "true", "false", "1", "0", "yes", "perhaps", ""]),
    repeat=st.booleans(),
    route=BATCH_ROUTES,
)
def test_query_parameters(
    service: Service, data: st.DataObject, tol: str, summary: str | None, repeat: bool, route: str
) -> None:
    doc = data.draw(valid_doc(route))  # with or without a body tolerance: the query's wins
    params: list[tuple[str, str]] = [("tolerance_mm", tol)]
    if repeat:  # a repeated parameter: the last one counts
        params.append(("tolerance_mm", "1.0"))
    if summary is not None:
        params.append(("summary_only", summary))
    effective = params[1][1] if repeat else tol
    response = service.post(route, json.dumps(doc), params=params)
    record("query parameters", response.status_code)
    t = oracle.query_tolerance(effective)
    if response.status_code == 200:
        assert t is not oracle._INVALID and t is not None, (effective, response.text[:200])
        got = response.json()
        model = service.models[model_of(route)]
        want = score(model, np.asarray(doc["dh"], dtype=np.float64), t)  # type: ignore[arg-type]
        assert ("mean_mm" in got) is (summary in (None, "false", "0"))
        assert got["summary"] == want.summary.as_dict()
        assert got["tolerance_mm"] == want.tolerance_mm == t
    else:
        assert_refused(response, route)
        # A plain decimal in range with a plain boolean must have been accepted.
        assert not (
            PLAIN_DECIMAL.fullmatch(effective)
            and t is not oracle._INVALID
            and summary in (None, "true", "false", "1", "0")
        ), (effective, summary, response.text[:300])
    after = service.post("predict", service.good)
    assert after.content == service.reference


# -- 12. headers that are not the body's -------------------------------------------------------------
SANE_REQUEST_ID = re.compile(r"[A-Za-z0-9._:/+=-]{1,128}")
accepts = st.sampled_from(
    ["", "*/*", "application/x-npz", "application/x-npz;q=0", "text/html", "application/x-npz;q=abc", ",,,"]
)


@fuzz
@given(data=st.data(), route=ROUTES, accept=accepts | header_text, request_id=header_text)
def test_odd_headers(service: Service, data: st.DataObject, route: str, accept: str, request_id: str) -> None:
    body = json.dumps(data.draw(valid_doc(route)))
    response = service.post(route, body, headers={"Accept": accept, "X-Request-ID": request_id})
    record("odd Accept / X-Request-ID headers", response.status_code)
    assert response.status_code == 200, response.text[:300]
    echoed = response.headers["x-request-id"]
    assert SANE_REQUEST_ID.fullmatch(echoed)
    assert (echoed == request_id) is bool(SANE_REQUEST_ID.fullmatch(request_id))
    expected = service.expect(route, body)
    assert expected is not None
    if response.headers["content-type"] == "application/x-npz":
        assert kind(route) == "batch"
        want = score(service.models[model_of(route)], expected.dh, expected.tolerance_mm)
        with np.load(io.BytesIO(response.content), allow_pickle=False) as npz:
            np.testing.assert_array_equal(npz["mean_mm"], want.mean_mm)
            np.testing.assert_array_equal(npz["p_fail"], want.p_fail)
    else:
        service.assert_scored(route, response, expected)
    assert service.post("predict", service.good).content == service.reference


# -- 13. a request that fits another served model but not the one named ------------------------------
OTHER_ROUTE = {
    "predict": "other_predict",
    "named_predict": "other_predict",
    "batch": "other_batch",
    "named_batch": "other_batch",
    "infer": "other_infer",
    "infer_v": "other_infer_v",
}
OTHER_ROUTE |= {other: mine for mine, other in list(OTHER_ROUTE.items())}


@fuzz
@given(data=st.data(), route=ROUTES)
def test_a_request_for_another_model(service: Service, data: st.DataObject, route: str) -> None:
    """A request valid for one served model, sent to the other: a 4xx naming the expected shape,
    the study, and the model it would fit."""
    doc = data.draw(valid_doc(route))
    target = OTHER_ROUTE[route]
    body = json.dumps(doc)
    expected = service.expect(target, body)
    assert expected is None  # the oracle agrees: 10 × 15 is not 8 × 15
    response = service.post(target, body)
    service.judge("a request for another model's shape", target, response, expected)
    assert response.status_code in (400, 422), response.text[:300]
    text = response.text
    study = STUDIES[model_of(target)]
    assert f"expects {study.n_steps} steps × {study.n_columns} columns" in text, text[:400]
    assert f"study {study.name}" in text and f"that is the shape of model {model_of(route)}" in text
