"""The binary tensor data extension of /v2/models/{name}/infer: requests and answers built and
read here byte by byte (as the protocol describes them, not with the service's own code), the
answers held bit for bit to the JSON tensors' and to /v1's, each malformed size a 400 naming
the field, and the body costed from its JSON header before the rest is read."""

from __future__ import annotations

import asyncio
import functools
import json
from typing import Any

import numpy as np
import pytest
from fastapi import Request
from fastapi.responses import JSONResponse

from app.api import admission, binary, cost
from app.api.admission import hold_of
from app.api.body import read_body
from app.api.cost import SMALL_BODY
from app.api.main import create_app
from app.api.settings import Settings
from app.domain.study import SPEC_STUDY
from app.scoring import outputs_of

from . import fake
from .conftest import MakeClient
from .fake import NAME, OTHER
from .helpers import TestClient, perturbed
from .test_guard import exchange

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance

INFER = f"/v2/models/{NAME}/infer"
NUMPY = {"FP32": "<f4", "FP64": "<f8", "BOOL": "|b1"}


def binary_request(
    dh: np.ndarray[Any, Any],
    datatype: str = "FP32",
    *,
    outputs: list[tuple[str, bool]] | None = None,
    everything_binary: bool = True,
    size: int | None = None,
) -> tuple[bytes, dict[str, str]]:
    """An OIP request with ``dh`` as binary data (as tritonclient.http sends it), and its headers."""
    data = np.ascontiguousarray(dh, dtype=NUMPY[datatype]).tobytes()
    tensor = {"name": "dh", "shape": list(dh.shape), "datatype": datatype}
    request: dict[str, Any] = {"inputs": [{**tensor, "parameters": {"binary_data_size": len(data) if size is None else size}}]}
    if outputs is not None:
        request["outputs"] = [{"name": name, "parameters": {"binary_data": flag}} for name, flag in outputs]
    elif everything_binary:
        request["parameters"] = {"binary_data_output": True}
    header = json.dumps(request).encode()
    return header + data, {"Inference-Header-Content-Length": str(len(header))}


def read_outputs(response: Any) -> dict[str, np.ndarray[Any, Any]]:
    """Every output of an OIP answer, JSON or binary, as an array of its datatype."""
    assert response.status_code == 200, response.text
    length = response.headers.get("inference-header-content-length")
    content = response.content
    header = json.loads(content if length is None else content[: int(length)])
    offset = 0 if length is None else int(length)
    arrays = {}
    for output in header["outputs"]:
        dtype = np.dtype(NUMPY[output["datatype"]])
        size = (output.get("parameters") or {}).get("binary_data_size")
        if size is None:
            arrays[output["name"]] = np.asarray(output["data"], dtype=dtype).reshape(output["shape"])
        else:
            assert "data" not in output
            raw = content[offset : offset + size]
            offset += size
            arrays[output["name"]] = np.frombuffer(raw, dtype=dtype).reshape(output["shape"])
    assert offset == len(content) or length is None  # nothing left over
    return arrays


def v1_outputs(client: TestClient, dh: np.ndarray[Any, Any], name: str = NAME) -> dict[str, np.ndarray[Any, Any]]:
    body = client.post(f"/v1/models/{name}/predict/batch", json={"dh": dh.astype(np.float64).tolist()}).json()
    return {o.name: np.asarray(body[o.name], dtype=o.numpy_dtype) for o in OUTPUTS}


def assert_bitwise(got: dict[str, np.ndarray[Any, Any]], want: dict[str, np.ndarray[Any, Any]]) -> None:
    assert list(got) == list(want)
    for name in want:
        assert got[name].dtype == want[name].dtype and got[name].shape == want[name].shape, name
        assert got[name].tobytes() == want[name].tobytes(), name


def oip_error(response: Any, *fragments: str) -> str:
    assert response.status_code == 400, response.text
    message: str = response.json()["error"]
    for fragment in fragments:
        assert fragment in message, message
    return message


