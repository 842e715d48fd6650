"""/v1: predictions (JSON, NPY, NPZ), the manifest and the schema, and every way to get them wrong."""

from __future__ import annotations

import io
import json
from typing import Any, Literal

import numpy as np
import pytest

from app.domain.kinematics import ANGLE_COLUMNS, COLUMNS, LENGTH_COLUMNS
from app.domain.study import SPEC_STUDY
from app.scoring import ServedModel, outputs_of, score

from .. import fake
from ..conftest import MakeClient
from ..helpers import TestClient, assert_problem, nominal, perturbed

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance

ARRAYS = [output.name for output in OUTPUTS]  # response field = Scores attribute = NPZ member
RESULT_FIELDS = {"model", "tolerance_mm", "nominal_mm", *ARRAYS}


def npy(array: np.ndarray[Any, Any]) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def post_npy(client: TestClient, body: bytes, **kwargs: Any) -> Any:
    headers = {"Content-Type": "application/x-npy", **kwargs.pop("headers", {})}
    return client.post("/v1/predict/batch", content=body, headers=headers, **kwargs)


def assert_matches_score(
    body: dict[str, Any], model: ServedModel, dh: np.ndarray[Any, Any], tol: float | None
) -> None:
    expected = score(model, dh, tol)
    for field in ARRAYS:
        np.testing.assert_allclose(
            np.asarray(body[field], dtype=float), getattr(expected, field), rtol=0, atol=1e-9
        )
    assert body["tolerance_mm"] == expected.tolerance_mm
    assert body["summary"] == expected.summary.as_dict()


# --- POST /v1/predict -------------------------------------------------------------------


def test_predict_returns_every_field_for_the_nominal_trajectory(
    client: TestClient, served_model: ServedModel
) -> None:
    response = client.post("/v1/predict", json={"dh": nominal()})
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/json"
    body = response.json()
    assert set(body) == RESULT_FIELDS
    assert body["model"] == {"name": served_model.name, "version": served_model.version}
    assert body["tolerance_mm"] == served_model.tolerance_mm
    assert np.shape(body["mean_mm"]) == np.shape(body["std_mm"]) == np.shape(body["nominal_mm"]) == (10, 3)
    assert len(body["deviation_mm"]) == len(body["p_fail"]) == len(body["step_pass"]) == 10
    assert body["trajectory_pass"] is True and body["out_of_domain"] is False
    np.testing.assert_allclose(body["nominal_mm"], served_model.nominal_mm, rtol=0, atol=1e-12)


def test_predict_equals_score(client: TestClient, served_model: ServedModel) -> None:
    dh = perturbed(40, seed=3)
    for tol in (None, 0.5):
        for one in dh:
            body = client.post("/v1/predict", json={"dh": one.tolist(), "tolerance_mm": tol}).json()
            expected = score(served_model, one[None], tol)
            for field in ARRAYS:
                np.testing.assert_array_equal(np.asarray(body[field]), getattr(expected, field)[0])


def test_predict_pass_and_p_fail_follow_the_tolerance(client: TestClient) -> None:
    dh = SPEC_STUDY.nominal_dh()
    dh[:, COLUMNS.index("a2")] += 2.0  # every step ~2 mm off
    body = client.post("/v1/predict", json={"dh": dh.tolist(), "tolerance_mm": 1.0}).json()
    assert not any(body["step_pass"]) and body["trajectory_pass"] is False
    assert all(p > 0.99 for p in body["p_fail"])
    assert all(d > 1.0 for d in body["deviation_mm"])
    loose = client.post("/v1/predict", json={"dh": dh.tolist(), "tolerance_mm": 10.0}).json()
    assert all(loose["step_pass"]) and loose["trajectory_pass"] is True
    assert all(p < 0.01 for p in loose["p_fail"])
    # a step passes exactly when its deviation is within the tolerance
    for result, tol in ((body, 1.0), (loose, 10.0)):
        assert result["step_pass"] == [d <= tol for d in result["deviation_mm"]]


def test_predict_passes_out_of_domain_through(client: TestClient, served_model: ServedModel) -> None:
    far = SPEC_STUDY.nominal_dh()
    far[:, COLUMNS.index("theta2")] += 30.0
    body = client.post("/v1/predict", json={"dh": far.tolist()}).json()
    assert body["out_of_domain"] is bool(served_model.surrogate.out_of_domain(far[None])[0]) is True


