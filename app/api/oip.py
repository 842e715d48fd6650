"""Open Inference Protocol (KServe V2) tensors: the request and response models and the
conversion between OIP tensors and the service's arrays.

The one input is ``dh``, datatype FP32 or FP64, shape [N, 10, 15], ``data`` either flat
(row-major) or nested to the declared shape. Outputs are listed in :data:`OUTPUT_TENSORS`;
a request may ask for a subset in ``outputs``. ``parameters.tolerance_mm`` overrides the
model's default tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, Strict, TypeAdapter, ValidationError
from pydantic.types import FailFast

from app.api.arrays import OUTPUTS, check_batch_size, check_dh
from app.api.errors import ApiProblem, from_validation_error, invalid_input
from app.api.runtime import Loaded
from app.api.schemas import BOUNDS_TEXT, Number, Tolerance, Trajectory
from app.domain.kinematics import N_COLUMNS, N_STEPS, nominal_dh
from app.scoring import Scores

__all__ = [
    "INFER_EXAMPLE",
    "OUTPUT_TENSORS",
    "InferRequest",
    "InferResponse",
    "Inference",
    "ModelMetadata",
    "ModelReady",
    "ServerMetadata",
    "infer_response",
    "model_metadata",
    "parse_infer",
]

INPUT_NAME = "dh"
INPUT_DATATYPES = {"FP32": np.float32, "FP64": np.float64}
# name → (datatype, shape after N)
OUTPUT_TENSORS: dict[str, tuple[str, tuple[int, ...]]] = {
    "mean_mm": ("FP64", (N_STEPS, 3)),
    "std_mm": ("FP64", (N_STEPS, 3)),
    "deviation_mm": ("FP64", (N_STEPS,)),
    "p_fail": ("FP64", (N_STEPS,)),
    "pass": ("BOOL", (N_STEPS,)),
    "trajectory_pass": ("BOOL", ()),
    "out_of_domain": ("BOOL", ()),
}
_FLAT = TypeAdapter(Annotated[list[Number], FailFast()])
_NESTED = TypeAdapter(Annotated[list[Trajectory], FailFast()])
_TOLERANCE = TypeAdapter(Tolerance)
_DATA_LOC = ("body", "inputs", 0, "data")

INFER_EXAMPLE: dict[str, Any] = {
    "id": "42",
    "parameters": {"tolerance_mm": 1.35},
    "inputs": [
        {
            "name": "dh",
            "shape": [1, N_STEPS, N_COLUMNS],
            "datatype": "FP64",
            "data": nominal_dh().ravel().tolist(),
        }
    ],
    "outputs": [{"name": "mean_mm"}, {"name": "p_fail"}, {"name": "pass"}],
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class InferInput(_Strict):
    name: str = Field(description=f"Must be {INPUT_NAME!r}.")
    shape: list[Annotated[int, Strict(), Field(ge=0)]] = Field(description=f"[N, {N_STEPS}, {N_COLUMNS}].")
    datatype: str = Field(description="FP32 or FP64.")
    parameters: dict[str, Any] | None = None
    data: list[Any] = Field(description=f"Row-major, flat or nested to the shape. {BOUNDS_TEXT}")


class RequestedOutput(_Strict):
    name: str = Field(description=f"One of {', '.join(OUTPUT_TENSORS)}.")
    parameters: dict[str, Any] | None = None


class InferRequest(_Strict):
    """An OIP inference request, as KServe's and Triton's REST clients send it."""

    model_config = ConfigDict(json_schema_extra={"examples": [INFER_EXAMPLE]})

    id: str | None = None
    parameters: dict[str, Any] | None = Field(
        None, description="tolerance_mm (0 < tolerance_mm ≤ 1e6) is honoured; others are ignored."
    )
    inputs: list[InferInput] = Field(min_length=1)
    outputs: list[RequestedOutput] | None = Field(
        None, description="The outputs to return; all when omitted."
    )


class InferOutput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    data: list[float] | list[bool]


class InferResponse(BaseModel):
    model_config = ConfigDict(
        protected_namespaces=(),
        json_schema_extra={
            "examples": [
                {
                    "model_name": "ur5-atgp",
                    "model_version": "20260101T000000Z",
                    "id": "42",
                    "parameters": {"tolerance_mm": 1.35},
                    "outputs": [
                        {"name": "pass", "shape": [1, N_STEPS], "datatype": "BOOL", "data": [True] * N_STEPS}
                    ],
                }
            ]
        },
    )

    model_name: str
    model_version: str
    id: str
    parameters: dict[str, Any]
    outputs: list[InferOutput]


class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


def _metadata(name: str, version: str) -> dict[str, Any]:
    return {
        "name": name,
        "versions": [version],
        "platform": "ur5-atgp",
        "inputs": [{"name": INPUT_NAME, "datatype": "FP64", "shape": [-1, N_STEPS, N_COLUMNS]}],
        "outputs": [
            {"name": output, "datatype": datatype, "shape": [-1, *shape]}
            for output, (datatype, shape) in OUTPUT_TENSORS.items()
        ],
    }


class ModelMetadata(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [_metadata("ur5-atgp", "20260101T000000Z")]})

    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class ServerMetadata(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={"examples": [{"name": "ur5-atgp", "version": "0.1.0", "extensions": []}]}
    )

    name: str
    version: str
    extensions: list[str]


class ModelReady(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"name": "ur5-atgp", "ready": True}]})

    name: str
    ready: bool


def model_metadata(loaded: Loaded) -> dict[str, Any]:
    return _metadata(loaded.ref["name"], loaded.ref["version"])


def _bad(msg: str, *loc: str | int) -> ApiProblem:
    return invalid_input([{"loc": ["body", *loc], "msg": msg}])


@dataclass(frozen=True)
class Inference:
    """What an OIP request asks for, checked before any scoring."""

    dh: NDArray[np.float64]  # (n, 10, 15)
    tolerance_mm: float | None  # None: the model's
    outputs: list[str]


def parse_infer(request: InferRequest, limit: int) -> Inference:
    names = [tensor.name for tensor in request.inputs]
    if names != [INPUT_NAME]:
        raise _bad(f"expected exactly one input, {INPUT_NAME!r}; got {names}", "inputs")
    return Inference(_dh(request.inputs[0], limit), _tolerance(request.parameters), _outputs(request.outputs))


def _dh(tensor: InferInput, limit: int) -> NDArray[np.float64]:
    dtype = INPUT_DATATYPES.get(tensor.datatype)
    if dtype is None:
        raise _bad(f"datatype must be FP32 or FP64, got {tensor.datatype!r}", "inputs", 0, "datatype")
    shape = tuple(tensor.shape)
    if len(shape) != 3 or shape[1:] != (N_STEPS, N_COLUMNS):
        raise _bad(f"shape must be [N, {N_STEPS}, {N_COLUMNS}], got {list(shape)}", "inputs", 0, "shape")
    check_batch_size(shape[0], limit, ["body", "inputs", 0, "shape", 0], "ATGP_MAX_BATCH_JSON")
    nested = bool(tensor.data) and isinstance(tensor.data[0], list)
    try:
        values = (_NESTED if nested else _FLAT).validate_python(tensor.data)
    except ValidationError as exc:
        raise from_validation_error(exc, _DATA_LOC) from None
    with np.errstate(over="ignore"):  # FP32 overflow becomes inf, which check_dh refuses
        dh = np.asarray(values, dtype=dtype)
    if dh.size != math.prod(shape) or (nested and dh.shape != shape):
        got = list(dh.shape) if nested else f"{dh.size} values"
        raise _bad(f"data ({got}) does not match shape {list(shape)}", *_DATA_LOC[1:])
    dh = dh.reshape(shape).astype(np.float64)
    check_dh(dh, _DATA_LOC, layout="batch" if nested else "flat")
    return dh


def _tolerance(parameters: dict[str, Any] | None) -> float | None:
    value = (parameters or {}).get("tolerance_mm")
    if value is None:
        return None
    try:
        return float(_TOLERANCE.validate_python(value))
    except ValidationError as exc:
        raise from_validation_error(exc, ("body", "parameters", "tolerance_mm")) from None


def _outputs(requested: list[RequestedOutput] | None) -> list[str]:
    if not requested:
        return list(OUTPUT_TENSORS)
    wanted = list(dict.fromkeys(output.name for output in requested))
    unknown = [name for name in wanted if name not in OUTPUT_TENSORS]
    if unknown:
        raise _bad(f"unknown outputs {unknown}; this model has {list(OUTPUT_TENSORS)}", "outputs")
    return wanted


def infer_response(
    inference: Inference, request_id: str | None, loaded: Loaded, scores: Scores
) -> dict[str, Any]:
    """The OIP response: the requested outputs, flat, row-major."""
    n = len(inference.dh)
    outputs = []
    for name in inference.outputs:
        datatype, shape = OUTPUT_TENSORS[name]
        array = np.asarray(getattr(scores, OUTPUTS[name]), dtype=np.float64 if datatype == "FP64" else bool)
        outputs.append(
            {"name": name, "shape": [n, *shape], "datatype": datatype, "data": array.ravel().tolist()}
        )
    return {
        "model_name": loaded.ref["name"],
        "model_version": loaded.ref["version"],
        "id": request_id,
        "parameters": {"tolerance_mm": scores.tolerance_mm},
        "outputs": outputs,
    }