@pytest.mark.parametrize("datatype", ["FP32", "FP64"])
def test_binary_in_and_out_equals_json_tensors_and_v1_bit_for_bit(client: TestClient, datatype: str) -> None:
    dh = perturbed(40, seed=3).astype(NUMPY[datatype])
    body, headers = binary_request(dh, datatype)
    response = client.post(INFER, content=body, headers=headers)
    assert response.headers["content-type"] == "application/octet-stream"
    got = read_outputs(response)
    as_json = {"inputs": [{"name": "dh", "shape": list(dh.shape), "datatype": datatype, "data": dh.ravel().tolist()}]}
    assert_bitwise(got, read_outputs(client.post(INFER, json=as_json)))
    assert_bitwise(got, v1_outputs(client, dh))


def test_binary_input_with_json_outputs_and_json_input_with_binary_outputs(client: TestClient) -> None:
    dh = perturbed(5, seed=4)
    want = v1_outputs(client, dh)
    body, headers = binary_request(dh, "FP64", everything_binary=False)
    response = client.post(INFER, content=body, headers=headers)
    assert response.headers["content-type"] == "application/json"
    assert "inference-header-content-length" not in response.headers
    assert_bitwise(read_outputs(response), want)
    # JSON data in, outputs asked for one by one: some binary, some JSON, in the order asked
    request = {
        "inputs": [{"name": "dh", "shape": [5, 10, 15], "datatype": "FP64", "data": dh.ravel().tolist()}],
        "outputs": [
            {"name": "p_fail", "parameters": {"binary_data": True}},
            {"name": "mean_mm", "parameters": {"binary_data": False}},
            {"name": "step_pass", "parameters": {"binary_data": True}},
        ],
    }
    response = client.post(INFER, json=request)
    header = json.loads(response.content[: int(response.headers["inference-header-content-length"])])
    assert [("data" in o, o.get("parameters")) for o in header["outputs"]] == [
        (False, {"binary_data_size": 5 * 10 * 8}),
        (True, None),
        (False, {"binary_data_size": 5 * 10}),
    ]
    assert_bitwise(read_outputs(response), {k: want[k] for k in ("p_fail", "mean_mm", "step_pass")})


def test_binary_data_output_with_one_output_kept_as_json(client: TestClient) -> None:
    dh = perturbed(2, seed=5)
    body, headers = binary_request(dh, "FP64", outputs=[("trajectory_pass", False), ("std_mm", True)])
    header = json.loads(body[: int(headers["Inference-Header-Content-Length"])])
    header["parameters"] = {"binary_data_output": True, "tolerance_mm": 0.5}
    text = json.dumps(header).encode()
    response = client.post(
        INFER, content=text + body[len(body) - dh.size * 8 :], headers={binary.HEADER: str(len(text))}
    )
    outputs = read_outputs(response)
    assert list(outputs) == ["trajectory_pass", "std_mm"]
    assert json.loads(response.content[: int(response.headers[binary.HEADER])])["parameters"] == {"tolerance_mm": 0.5}


def test_another_model_and_the_versioned_path(client: TestClient, other_model: Any) -> None:
    dh = np.repeat(fake.OTHER_STUDY.nominal_dh()[None], 3, axis=0)
    body, headers = binary_request(dh, "FP32")
    response = client.post(f"/v2/models/{OTHER}/versions/{other_model.version}/infer", content=body, headers=headers)
    got = read_outputs(response)
    assert got["mean_mm"].shape == (3, 8, 3)
    assert_bitwise(got, v1_outputs(client, dh.astype(np.float32), OTHER))