def test_predict_accepts_integers_and_a_charset(client: TestClient) -> None:
    dh = np.round(SPEC_STUDY.nominal_dh()).astype(int).tolist()
    response = client.post(
        "/v1/predict",
        content=json.dumps({"dh": dh}),
        headers={"Content-Type": "application/json; charset=utf-8"},
    )
    assert response.status_code == 200, response.text


def _with(dh: list[list[Any]], t: int, j: int, value: Any) -> list[list[Any]]:
    rows = [list(row) for row in dh]
    rows[t][j] = value
    return rows


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("1.5", "valid number"),
        (True, "valid number"),
        (None, "valid number"),
        ([1.0], "valid number"),
        ({"x": 1}, "valid number"),
    ],
)
def test_predict_rejects_non_numbers_naming_the_entry(client: TestClient, value: Any, message: str) -> None:
    body = assert_problem(
        client.post("/v1/predict", json={"dh": _with(nominal(), 3, 7, value)}), 422, ["body", "dh", 3, 7]
    )
    assert message in body["errors"][0]["msg"]


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_predict_rejects_non_finite_json_literals(client: TestClient, literal: str) -> None:
    text = json.dumps({"dh": _with(nominal(), 2, 4, 0.5)}).replace("0.5", literal, 1)
    response = client.post("/v1/predict", content=text, headers={"Content-Type": "application/json"})
    body = assert_problem(response, 422, ["body", "dh", 2, 4])
    assert "finite" in body["errors"][0]["msg"]


@pytest.mark.parametrize(
    ("column", "value"),
    [(c, v) for c in ANGLE_COLUMNS for v in (360.5, -361.0)]
    + [(c, v) for c in LENGTH_COLUMNS for v in (0.0, -1.0, 10_000.5)],
)
def test_predict_rejects_out_of_range_values(client: TestClient, column: str, value: float) -> None:
    j = COLUMNS.index(column)
    body = assert_problem(
        client.post("/v1/predict", json={"dh": _with(nominal(), 5, j, value)}), 422, ["body", "dh", 5, j]
    )
    assert column in body["errors"][0]["msg"] and "is outside" in body["errors"][0]["msg"]


@pytest.mark.parametrize(
    ("column", "value"), [("theta1", 360.0), ("theta1", -360.0), ("a2", 10_000.0), ("d1", 1e-6)]
)
def test_predict_accepts_the_bounds_themselves(client: TestClient, column: str, value: float) -> None:
    response = client.post("/v1/predict", json={"dh": _with(nominal(), 0, COLUMNS.index(column), value)})
    assert response.status_code == 200, response.text


@pytest.mark.parametrize(
    ("dh", "loc"),
    [
        (nominal()[:9], ["body", "dh"]),
        ([*nominal(), nominal()[0]], ["body", "dh"]),
        ([row[:14] for row in nominal()], ["body", "dh"]),
        ([*nominal()[:9], [*nominal()[9], 1.0]], ["body", "dh", 9]),
        ([nominal()], ["body", "dh", 0, 0]),
        ("dh", ["body", "dh"]),
        (nominal()[0], ["body", "dh", 0]),
    ],
)
def test_predict_rejects_wrong_shapes(client: TestClient, dh: Any, loc: list[Any]) -> None:
    assert_problem(client.post("/v1/predict", json={"dh": dh}), 422, loc)


@pytest.mark.parametrize("dh", [nominal()[:9], [row[:14] for row in nominal()], [*nominal(), nominal()[0]]])
def test_a_wrong_shape_names_the_expected_one_and_the_study(client: TestClient, dh: Any) -> None:
    for body in ({"dh": dh}, {"dh": dh, "tolerance_mm": None}):  # the fast path and the model's
        problem = assert_problem(client.post("/v1/predict", json=body), 422, ["body", "dh"])
        assert "10 steps × 15 columns" in problem["detail"] and "study ur5-paper" in problem["detail"]


@pytest.mark.parametrize(
    ("tolerance", "message"),
    [(0, "greater than 0"), (-1.0, "greater than 0"), ("1", "valid number"), (True, "valid number")],
)
def test_predict_rejects_bad_tolerances(client: TestClient, tolerance: Any, message: str) -> None:
    body = assert_problem(
        client.post("/v1/predict", json={"dh": nominal(), "tolerance_mm": tolerance}),
        422,
        ["body", "tolerance_mm"],
    )
    assert message in body["errors"][0]["msg"]


