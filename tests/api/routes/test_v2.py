"""The Open Inference Protocol (KServe V2) routes, driven as KServe and Triton clients drive them."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY
from app.scoring import ServedModel, outputs_of, score

from .. import fake
from ..conftest import MakeClient
from ..fake import NAME
from ..helpers import TestClient, nominal, perturbed

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance

INFER = f"/v2/models/{NAME}/infer"


def tensor(dh: np.ndarray[Any, Any], datatype: str = "FP32", *, nested: bool = False) -> dict[str, Any]:
    data = dh.tolist() if nested else dh.ravel().tolist()
    return {"name": "dh", "shape": list(dh.shape), "datatype": datatype, "data": data}


def assert_oip_error(response: Any, status: int, *fragments: str) -> str:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/json"
    body = response.json()
    assert set(body) == {"error"}
    for fragment in fragments:
        assert fragment in body["error"], body["error"]
    message: str = body["error"]
    return message


def test_health(client: TestClient, served_model: ServedModel) -> None:
    assert client.get("/v2/health/live").json() == {"live": True}
    ready = client.get("/v2/health/ready")
    assert ready.status_code == 200
    body = ready.json()
    assert body["ready"] is True and body["reason"] is None
    assert body["model"] == {"name": served_model.name, "version": served_model.version}
    assert body["last_reload"]["ok"] is True and body["last_reload"]["trigger"] == "startup"


def test_not_ready_is_live_but_503(make_client: MakeClient) -> None:
    with make_client(source=fake.failing("BundleNotFound: nothing in model_store")) as client:
        assert client.get("/v2/health/live").status_code == 200
        ready = client.get("/v2/health/ready")
        assert ready.status_code == 503
        body = ready.json()
        assert body["ready"] is False and body["model"] is None
        assert "nothing in model_store" in body["reason"]
        assert body["last_reload"]["ok"] is False and "nothing in model_store" in body["last_reload"]["error"]
        assert_oip_error(client.get(f"/v2/models/{NAME}/ready"), 503, "not ready", "nothing in model_store")
        assert_oip_error(client.post(INFER, json={"inputs": [tensor(perturbed(1))]}), 503, "not ready")


def test_server_metadata(client: TestClient) -> None:
    assert client.get("/v2").json() == {"name": "ur5-atgp", "version": "0.1.0", "extensions": ["binary_tensor_data", "model_repository"]}


def test_model_metadata_and_readiness(client: TestClient, served_model: ServedModel) -> None:
    metadata = client.get(f"/v2/models/{NAME}").json()
    assert metadata["name"] == NAME and metadata["versions"] == [served_model.version]
    assert metadata["inputs"] == [{"name": "dh", "datatype": "FP64", "shape": [-1, 10, 15]}]
    outputs = {o["name"]: o for o in metadata["outputs"]}
    assert outputs["mean_mm"] == {"name": "mean_mm", "datatype": "FP64", "shape": [-1, 10, 3]}
    assert outputs["step_pass"] == {"name": "step_pass", "datatype": "BOOL", "shape": [-1, 10]}
    assert outputs["trajectory_pass"] == {"name": "trajectory_pass", "datatype": "BOOL", "shape": [-1]}
    assert [o["name"] for o in metadata["outputs"]] == [o.name for o in OUTPUTS]
    assert client.get(f"/v2/models/{NAME}/ready").json() == {"name": NAME, "ready": True}
    versioned = f"/v2/models/{NAME}/versions/{served_model.version}"
    assert client.get(versioned).json() == metadata
    assert client.get(versioned + "/ready").status_code == 200


@pytest.mark.parametrize(
    "path", ["/v2/models/other", "/v2/models/other/ready", f"/v2/models/{NAME}/versions/v0/ready"]
)
def test_unknown_models_are_404(client: TestClient, path: str) -> None:
    assert_oip_error(client.get(path), 404, "unknown", "this server serves")


def test_infer_as_a_triton_client_sends_it(client: TestClient, served_model: ServedModel) -> None:
    dh = perturbed(2, seed=8).astype(np.float32)
    request = {
        "id": "42",
        "inputs": [tensor(dh, "FP32")],
        "outputs": [{"name": "mean_mm", "parameters": {"binary_data": False}}],
    }
    response = client.post(INFER, json=request)
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["id"] == "42" and body["model_name"] == NAME and body["model_version"] == served_model.version
    assert [o["name"] for o in body["outputs"]] == ["mean_mm"]
    (output,) = body["outputs"]
    assert output["shape"] == [2, 10, 3] and output["datatype"] == "FP64" and len(output["data"]) == 60
    expected = score(served_model, dh.astype(np.float64))
    np.testing.assert_allclose(
        np.reshape(output["data"], output["shape"]), expected.mean_mm, rtol=0, atol=1e-9
    )


def test_infer_returns_every_output_equal_to_score(client: TestClient, served_model: ServedModel) -> None:
    dh = perturbed(25, seed=9)
    body = client.post(
        INFER, json={"inputs": [tensor(dh, "FP64")], "parameters": {"tolerance_mm": 0.8}}
    ).json()
    expected = score(served_model, dh, 0.8)
    assert body["parameters"] == {"tolerance_mm": 0.8}
    outputs = {o["name"]: o for o in body["outputs"]}
    assert list(outputs) == [o.name for o in OUTPUTS]
    for name, output in outputs.items():
        want = np.asarray(getattr(expected, name))
        assert output["shape"] == list(want.shape)
        assert output["datatype"] == ("BOOL" if want.dtype == bool else "FP64")
        np.testing.assert_allclose(np.reshape(output["data"], output["shape"]), want, rtol=0, atol=1e-9)
    # pass and p_fail agree with the tolerance as score() has them
    assert np.array_equal(np.reshape(outputs["step_pass"]["data"], (25, 10)), expected.deviation_mm <= 0.8)
    assert body["id"]  # a request without id gets the request id


def test_infer_accepts_nested_data_and_versioned_paths(client: TestClient, served_model: ServedModel) -> None:
    dh = perturbed(3, seed=10)
    flat = client.post(INFER, json={"inputs": [tensor(dh, "FP64")]}).json()
    nested = client.post(
        f"/v2/models/{NAME}/versions/{served_model.version}/infer",
        json={"inputs": [tensor(dh, "FP64", nested=True)]},
    ).json()
    assert [o["data"] for o in flat["outputs"]] == [o["data"] for o in nested["outputs"]]


def test_infer_without_content_type(client: TestClient) -> None:
    """Triton's client does not always label its JSON."""
    import json

    response = client.post(INFER, content=json.dumps({"inputs": [tensor(perturbed(1))]}))
    assert response.status_code == 200, response.text