def test_binary_tensors_count_against_the_npy_batch_limit(make_client: MakeClient) -> None:
    with make_client(max_batch_json=2, max_batch_npy=3) as client:
        body, headers = binary_request(perturbed(3), "FP32")
        assert client.post(INFER, content=body, headers=headers).status_code == 200
        body, headers = binary_request(perturbed(4), "FP32")
        response = client.post(INFER, content=body, headers=headers)
        assert response.status_code == 413 and "ATGP_MAX_BATCH_NPY" in response.json()["error"]


def _with_header(
    body: bytes, headers: dict[str, str], change: dict[str, Any], request_change: dict[str, Any] | None = None
) -> tuple[bytes, dict[str, str]]:
    """The binary request with its JSON header changed: ``change`` in ``inputs[0]``,
    ``request_change`` at the top level."""
    length = int(headers[binary.HEADER])
    request = json.loads(body[:length])
    request["inputs"][0].update(change)
    request.update(request_change or {})
    text = json.dumps(request).encode()
    return text + body[length:], {binary.HEADER: str(len(text))}


def _binary_outputs(*names: str) -> dict[str, Any]:
    return {"outputs": [{"name": name, "parameters": {"binary_data": True}} for name in names]}


@pytest.mark.parametrize(
    ("make", "fragments"),
    [
        # binary_data_size larger or smaller than the bytes sent
        (lambda b, h: (b[:-4], h), ["inputs[0].parameters.binary_data_size", "600 bytes", "holds 596", "less"]),
        (lambda b, h: (b + b"\0" * 4, h), ["inputs[0].parameters.binary_data_size", "holds 604", "more"]),
        # Inference-Header-Content-Length beyond the body, or no count at all
        (lambda b, h: (b, {binary.HEADER: str(len(b) + 1)}), ["Inference-Header-Content-Length", "beyond the body"]),
        (lambda b, h: (b, {binary.HEADER: "lots"}), ["Inference-Header-Content-Length", "byte count"]),
        # a shape whose product does not match the bytes
        (
            lambda b, h: _with_header(b, h, {"shape": [2, 10, 15]}),
            ["inputs[0].binary_data", "shape [2, 10, 15] of FP32 needs 1200 bytes", "got 600"],
        ),
        # datatypes the model does not take
        (lambda b, h: _with_header(b, h, {"datatype": "BYTES"}), ["inputs[0].datatype", "FP32 or FP64", "'BYTES'"]),
        (lambda b, h: _with_header(b, h, {"datatype": "BF16"}), ["inputs[0].datatype", "'BF16'"]),
        # both, or neither, or bytes nobody claims
        (
            lambda b, h: _with_header(b, h, {"data": [1.0] * 150}),
            ["binary_data_size", "either data or binary_data_size"],
        ),
        (lambda b, h: _with_header(b, h, {"parameters": {}}), ["header.inference-header-content-length", "no input claims"]),
        (
            lambda b, h: _with_header(b, h, {"parameters": {"binary_data_size": "600"}}),
            ["binary_data_size must be a byte count"],
        ),
        (
            lambda b, h: _with_header(b, h, {"parameters": {"binary_data_size": 600, "shared_memory_region": "r"}}),
            ["shared_memory_region is not supported"],
        ),
        # the orientation outputs, as binary data, of a model without an orientation tolerance
        (
            lambda b, h: _with_header(b, h, {}, _binary_outputs("rotvec_deg", "mean_mm")),
            ["unknown outputs ['rotvec_deg']", "rotvec_deg: only a study with orientation_tolerance_deg"],
        ),
        (
            lambda b, h: _with_header(b, h, {}, _binary_outputs("rotation_deg", "rotvec_std_deg")),
            ["unknown outputs ['rotation_deg', 'rotvec_std_deg']", "rotvec_std_deg, rotation_deg: only a study with"],
        ),
    ],
)
def test_malformed_binary_requests_are_400_naming_the_field(client: TestClient, make: Any, fragments: list[str]) -> None:
    body, headers = make(*binary_request(perturbed(1), "FP32"))
    oip_error(client.post(INFER, content=body, headers=headers), *fragments)
    good, headers = binary_request(perturbed(1), "FP32")  # and the server goes on
    assert client.post(INFER, content=good, headers=headers).status_code == 200