@pytest.mark.parametrize("literal", ["NaN", "Infinity"])
def test_predict_rejects_non_finite_tolerances(client: TestClient, literal: str) -> None:
    text = json.dumps({"dh": nominal(), "tolerance_mm": 1.0}).replace(
        '"tolerance_mm": 1.0', f'"tolerance_mm": {literal}'
    )
    response = client.post("/v1/predict", content=text, headers={"Content-Type": "application/json"})
    assert_problem(response, 422, ["body", "tolerance_mm"])


def test_predict_rejects_unknown_and_missing_fields(client: TestClient) -> None:
    body = assert_problem(
        client.post("/v1/predict", json={"dh": nominal(), "tolerance": 1.0}), 422, ["body", "tolerance"]
    )
    assert "Extra inputs" in body["errors"][0]["msg"]
    assert_problem(client.post("/v1/predict", json={"tolerance_mm": 1.0}), 422, ["body", "dh"])
    assert_problem(client.post("/v1/predict", json=[nominal()]), 422, ["body"])


@pytest.mark.parametrize("text", ["", "{", '{"dh": [1, 2', "not json", '{"dh": 1} trailing', "\xff"])
def test_predict_rejects_malformed_json_with_400(client: TestClient, text: str) -> None:
    response = client.post(
        "/v1/predict", content=text.encode("latin-1"), headers={"Content-Type": "application/json"}
    )
    body = assert_problem(response, 400)
    assert body["title"] == "Malformed JSON"


@pytest.mark.parametrize(
    "content_type", [None, "text/plain", "application/x-www-form-urlencoded", "application/x-npy"]
)
def test_predict_rejects_other_content_types_with_415(client: TestClient, content_type: str | None) -> None:
    headers = {"Content-Type": content_type} if content_type else {}
    response = client.post("/v1/predict", content=json.dumps({"dh": nominal()}), headers=headers)
    assert_problem(response, 415, ["header", "content-type"])


def test_predict_refuses_bodies_over_the_limit(make_client: MakeClient) -> None:
    with make_client(max_body_bytes=800) as client:
        response = client.post("/v1/predict", json={"dh": nominal()})  # ~900 bytes
        body = assert_problem(response, 413, ["body"])
        assert "800 bytes" in body["detail"]
        # the server goes on serving
        assert client.get("/v1/schema").status_code == 200


def test_predict_refuses_streamed_bodies_over_the_limit(make_client: MakeClient) -> None:
    """Without Content-Length (chunked), the bytes are counted as they arrive."""
    chunks_sent = []

    def chunks() -> Any:
        for i in range(100):
            chunks_sent.append(i)
            yield b" " * 100

    with make_client(max_body_bytes=1000) as client:
        response = client.post("/v1/predict", content=chunks(), headers={"Content-Type": "application/json"})
        assert_problem(response, 413, ["body"])
        assert "content-length" not in {k.lower() for k in response.request.headers}


def test_predict_is_503_until_a_model_loads(make_client: MakeClient) -> None:
    with make_client(source=fake.failing("store is empty")) as client:
        response = client.post("/v1/predict", json={"dh": nominal()})
        body = assert_problem(response, 503)
        assert body["detail"] == "model not ready: RuntimeError: store is empty"
        assert response.headers["retry-after"]
        assert_problem(client.post("/v1/predict/batch", json={"dh": [nominal()]}), 503)
        assert_problem(client.get("/v1/model"), 503)
        assert_problem(client.get("/v1/schema"), 503)  # the schema is the model's study


# --- POST /v1/predict/batch -------------------------------------------------------------


def test_batch_json_equals_score(client: TestClient, served_model: ServedModel) -> None:
    dh = perturbed(300, seed=1)
    for tol in (None, 0.8):
        response = client.post("/v1/predict/batch", json={"dh": dh.tolist(), "tolerance_mm": tol})
        assert response.status_code == 200, response.text
        body = response.json()
        assert set(body) == RESULT_FIELDS | {"summary"}
        assert np.shape(body["mean_mm"]) == (300, 10, 3)
        assert np.shape(body["step_pass"]) == (300, 10)
        assert np.shape(body["out_of_domain"]) == np.shape(body["trajectory_pass"]) == (300,)
        assert np.shape(body["nominal_mm"]) == (10, 3)
        assert_matches_score(body, served_model, dh, tol)
    assert 0 < body["summary"]["failures"] < 300  # the tight tolerance fails some, not all


