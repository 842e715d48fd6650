"""The service on trained bundles of two studies, through the store: every route of every
model serves exactly what :func:`app.scoring.score` computes for the same inputs."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from app.api.main import create_app
from app.api.settings import Settings
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.scoring import outputs_of, score

from .helpers import TestClient

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance


@pytest.mark.parametrize(("name", "prefix"), [("default", "/v1"), ("default", "/v1/models/default"), ("ur10e-place", "/v1/models/ur10e-place")])
def test_served_values_equal_score_on_trained_bundles(two_study_store: Path, name: str, prefix: str) -> None:
    model = load_served_model(two_study_store, name)
    dh = sample_dh(64, 11, study=model.study)
    expected = score(model, dh, 1.0)
    with TestClient(create_app(Settings(store=two_study_store))) as client:
        manifest = client.get(f"{prefix}/model" if prefix == "/v1" else prefix).json()
        assert (manifest["name"], manifest["version"]) == (model.name, model.version)
        assert manifest["study"] == model.study.to_dict()

        for i in (0, 5):  # the single path, bit for bit
            single = client.post(f"{prefix}/predict", json={"dh": dh[i].tolist(), "tolerance_mm": 1.0}).json()
            one = score(model, dh[i : i + 1], 1.0)
            for output in OUTPUTS:
                np.testing.assert_array_equal(np.asarray(single[output.name]), getattr(one, output.name)[0])

        batch = client.post(f"{prefix}/predict/batch", json={"dh": dh.tolist(), "tolerance_mm": 1.0}).json()
        for output in OUTPUTS:
            np.testing.assert_array_equal(np.asarray(batch[output.name]), getattr(expected, output.name))
        assert batch["summary"] == expected.summary.as_dict()

        buffer = io.BytesIO()
        np.save(buffer, dh.astype(">f8"))
        npz = client.post(
            f"{prefix}/predict/batch?tolerance_mm=1.0",
            content=buffer.getvalue(),
            headers={"Content-Type": "application/x-npy", "Accept": "application/x-npz"},
        )
        with np.load(io.BytesIO(npz.content)) as arrays:
            for output in OUTPUTS:
                np.testing.assert_array_equal(arrays[output.name], getattr(expected, output.name))

        infer = client.post(
            f"/v2/models/{model.name}/infer",
            json={
                "inputs": [{"name": "dh", "shape": list(dh.shape), "datatype": "FP64", "data": dh.ravel().tolist()}],
                "parameters": {"tolerance_mm": 1.0},
                "outputs": [{"name": "p_fail"}],
            },
        ).json()
        np.testing.assert_array_equal(np.reshape(infer["outputs"][0]["data"], dh.shape[:2]), expected.p_fail)


def test_an_orientation_model_serves_its_rotations_on_every_route(orientation_store: Path) -> None:
    """The orientation outputs reach the JSON bodies, the NPZ members, OIP's tensors, the
    schema and the OpenAPI document of that model only; a bad body is a 422 problem."""
    from .helpers import assert_problem

    model = load_served_model(orientation_store)
    study = model.study
    names = [o.name for o in outputs_of(study)]
    assert {"rotvec_deg", "rotvec_std_deg", "rotation_deg"} < set(names)
    dh = sample_dh(16, 4, study=study)
    expected = score(model, dh)
    with TestClient(create_app(Settings(store=orientation_store))) as client:
        single = client.post("/v1/predict", json={"dh": dh[0].tolist()}).json()
        one = score(model, dh[:1])
        for name in names:
            np.testing.assert_array_equal(np.asarray(single[name]), getattr(one, name)[0])
        batch = client.post("/v1/predict/batch", json={"dh": dh.tolist()}).json()
        for name in names:
            np.testing.assert_array_equal(np.asarray(batch[name]), getattr(expected, name))
        buffer = io.BytesIO()
        np.save(buffer, dh)
        npz = client.post(
            "/v1/predict/batch", content=buffer.getvalue(),
            headers={"Content-Type": "application/x-npy", "Accept": "application/x-npz"},
        )  # fmt: skip
        with np.load(io.BytesIO(npz.content)) as arrays:
            assert [n for n in arrays.files if n in names] == names
            np.testing.assert_array_equal(arrays["rotvec_deg"], expected.rotvec_deg)
        infer = client.post(
            f"/v2/models/{model.name}/infer",
            json={"inputs": [{"name": "dh", "shape": list(dh.shape), "datatype": "FP64", "data": dh.ravel().tolist()}],
                  "outputs": [{"name": "rotation_deg"}]},
        ).json()  # fmt: skip
        np.testing.assert_array_equal(np.reshape(infer["outputs"][0]["data"], dh.shape[:2]), expected.rotation_deg)
        metadata = client.get(f"/v2/models/{model.name}").json()
        assert [o["name"] for o in metadata["outputs"]] == names
        schema = client.get("/v1/schema").json()
        assert [o["name"] for o in schema["outputs"]] == names
        doc = client.get("/openapi.json").json()
        fields = doc["components"]["schemas"][f"PredictResponse_{model.name}"]["properties"]
        assert {"rotvec_deg", "rotvec_std_deg", "rotation_deg"} <= set(fields)
        bad = dh[0].copy()
        column = study.columns.index("tool.z")
        bad[2, column] = 2e4  # beyond ±10 m
        body = assert_problem(client.post("/v1/predict", json={"dh": bad.tolist()}), 422, ["body", "dh", 2, column])
        assert "tool.z = 20000 mm is outside [-10000, 10000] mm" in body["detail"]
        assert_problem(client.post("/v1/predict", json={"dh": [[0.0] * study.n_columns] * study.n_steps + [[1.0]]}), 422)


def test_an_orientation_model_serves_its_rotations_as_binary_tensors_and_over_grpc(orientation_store: Path) -> None:
    """OIP's binary REST answers and gRPC's raw contents carry the study's outputs, the
    rotations among them, bit for bit those of :func:`app.scoring.score` and of the JSON
    paths (OIP's JSON tensors, /v1's batch); a subset of them can be asked for by name on
    either transport."""
    import grpc

    from app.api.proto import grpc_service_pb2 as pb
    from app.api.proto.grpc_service_pb2_grpc import GRPCInferenceServiceStub

    from .test_binary import binary_request, read_outputs
    from .test_grpc_server import free_port, infer_request, outputs

    model = load_served_model(orientation_store)
    study = model.study
    names = [o.name for o in outputs_of(study)]
    assert {"rotvec_deg", "rotvec_std_deg", "rotation_deg"} < set(names)
    dh = sample_dh(12, 5, study=study)
    expected = {o.name: np.asarray(getattr(score(model, dh), o.name), dtype=o.numpy_dtype) for o in outputs_of(study)}

    def assert_bitwise(got: dict[str, np.ndarray], want: list[str]) -> None:
        assert list(got) == want
        for name in want:
            g, e = got[name], expected[name]
            assert g.dtype == e.dtype and g.shape == e.shape and g.tobytes() == e.tobytes(), name

    port = free_port()
    infer = f"/v2/models/{model.name}/infer"
    with TestClient(create_app(Settings(store=orientation_store, grpc_port=port))) as client:
        body, headers = binary_request(dh, "FP64")  # every output as binary data
        response = client.post(infer, content=body, headers=headers)
        assert response.headers["content-type"] == "application/octet-stream"
        assert_bitwise(read_outputs(response), names)
        # the JSON paths give the same bits: OIP's JSON tensors and /v1's batch
        as_json = {"inputs": [{"name": "dh", "shape": list(dh.shape), "datatype": "FP64", "data": dh.ravel().tolist()}]}
        response = client.post(infer, json=as_json)
        assert response.headers["content-type"] == "application/json"
        assert_bitwise(read_outputs(response), names)
        v1 = client.post(f"/v1/models/{model.name}/predict/batch", json={"dh": dh.tolist()}).json()
        assert_bitwise({o.name: np.asarray(v1[o.name], dtype=o.numpy_dtype) for o in outputs_of(study)}, names)
        body, headers = binary_request(dh, "FP64", outputs=[("rotvec_deg", True), ("rotation_deg", False)])
        response = client.post(infer, content=body, headers=headers)
        assert_bitwise(read_outputs(response), ["rotvec_deg", "rotation_deg"])
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            stub = GRPCInferenceServiceStub(channel)
            metadata = stub.ModelMetadata(pb.ModelMetadataRequest(name=model.name))
            assert [t.name for t in metadata.outputs] == names
            assert [list(t.shape) for t in metadata.outputs if t.name == "rotvec_std_deg"] == [[-1, study.n_steps, 3]]
            assert_bitwise(outputs(stub.ModelInfer(infer_request(dh, "FP64", model_name=model.name))), names)
            request = infer_request(dh, "FP64", model_name=model.name)
            request.outputs.add(name="rotvec_std_deg")
            request.outputs.add(name="trajectory_pass")
            assert_bitwise(outputs(stub.ModelInfer(request)), ["rotvec_std_deg", "trajectory_pass"])