def test_binary_data_size_without_the_header_and_a_bad_binary_flag(client: TestClient) -> None:
    body, headers = binary_request(perturbed(1), "FP32")
    oip_error(client.post(INFER, content=body[: int(headers[binary.HEADER])]), "needs the Inference-Header-Content-Length")
    request = {"inputs": [{"name": "dh", "shape": [1, 10, 15], "datatype": "FP64", "data": perturbed(1).ravel().tolist()}]}
    oip_error(client.post(INFER, json={**request, "parameters": {"binary_data_output": 1}}), "binary_data_output must be")
    bad_flag = {**request, "outputs": [{"name": "p_fail", "parameters": {"binary_data": "yes"}}]}
    oip_error(client.post(INFER, json=bad_flag), "outputs[0].parameters.binary_data")


def test_a_value_out_of_bounds_is_named_by_its_place_in_the_binary_data(client: TestClient) -> None:
    dh = perturbed(2)
    dh[1, 3, 0] = 400.0  # theta1 of step 3 of the second trajectory
    body, headers = binary_request(dh, "FP64")
    oip_error(client.post(INFER, content=body, headers=headers), f"inputs[0].binary_data[{(10 + 3) * 15}]", "theta1")


# -- admission --------------------------------------------------------------------------------------
def probe_app(tmp_path: Any, **settings: Any) -> Any:
    """The service with one more route that declares a binary body as the infer route does."""
    app = create_app(Settings(store=tmp_path, **settings), source=fake.serving(fake.served_model()))

    async def probe(request: Request) -> JSONResponse:
        length = binary.header_length(request.headers.get(binary.HEADER))
        assert length is not None
        coster = functools.partial(binary.body_cost, header_bytes=length, max_body_bytes=2**30, max_json_trajectories=10)
        admission.declare_body(request, length, coster)
        body = await read_body(request, 2**30)
        hold = hold_of(request)
        assert hold is not None
        return JSONResponse({"bytes": len(body), "held": hold.cost})

    app.router.add_route("/probe", probe, methods=["POST"])
    return app


def test_a_binary_body_is_costed_from_its_json_header_before_the_rest_is_read(tmp_path: Any) -> None:
    app = probe_app(tmp_path)
    body, headers = binary_request(perturbed(500), "FP32")
    length = int(headers[binary.HEADER])
    exact = binary.body_cost(body, len(body), header_bytes=length, max_body_bytes=2**30, max_json_trajectories=10)
    assert exact.what == "500 FP32 trajectories as binary tensors, answered as binary"
    assert exact.cost == cost.estimate(len(body), output="binary", npy=(500, True))
    blind = binary.body_cost(None, len(body), header_bytes=length, max_body_bytes=2**30, max_json_trajectories=10)
    # before anything has arrived: what tritonclient sends by default, FP64 answered as binary
    assert blind.what == "250 FP64 trajectories as binary tensors, answered as binary" and blind.cost < exact.cost

    async def test() -> None:
        sized = [("content-length", str(len(body))), *((k.lower(), v) for k, v in headers.items())]
        parts = [("body", body[:10], True), ("body", body[10:length], True), ("body", body[length:], False)]
        status, _, got = await exchange(app, sized, list(parts))
        assert (status, json.loads(got)) == (200, {"bytes": len(body), "held": exact.cost})
        # Expect: 100-continue: the blind estimate first, then the header's
        status, _, got = await exchange(app, [*sized, ("expect", "100-continue")], list(parts))
        assert (status, json.loads(got)) == (200, {"bytes": len(body), "held": exact.cost})
        # chunked: the header says how long the body is, and it may not be longer
        chunked = [(k.lower(), v) for k, v in headers.items()]
        status, _, got = await exchange(app, chunked, list(parts))
        assert (status, json.loads(got)["held"]) == (200, exact.cost)
        status, _, got = await exchange(app, chunked, [*parts[:2], ("body", body[length:] + b"x", False)])
        assert status == 400

    asyncio.run(test())