def test_batch_summary_is_consistent(client: TestClient) -> None:
    dh = perturbed(200, seed=2)
    body = client.post("/v1/predict/batch", json={"dh": dh.tolist(), "tolerance_mm": 0.8}).json()
    summary = body["summary"]
    failures = sum(not passed for passed in body["trajectory_pass"])
    assert summary["n"] == 200 and summary["failures"] == failures
    assert summary["pf"] == pytest.approx(failures / 200) and summary["reliability"] == pytest.approx(
        1 - failures / 200
    )
    low, high = summary["pf_ci95"]
    assert low <= summary["pf"] <= high
    assert body["trajectory_pass"] == [all(steps) for steps in body["step_pass"]]


def test_batch_summary_only(client: TestClient, served_model: ServedModel) -> None:
    dh = perturbed(50, seed=4)
    for accept in ("application/json", "application/x-npz"):
        response = client.post(
            "/v1/predict/batch?summary_only=true", json={"dh": dh.tolist()}, headers={"Accept": accept}
        )
        assert response.headers["content-type"] == "application/json"
        assert response.json() == {
            "model": {"name": served_model.name, "version": served_model.version},
            "tolerance_mm": served_model.tolerance_mm,
            "summary": score(served_model, dh).summary.as_dict(),
        }


@pytest.mark.parametrize("dtype", ["<f8", ">f8", "<f4", ">f4"])
@pytest.mark.parametrize("order", ["C", "F"])
def test_batch_npy_round_trip(
    client: TestClient, served_model: ServedModel, dtype: str, order: Literal["C", "F"]
) -> None:
    dh = np.asarray(perturbed(64, seed=5), dtype=dtype, order=order)
    response = post_npy(client, npy(dh), params={"tolerance_mm": 0.9})
    assert response.status_code == 200, response.text
    assert_matches_score(response.json(), served_model, dh.astype(np.float64), 0.9)


@pytest.mark.parametrize("dtype", ["<f8", ">f4"])
def test_batch_npz_round_trip(client: TestClient, served_model: ServedModel, dtype: str) -> None:
    dh = perturbed(32, seed=6).astype(dtype)
    response = post_npy(client, npy(dh), headers={"Accept": "application/x-npz"})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/x-npz"
    with np.load(io.BytesIO(response.content), allow_pickle=False) as npz:
        header = json.loads(npz["header"].tobytes())
        expected = score(served_model, dh.astype(np.float64))
        assert header == {
            "model": {"name": served_model.name, "version": served_model.version},
            "tolerance_mm": served_model.tolerance_mm,
            "summary": expected.summary.as_dict(),
        }
        assert set(npz.files) == set(ARRAYS) | {"nominal_mm", "header"}
        for output in OUTPUTS:
            assert npz[output.name].shape == getattr(expected, output.name).shape
            assert npz[output.name].dtype == output.numpy_dtype
            np.testing.assert_allclose(npz[output.name], getattr(expected, output.name), rtol=0, atol=1e-9)
        np.testing.assert_array_equal(npz["nominal_mm"], served_model.nominal_mm)


def test_batch_npz_from_json_and_accept_with_q(client: TestClient) -> None:
    dh = perturbed(3, seed=7).tolist()
    response = client.post(
        "/v1/predict/batch", json={"dh": dh}, headers={"Accept": "application/json;q=0.5, application/x-npz"}
    )
    assert response.headers["content-type"] == "application/x-npz"
    refused = client.post("/v1/predict/batch", json={"dh": dh}, headers={"Accept": "application/x-npz;q=0"})
    assert refused.headers["content-type"] == "application/json"