def test_infer_echoes_the_id_and_outputs_in_the_requested_order(client: TestClient) -> None:
    request = {
        "id": "abc",
        "inputs": [tensor(perturbed(1))],
        "outputs": [{"name": "step_pass"}, {"name": "p_fail"}, {"name": "step_pass"}],
    }
    body = client.post(INFER, json=request).json()
    assert body["id"] == "abc" and [o["name"] for o in body["outputs"]] == ["step_pass", "p_fail"]


@pytest.mark.parametrize(
    ("change", "fragments"),
    [
        ({"inputs": []}, ["inputs"]),
        ({"inputs": [{**tensor(perturbed(1)), "name": "x"}]}, ["exactly one input", "'dh'"]),
        ({"inputs": [tensor(perturbed(1)), tensor(perturbed(1))]}, ["exactly one input"]),
        ({"inputs": [{**tensor(perturbed(1)), "datatype": "INT64"}]}, ["datatype", "FP32 or FP64"]),
        ({"inputs": [{**tensor(perturbed(1)), "shape": [1, 150]}]}, ["shape must be [N, 10, 15]", "ur5-paper"]),
        ({"inputs": [{**tensor(perturbed(1)), "shape": [1, 8, 15]}]}, ["10 steps × 15 columns", "model ur10e-place"]),
        ({"inputs": [{**tensor(perturbed(1)), "shape": [2, 10, 15]}]}, ["does not match shape"]),
        ({"inputs": [{**tensor(perturbed(1)), "shape": [0, 10, 15], "data": []}]}, ["empty"]),
        ({"inputs": [{**tensor(perturbed(1)), "data": ["1"] * 150}]}, ["inputs[0].data[0]", "valid number"]),
        ({"inputs": [{**tensor(perturbed(1)), "data": [None] * 150}]}, ["inputs[0].data[0]"]),
        ({"inputs": [{**tensor(perturbed(2), nested=True), "shape": [3, 10, 15]}]}, ["does not match shape"]),
        (
            {"inputs": [{**tensor(perturbed(1), nested=True), "data": [[[1.0] * 15] * 9]}]},
            ["inputs[0].data[0]"],
        ),
        (
            {"inputs": [{**tensor(perturbed(1)), "data": [400.0] + [1.0] * 149}]},
            ["inputs[0].data[0]", "theta1", "is outside"],
        ),
        ({"parameters": {"tolerance_mm": -1}}, ["parameters.tolerance_mm", "greater than 0"]),
        ({"parameters": {"tolerance_mm": "1"}}, ["parameters.tolerance_mm"]),
        ({"outputs": [{"name": "nope"}]}, ["unknown outputs", "nope"]),
        # the orientation outputs of a model without an orientation tolerance
        (
            {"outputs": [{"name": "rotvec_deg"}, {"name": "p_fail"}]},
            ["unknown outputs ['rotvec_deg']", "rotvec_deg: only a study with orientation_tolerance_deg"],
        ),
        (
            {"outputs": [{"name": "rotvec_std_deg"}, {"name": "rotation_deg"}]},
            ["unknown outputs ['rotvec_std_deg', 'rotation_deg']", "rotvec_std_deg, rotation_deg: only a study with"],
        ),
        ({"extra": 1}, ["extra", "not permitted"]),
    ],
)
def test_infer_errors_are_400_with_a_message(
    client: TestClient, change: dict[str, Any], fragments: list[str]
) -> None:
    request = {"inputs": [tensor(perturbed(1))], **change}
    assert_oip_error(client.post(INFER, json=request), 400, *fragments)