def test_json_outputs_cost_more_and_json_data_in_the_header_is_costed_as_json(tmp_path: Any) -> None:
    dh = perturbed(500)

    def cost_of(body: bytes, headers: dict[str, str]) -> cost.BodyCost:
        length = int(headers[binary.HEADER])
        return binary.body_cost(body, len(body), header_bytes=length, max_body_bytes=2**30, max_json_trajectories=10_000)

    as_binary = cost_of(*binary_request(dh, "FP64"))
    as_json = cost_of(*binary_request(dh, "FP64", everything_binary=False))
    assert as_json.cost > as_binary.cost and as_json.what.endswith("answered as json")
    mixed = cost_of(*binary_request(dh, "FP64", outputs=[("p_fail", True), ("mean_mm", False)]))
    assert mixed.what.endswith("answered as json") and abs(mixed.cost - as_json.cost) < 1000  # its header is longer
    text = json.dumps({"inputs": [{"name": "dh", "shape": [500, 10, 15], "datatype": "FP64", "data": dh.ravel().tolist()}]})
    header_only = cost_of(text.encode(), {binary.HEADER: str(len(text))})
    assert header_only.recost is not None and "JSON body" in header_only.what
    # a header too long to read first (> 64 KiB) is costed as the JSON it must hold
    long = binary.body_cost(text.encode()[:SMALL_BODY], len(text), header_bytes=len(text), max_body_bytes=2**30, max_json_trajectories=10_000)
    assert long.recost is not None
    unreadable = cost_of(b"[1, 2]" + bytes(12_000), {binary.HEADER: "6"})
    assert unreadable.what.startswith("0 unreadable trajectories")


def test_a_binary_request_over_the_whole_budget_is_413_before_its_data_is_read(make_client: MakeClient) -> None:
    with make_client(memory_budget_mb=64) as client:
        body, headers = binary_request(perturbed(20_000), "FP32")
        response = client.post(INFER, content=body, headers=headers)
        assert response.status_code == 413, response.text
        assert "20,000 FP32 trajectories as binary tensors" in response.json()["error"]
        assert client.app.state.guard.budget.in_use == 0



def test_a_compressed_body_is_refused_by_its_encoding(client: TestClient) -> None:
    body, headers = binary_request(perturbed(1), "FP32")
    response = client.post(INFER, content=body, headers={**headers, "Content-Encoding": "gzip"})
    assert response.status_code == 415 and "Content-Encoding 'gzip'" in response.json()["error"]


def test_a_binary_body_of_an_orientation_model_costs_its_outputs_numbers() -> None:
    """The study's numbers per step (16 with an orientation tolerance, 9 without) reach a
    binary body's estimate, its JSON answer's and a header costed as JSON alike."""
    dh = perturbed(500)

    def cost(request: tuple[bytes, dict[str, str]], numbers: int) -> int:
        body, headers = request
        return binary.body_cost(
            body, len(body), header_bytes=int(headers[binary.HEADER]), max_body_bytes=2**30,
            max_json_trajectories=10_000, per_step_numbers=numbers,
        ).cost  # fmt: skip

    for request in (binary_request(dh, "FP64"), binary_request(dh, "FP64", everything_binary=False)):
        assert cost(request, 16) > cost(request, 9) == cost(request, admission.SPEC_NUMBERS_PER_STEP)
    text = json.dumps({"inputs": [{"name": "dh", "shape": [500, 10, 15], "datatype": "FP64", "data": dh.ravel().tolist()}]})
    as_json = (text.encode(), {binary.HEADER: str(len(text))})
    assert cost(as_json, 16) > cost(as_json, 9)