def test_batch_rejects_bad_npy(client: TestClient) -> None:
    good = perturbed(2)
    cases: list[tuple[bytes, int, list[Any] | None, str]] = [
        (b"not an npy file", 400, ["body"], "not a valid NPY"),
        (npy(good)[:-8], 400, ["body"], "promises"),
        (npy(good) + b"\0" * 8, 400, ["body"], "promises"),
        (npy(good.astype(np.int64)), 422, ["body", "dtype"], "float32 or float64"),
        (npy(good.astype(np.float16)), 422, ["body", "dtype"], "float32 or float64"),
        (npy(good.astype(np.complex128)), 422, ["body", "dtype"], "float32 or float64"),
        (npy(good[:, :, :14]), 422, ["body", "shape"], "10 steps × 15 columns"),
        (npy(good[0]), 422, ["body", "shape"], "(N, 10, 15) for study ur5-paper"),
        (npy(np.zeros((0, 10, 15))), 422, ["body", "shape", 0], "empty"),
    ]
    for body, status, loc, message in cases:
        problem = assert_problem(post_npy(client, body), status, loc)
        assert message in problem["detail"] or message in problem["errors"][0]["msg"], problem


def test_batch_rejects_pickled_object_arrays(client: TestClient) -> None:
    objects = np.empty((1, 10, 15), dtype=object)
    objects[:] = 1.0
    buffer = io.BytesIO()
    np.save(buffer, objects, allow_pickle=True)
    problem = assert_problem(post_npy(client, buffer.getvalue()), 422, ["body", "dtype"])
    assert "'|O'" in problem["errors"][0]["msg"]


def test_batch_npy_rejects_non_finite_and_out_of_range(client: TestClient) -> None:
    dh = perturbed(4)
    dh[2, 3, COLUMNS.index("theta5")] = np.nan
    dh[3, 0, COLUMNS.index("d4")] = -5.0
    problem = assert_problem(post_npy(client, npy(dh)), 422)
    locs = [e["loc"] for e in problem["errors"]]
    assert locs == [["body", 2, 3, COLUMNS.index("theta5")], ["body", 3, 0, COLUMNS.index("d4")]]
    assert "finite" in problem["errors"][0]["msg"] and "is outside" in problem["errors"][1]["msg"]


def test_batch_json_errors_name_the_trajectory(client: TestClient) -> None:
    dh = perturbed(3).tolist()
    dh[1][4][0] = "x"
    assert_problem(client.post("/v1/predict/batch", json={"dh": dh}), 422, ["body", "dh", 1, 4, 0])
    dh[1][4][0] = 720.0
    assert_problem(client.post("/v1/predict/batch", json={"dh": dh}), 422, ["body", "dh", 1, 4, 0])
    assert_problem(client.post("/v1/predict/batch", json={"dh": []}), 422, ["body", "dh"])
    assert_problem(client.post("/v1/predict/batch", json={"dh": nominal()}), 422, ["body", "dh", 0, 0])


def test_the_query_tolerance_overrides_the_body_s(client: TestClient, served_model: ServedModel) -> None:
    dh = perturbed(20, seed=2)
    for summary_only in ("false", "true"):
        response = client.post(
            f"/v1/predict/batch?tolerance_mm=0.8&summary_only={summary_only}",
            json={"dh": dh.tolist(), "tolerance_mm": 2.0},
        )
        assert response.status_code == 200, response.text
        body = response.json()
        assert body["tolerance_mm"] == 0.8  # the response says which one was applied
        assert body["summary"] == score(served_model, dh, 0.8).summary.as_dict()


@pytest.mark.parametrize(
    "query", ["tolerance_mm=0", "tolerance_mm=-2", "tolerance_mm=nan", "tolerance_mm=inf", "tolerance_mm=x"]
)
def test_batch_rejects_bad_query_tolerances(client: TestClient, query: str) -> None:
    assert_problem(post_npy(client, npy(perturbed(1)), params=query), 422, ["query", "tolerance_mm"])


def test_batch_rejects_bad_summary_only(client: TestClient) -> None:
    response = client.post("/v1/predict/batch?summary_only=perhaps", json={"dh": [nominal()]})
    assert_problem(response, 422, ["query", "summary_only"])


def test_batch_limits(make_client: MakeClient) -> None:
    with make_client(max_batch_json=5, max_batch_npy=7) as client:
        assert client.post("/v1/predict/batch", json={"dh": perturbed(5).tolist()}).status_code == 200
        problem = assert_problem(
            client.post("/v1/predict/batch", json={"dh": perturbed(6).tolist()}), 413, ["body", "dh"]
        )
        assert "ATGP_MAX_BATCH_JSON" in problem["detail"]
        assert post_npy(client, npy(perturbed(7))).status_code == 200
        problem = assert_problem(post_npy(client, npy(perturbed(8))), 413, ["body", "shape", 0])
        assert "ATGP_MAX_BATCH_NPY" in problem["detail"]


