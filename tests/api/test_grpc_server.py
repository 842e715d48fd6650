"""OIP over gRPC, in process: the app's lifespan serves it beside REST on a free port, and
these tests call it through the generated stub, as any gRPC client would (Triton's own
client against a real server: tests/api/test_clients.py)."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from app.api.grpc_server import SCOPES
from app.api.proto import grpc_service_pb2 as pb
from app.api.proto.grpc_service_pb2_grpc import GRPCInferenceServiceStub
from app.domain.study import SPEC_STUDY
from app.scoring import ServedModel, outputs_of, score

from . import fake
from .conftest import MakeClient
from .fake import NAME, OTHER
from .helpers import TestClient, perturbed, write_keys

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance


def metadata(key: str) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {key}"),)  # gRPC metadata keys are lower case


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


class Served:
    """A running app (REST through ``rest``) and a stub on its gRPC port."""

    def __init__(self, rest: TestClient, stub: GRPCInferenceServiceStub) -> None:
        self.rest, self.stub = rest, stub


@pytest.fixture
def serve(make_client: MakeClient) -> Iterator[Any]:
    opened: list[tuple[TestClient, grpc.Channel]] = []

    def start(**settings: Any) -> Served:
        port = free_port()
        rest = make_client(grpc_port=port, **settings)
        rest.__enter__()
        channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=[("grpc.max_send_message_length", -1)])
        opened.append((rest, channel))
        return Served(rest, GRPCInferenceServiceStub(channel))

    yield start
    for rest, channel in opened:
        channel.close()
        rest.__exit__(None, None, None)


def infer_request(dh: np.ndarray[Any, Any], datatype: str = "FP32", *, typed: bool = False, **fields: Any) -> pb.ModelInferRequest:
    array = np.ascontiguousarray(dh, dtype={"FP32": "<f4", "FP64": "<f8"}.get(datatype, "<f4"))
    tensor = pb.ModelInferRequest.InferInputTensor(name="dh", datatype=datatype, shape=list(dh.shape))
    request = pb.ModelInferRequest(model_name=fields.pop("model_name", NAME), inputs=[tensor], **fields)
    if typed:
        getattr(request.inputs[0].contents, f"{datatype.lower()}_contents").extend(array.ravel().tolist())
    else:
        request.raw_input_contents.append(array.tobytes())
    return request


def outputs(response: pb.ModelInferResponse) -> dict[str, np.ndarray[Any, Any]]:
    dtypes = {"FP64": "<f8", "BOOL": "|b1"}
    return {
        o.name: np.frombuffer(raw, dtype=dtypes[o.datatype]).reshape(list(o.shape))
        for o, raw in zip(response.outputs, response.raw_output_contents, strict=True)
    }


def code_of(call: Any) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code(), info.value.details()


def test_health_and_metadata(serve: Any, served_model: ServedModel) -> None:
    s = serve()
    assert s.stub.ServerLive(pb.ServerLiveRequest()).live
    assert s.stub.ServerReady(pb.ServerReadyRequest()).ready
    meta = s.stub.ServerMetadata(pb.ServerMetadataRequest())
    assert (meta.name, list(meta.extensions)) == ("ur5-atgp", ["binary_tensor_data", "model_repository"])
    model = s.stub.ModelMetadata(pb.ModelMetadataRequest(name=NAME))
    rest = s.rest.get(f"/v2/models/{NAME}").json()
    assert (model.name, list(model.versions), model.platform) == (rest["name"], rest["versions"], rest["platform"])
    as_dicts = [{"name": t.name, "datatype": t.datatype, "shape": list(t.shape)} for t in model.outputs]
    assert as_dicts == rest["outputs"] and [o.name for o in model.outputs] == [o.name for o in OUTPUTS]
    assert s.stub.ModelReady(pb.ModelReadyRequest(name=OTHER)).ready
    assert s.stub.ModelReady(pb.ModelReadyRequest(name=NAME, version=served_model.version)).ready
    code, details = code_of(lambda: s.stub.ModelReady(pb.ModelReadyRequest(name=NAME, version="v0")))
    assert code == grpc.StatusCode.NOT_FOUND and "unknown version 'v0'" in details
    code, details = code_of(lambda: s.stub.ModelMetadata(pb.ModelMetadataRequest(name="nope")))
    assert code == grpc.StatusCode.NOT_FOUND and "this server serves" in details


@pytest.mark.parametrize("datatype", ["FP32", "FP64"])
@pytest.mark.parametrize("typed", [False, True])
def test_infer_raw_and_typed_equals_score_and_rest_bit_for_bit(
    serve: Any, served_model: ServedModel, datatype: str, typed: bool
) -> None:
    s = serve()
    dh = perturbed(30, seed=7).astype({"FP32": np.float32, "FP64": np.float64}[datatype])
    response = s.stub.ModelInfer(infer_request(dh, datatype, typed=typed, id="g-1"))
    assert (response.model_name, response.model_version, response.id) == (NAME, served_model.version, "g-1")
    assert response.parameters["tolerance_mm"].double_param == served_model.tolerance_mm
    got = outputs(response)
    want = score(served_model, dh.astype(np.float64))
    assert list(got) == [o.name for o in OUTPUTS]
    for o in OUTPUTS:
        expected = np.asarray(getattr(want, o.name), dtype=o.numpy_dtype)
        assert got[o.name].shape == expected.shape and got[o.name].tobytes() == expected.tobytes(), o.name
    v1 = s.rest.post(f"/v1/models/{NAME}/predict/batch", json={"dh": dh.astype(np.float64).tolist()}).json()
    assert np.asarray(v1["mean_mm"]).tobytes() == got["mean_mm"].tobytes()


def test_infer_outputs_tolerance_and_another_model(serve: Any) -> None:
    s = serve()
    request = infer_request(perturbed(3), "FP64", parameters={"tolerance_mm": pb.InferParameter(double_param=0.5)})
    request.outputs.add(name="step_pass")
    request.outputs.add(name="p_fail")
    response = s.stub.ModelInfer(request)
    assert [o.name for o in response.outputs] == ["step_pass", "p_fail"] and response.id  # an id is made
    assert response.parameters["tolerance_mm"].double_param == 0.5
    other = np.repeat(fake.OTHER_STUDY.nominal_dh()[None], 2, axis=0)
    got = outputs(s.stub.ModelInfer(infer_request(other, "FP32", model_name=OTHER)))
    assert got["mean_mm"].shape == (2, 8, 3) and got["trajectory_pass"].all()


def _with(request: pb.ModelInferRequest, change: Any) -> pb.ModelInferRequest:
    change(request)
    return request


@pytest.mark.parametrize(
    ("make", "fragments"),
    [
        (lambda: infer_request(perturbed(1), "BYTES"), ["inputs[0].datatype", "'BYTES'"]),
        (lambda: infer_request(perturbed(1), "BF16"), ["inputs[0].datatype", "'BF16'"]),
        (
            lambda: _with(infer_request(perturbed(1)), lambda r: r.inputs[0].shape.__setitem__(0, 2)),
            ["raw_input_contents[0]", "needs 1200 bytes", "got 600"],
        ),
        (
            lambda: _with(infer_request(perturbed(1)), lambda r: r.raw_input_contents.append(b"")),
            ["one raw_input_contents per input"],
        ),
        (
            lambda: _with(infer_request(perturbed(1)), lambda r: r.inputs[0].contents.fp32_contents.append(1.0)),
            ["either raw_input_contents or contents"],
        ),
        (
            lambda: _with(
                infer_request(perturbed(1), typed=True),
                lambda r: r.inputs[0].contents.fp64_contents.append(1.0),
            ),
            ["go in fp32_contents"],
        ),
        (
            lambda: _with(infer_request(perturbed(1), typed=True), lambda r: r.inputs[0].contents.fp32_contents.pop()),
            ["inputs[0].contents.fp32_contents", "149 values", "does not match"],
        ),
        (lambda: _with(infer_request(perturbed(1)), lambda r: r.inputs[0].__setattr__("name", "x")), ["exactly one input"]),
        (lambda: _with(infer_request(perturbed(1)), lambda r: r.outputs.add(name="nope")), ["unknown outputs"]),
        (  # an orientation output of a model without an orientation tolerance
            lambda: _with(infer_request(perturbed(1)), lambda r: r.outputs.add(name="rotvec_deg")),
            ["unknown outputs ['rotvec_deg']", "rotvec_deg: only a study with orientation_tolerance_deg"],
        ),
        (
            lambda: _with(
                infer_request(perturbed(1)), lambda r: [r.outputs.add(name=n) for n in ("rotation_deg", "rotvec_std_deg")]
            ),
            ["unknown outputs ['rotation_deg', 'rotvec_std_deg']", "rotvec_std_deg, rotation_deg: only a study with"],
        ),
        (
            lambda: infer_request(perturbed(1), parameters={"tolerance_mm": pb.InferParameter(double_param=-1)}),
            ["parameters.tolerance_mm", "greater than 0"],
        ),
        (lambda: infer_request(400 + perturbed(1)), ["raw_input_contents[0][0]", "theta1"]),
    ],
)
def test_bad_infer_requests_are_invalid_argument_naming_the_field(serve: Any, make: Any, fragments: list[str]) -> None:
    s = serve()
    code, details = code_of(lambda: s.stub.ModelInfer(make()))
    assert code == grpc.StatusCode.INVALID_ARGUMENT, details
    for fragment in fragments:
        assert fragment in details, details
    assert s.stub.ModelInfer(infer_request(perturbed(1))).outputs  # and it goes on


def test_limits_size_budget_and_batches(serve: Any) -> None:
    s = serve(max_body_bytes=100_000, max_batch_json=2, max_batch_npy=3)
    code, details = code_of(lambda: s.stub.ModelInfer(infer_request(perturbed(200))))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "larger than max" in details  # gRPC's own refusal
    assert s.stub.ModelInfer(infer_request(perturbed(3))).outputs
    code, details = code_of(lambda: s.stub.ModelInfer(infer_request(perturbed(4))))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "ATGP_MAX_BATCH_NPY" in details
    code, details = code_of(lambda: s.stub.ModelInfer(infer_request(perturbed(3), typed=True)))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "ATGP_MAX_BATCH_JSON" in details
    small = serve(memory_budget_mb=16)
    code, details = code_of(lambda: small.stub.ModelInfer(infer_request(perturbed(1000))))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "ATGP_MEMORY_BUDGET_MB" in details
    assert small.rest.app.state.guard.budget.in_use == 0


def test_repository_over_grpc_needs_the_admin_scope(serve: Any, tmp_path: Path) -> None:
    keys = write_keys(tmp_path / "keys.json", {"ops": ["admin", "read", "infer"], "mes": ["infer", "read"]})
    s = serve(api_keys_file=tmp_path / "keys.json")
    admin, reader = metadata(keys["ops"]), metadata(keys["mes"])
    names = {m.name: m.state for m in s.stub.RepositoryIndex(pb.RepositoryIndexRequest(), metadata=reader).models}
    assert names == {NAME: "READY", OTHER: "READY"}
    unload = pb.RepositoryModelUnloadRequest(model_name=OTHER)
    code, details = code_of(lambda: s.stub.RepositoryModelUnload(unload))
    assert code == grpc.StatusCode.UNAUTHENTICATED and "Authorization: Bearer" in details
    code, details = code_of(lambda: s.stub.RepositoryModelUnload(unload, metadata=metadata("wrong")))
    assert code == grpc.StatusCode.UNAUTHENTICATED and "not valid" in details
    code, details = code_of(lambda: s.stub.RepositoryModelUnload(unload, metadata=reader))
    assert code == grpc.StatusCode.PERMISSION_DENIED and "lacks the scope 'admin'" in details
    assert s.stub.ModelReady(pb.ModelReadyRequest(name=OTHER)).ready  # still served
    s.stub.RepositoryModelUnload(unload, metadata=admin)
    assert not s.stub.ModelReady(pb.ModelReadyRequest(name=OTHER)).ready
    ready = s.stub.RepositoryIndex(pb.RepositoryIndexRequest(ready=True), metadata=reader).models
    assert [m.name for m in ready] == [NAME]
    code, details = code_of(lambda: s.stub.ModelInfer(infer_request(perturbed(1), model_name=OTHER), metadata=reader))
    assert code == grpc.StatusCode.UNAVAILABLE and "unloaded" in details
    s.stub.RepositoryModelLoad(pb.RepositoryModelLoadRequest(model_name=OTHER), metadata=admin)
    assert s.stub.ModelReady(pb.ModelReadyRequest(name=OTHER)).ready
    code, details = code_of(
        lambda: s.stub.RepositoryModelLoad(pb.RepositoryModelLoadRequest(model_name="nope"), metadata=admin)
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "the store has no bundle 'nope'" in details
    code, details = code_of(
        lambda: s.stub.RepositoryModelUnload(pb.RepositoryModelUnloadRequest(model_name=NAME), metadata=admin)
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "default model" in details


# one request of each method, and the scope REST asks of the same operation (None: open)
CALLS: dict[str, tuple[Any, str | None]] = {
    "ServerLive": (pb.ServerLiveRequest(), None),
    "ServerReady": (pb.ServerReadyRequest(), None),
    "ModelReady": (pb.ModelReadyRequest(name=NAME), None),
    "ServerMetadata": (pb.ServerMetadataRequest(), "read"),
    "ModelMetadata": (pb.ModelMetadataRequest(name=NAME), "read"),
    "RepositoryIndex": (pb.RepositoryIndexRequest(), "read"),
    "ModelInfer": (infer_request(perturbed(1)), "infer"),
    "RepositoryModelLoad": (pb.RepositoryModelLoadRequest(model_name=OTHER), "admin"),
    "RepositoryModelUnload": (pb.RepositoryModelUnloadRequest(model_name=OTHER), "admin"),
}


def test_every_method_needs_the_scope_rest_needs(serve: Any, tmp_path: Path) -> None:
    assert set(CALLS) == set(SCOPES)  # a new method is added here, with its scope
    assert {name: scope for name, (_, scope) in CALLS.items()} == SCOPES
    scopes = ("infer", "analyze", "read", "metrics", "admin")
    keys = write_keys(tmp_path / "keys.json", {f"only-{scope}": [scope] for scope in scopes})
    s = serve(api_keys_file=tmp_path / "keys.json")
    for name, (request, scope) in CALLS.items():
        method = getattr(s.stub, name)
        if scope is None:
            method(request)  # open: no key needed
            continue
        code, details = code_of(lambda m=method, r=request: m(r))
        assert code == grpc.StatusCode.UNAUTHENTICATED, (name, details)
        for other in scopes:
            if other == scope:
                continue
            code, details = code_of(lambda m=method, r=request, o=other: m(r, metadata=metadata(keys[f"only-{o}"])))
            assert code == grpc.StatusCode.PERMISSION_DENIED and f"lacks the scope {scope!r}" in details, (name, other)
        method(request, metadata=metadata(keys[f"only-{scope}"]))  # the scope is enough


def test_a_keys_share_of_the_budget_holds_for_grpc_calls(serve: Any, tmp_path: Path) -> None:
    keys = write_keys(tmp_path / "keys.json", {"mes": ["infer"]})
    s = serve(api_keys_file=tmp_path / "keys.json", memory_budget_mb=64, client_share=0.5)
    request = infer_request(perturbed(4000))  # ~40 MiB estimated: within the budget, beyond one key's half
    code, details = code_of(lambda: s.stub.ModelInfer(request, metadata=metadata(keys["mes"])))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "ATGP_CLIENT_SHARE" in details, details
    assert s.rest.app.state.guard.budget.in_use == 0
    s.stub.ModelInfer(infer_request(perturbed(100)), metadata=metadata(keys["mes"]))  # a smaller one passes


def test_draining_refuses_new_calls_but_health(serve: Any) -> None:
    s = serve()
    s.rest.app.state.guard.start_draining()
    assert s.stub.ServerLive(pb.ServerLiveRequest()).live
    assert not s.stub.ServerReady(pb.ServerReadyRequest()).ready
    code, details = code_of(lambda: s.stub.ModelInfer(infer_request(perturbed(1))))
    assert code == grpc.StatusCode.UNAVAILABLE and "shutting down" in details


def test_calls_are_counted_and_the_rest_unimplemented(serve: Any) -> None:
    s = serve()
    s.stub.ModelInfer(infer_request(perturbed(1)))
    code_of(lambda: s.stub.ModelInfer(infer_request(perturbed(1), "BYTES")))
    assert code_of(lambda: s.stub.ModelConfig(pb.ModelConfigRequest(name=NAME)))[0] == grpc.StatusCode.UNIMPLEMENTED
    text = s.rest.get("/metrics").text
    assert 'atgp_grpc_requests_total{code="OK",method="ModelInfer"} 1.0' in text
    assert 'atgp_grpc_requests_total{code="INVALID_ARGUMENT",method="ModelInfer"} 1.0' in text