def test_infer_non_finite_json(client: TestClient) -> None:
    text = (
        '{"inputs": [{"name": "dh", "shape": [1, 10, 15], "datatype": "FP64", "data": [NaN'
        + ", 1.0" * 149
        + "]}]}"
    )
    assert_oip_error(client.post(INFER, content=text), 400, "inputs[0].data[0]", "finite")


def test_infer_malformed_and_unsupported(client: TestClient) -> None:
    assert_oip_error(
        client.post(INFER, content=b"{", headers={"Content-Type": "application/json"}), 400, "JSON"
    )
    assert_oip_error(
        client.post(INFER, content=b"x", headers={"Content-Type": "text/plain"}), 415, "Content-Type"
    )
    binary = client.post(INFER, content=b"{}", headers={"Inference-Header-Content-Length": "3"})
    assert_oip_error(binary, 400, "Inference-Header-Content-Length is 3 bytes, beyond the body's 2")
    assert_oip_error(
        client.post("/v2/models/other/infer", json={"inputs": [tensor(perturbed(1))]}), 404, "unknown model"
    )


def test_infer_limits(make_client: MakeClient) -> None:
    with make_client(max_batch_json=3) as client:
        response = client.post(INFER, json={"inputs": [tensor(perturbed(4))]})
        assert_oip_error(response, 413, "ATGP_MAX_BATCH_JSON")
    with make_client(max_body_bytes=5_000) as client:
        response = client.post(INFER, json={"inputs": [tensor(perturbed(3))]})
        assert_oip_error(response, 413, "ATGP_MAX_BODY_BYTES")


def test_v2_route_errors_use_the_oip_body(client: TestClient) -> None:
    assert_oip_error(client.get("/v2/nope"), 404, "no route")
    assert_oip_error(client.delete(INFER), 405, "not allowed")


def test_nominal_passes(client: TestClient) -> None:
    dh = np.asarray([nominal()])
    body = client.post(
        INFER, json={"inputs": [tensor(dh, "FP64")], "outputs": [{"name": "trajectory_pass"}]}
    ).json()
    assert body["outputs"][0]["data"] == [True]


def test_the_repository_index_takes_no_body_or_json(client: TestClient) -> None:
    assert len(client.post("/v2/repository/index").json()) == 2  # tritonclient's: empty, no Content-Type
    assert_oip_error(client.post("/v2/repository/index", content=b" ", headers={"Content-Type": "application/json"}), 400)
    assert_oip_error(client.post("/v2/repository/index", content=b"\n"), 400)