def test_npy_limit_is_checked_from_the_header_alone(make_client: MakeClient) -> None:
    """A header promising 10**12 trajectories is refused before any data is read."""
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buffer, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 10, 15)}
    )
    with make_client(max_batch_npy=100) as client:
        assert_problem(post_npy(client, buffer.getvalue()), 413, ["body", "shape", 0])


def test_batch_body_limit_and_content_types(make_client: MakeClient) -> None:
    with make_client(max_body_bytes=10_000) as client:
        assert_problem(post_npy(client, npy(perturbed(10))), 413, ["body"])  # 12 kB
        response = client.post("/v1/predict/batch", content=b"a,b", headers={"Content-Type": "text/csv"})
        assert_problem(response, 415, ["header", "content-type"])


def test_default_limits_allow_the_promised_batches(settings: Any) -> None:
    """≥ 10,000 JSON and ≥ 100,000 NPY trajectories fit the default limits."""
    assert settings.max_batch_json >= 10_000 and settings.max_batch_npy >= 100_000
    assert settings.max_body_bytes >= 100_000 * 10 * 15 * 8 + 128
    json_size = len(json.dumps({"dh": perturbed(100).tolist()})) * 100
    assert settings.max_body_bytes >= json_size


# --- GET /v1/model, /v1/schema ------------------------------------------------------------


def test_model_returns_the_manifest(client: TestClient, served_model: ServedModel) -> None:
    response = client.get("/v1/model")
    assert response.status_code == 200
    body = response.json()
    for key in ("name", "version", "created", "study", "config", "schema", "nominal_mm", "tolerance_mm", "training"):
        assert key in body
    assert (body["name"], body["version"]) == (served_model.name, served_model.version)
    assert body["study"] == served_model.study.to_dict()
    np.testing.assert_allclose(
        body["nominal_mm"], served_model.nominal_mm
    )  # an array in the manifest, JSON here
    assert body["training"] == {
        "target_labels": 0,
        "seconds": 0.0,
        "pf_mcs": 0.0135,
        "pool": {"size": 40, "source": "file"},
        "labels": {"source": "command", "measured": 12},
    }  # how many were measured, never by what command or from which file
    assert "provenance" not in body
    text = response.text
    assert "/home/cell" not in text and "/opt/cell" not in text and "10.0.3.7" not in text


def test_model_reports_the_tolerance_override(make_client: MakeClient) -> None:
    with make_client(tolerance_mm=2.5) as client:
        assert client.get("/v1/model").json()["tolerance_mm"] == 2.5
        assert client.post("/v1/predict", json={"dh": nominal()}).json()["tolerance_mm"] == 2.5


def test_schema(client: TestClient, served_model: ServedModel) -> None:
    body = client.get("/v1/schema").json()
    assert body["model"] == {"name": served_model.name, "version": served_model.version}
    assert body["study"] == "ur5-paper"
    columns = body["input"]["columns"]
    assert [c["name"] for c in columns] == list(COLUMNS)
    units = {c["name"]: c["unit"] for c in columns}
    assert all(units[c] == "deg" for c in ANGLE_COLUMNS) and all(units[c] == "mm" for c in LENGTH_COLUMNS)
    a2 = columns[COLUMNS.index("a2")]
    assert (a2["min"], a2["max"], a2["min_exclusive"], a2["max_exclusive"]) == (0.0, 10_000.0, True, False)
    assert body["input"]["shape"] == [10, 15] and body["input"]["batch_shape"] == ["N", 10, 15]
    assert [o["name"] for o in body["outputs"]] == ARRAYS
    assert body["outputs"][0] == {
        "name": "mean_mm",
        "dtype": "float64",
        "shape": ["N", 10, 3],
        "meaning": OUTPUTS[0].meaning,
    }


@pytest.mark.slow
def test_the_default_limits_serve_10000_json_and_100000_npy_trajectories(client: TestClient) -> None:
    dh = perturbed(100_000, seed=12)
    response = client.post("/v1/predict/batch?summary_only=true", json={"dh": dh[:10_000].tolist()})
    assert response.status_code == 200 and response.json()["summary"]["n"] == 10_000
    response = post_npy(client, npy(dh.astype(np.float32)), params={"summary_only": "true"})
    assert response.status_code == 200 and response.json()["summary"]["n"] == 100_000
