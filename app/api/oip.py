"""Open Inference Protocol (KServe V2) tensors: the request and response models and the
conversion between OIP tensors and the service's arrays.

The one input is ``dh``, datatype FP32 or FP64, shape [N, T, C] of the model's study,
``data`` either flat (row-major) or nested to the declared shape. The outputs are
:func:`app.scoring.outputs_of` the model's study (FP64 or BOOL, shape [N, ...]); a request may ask for a subset
in ``outputs``. ``parameters.tolerance_mm`` overrides the model's default tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, Strict, TypeAdapter, ValidationError
from pydantic.types import FailFast

from app.api.decode import check_batch_size, check_dh, wrong_shape
from app.api.errors import ApiProblem, from_validation_error, invalid_input
from app.api.runtime import Catalog, Loaded
from app.api.schemas import Number, Tolerance, trajectory_type
from app.domain.study import SPEC_STUDY, Study
from app.scoring import OUTPUTS, Scores, outputs_of

__all__ = [
    "DATATYPES",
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
DATATYPES = {"float64": "FP64", "bool": "BOOL"}  # an output's dtype (app.scoring.Output) → OIP datatype
_FLAT = TypeAdapter(Annotated[list[Number], FailFast()])
_TOLERANCE = TypeAdapter(Tolerance)
_DATA_LOC = ("body", "inputs", 0, "data")


@cache
def _nested(n_steps: int, n_columns: int) -> TypeAdapter[Any]:
    """Nested data: a list of (T, C) trajectories, validated as the /v1 request models do."""
    trajectory = trajectory_type(n_steps, n_columns)
    return TypeAdapter(Annotated[list[trajectory], FailFast()])  # type: ignore[arg-type,valid-type]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class InferInput(_Strict):
    name: str = Field(description=f"Must be {INPUT_NAME!r}.")
    shape: list[Annotated[int, Strict(), Field(ge=0)]] = Field(description="[N, T, C] of the model's study.")
    datatype: str = Field(description="FP32 or FP64.")
    parameters: dict[str, Any] | None = None
    data: list[Any] = Field(description="Row-major, flat or nested to the shape; bounds: the model's study.")


class RequestedOutput(_Strict):
    name: str = Field(
        description=f"One of {', '.join(o.name for o in OUTPUTS)} (the orientation ones for a study with an "
        "orientation tolerance)."
    )
    parameters: dict[str, Any] | None = None


class InferRequest(_Strict):
    """An OIP inference request, as KServe's and Triton's REST clients send it."""

    id: str | None = None
    parameters: dict[str, Any] | None = Field(
        None, description="tolerance_mm (0 < tolerance_mm ≤ 1e6) is honoured; others are ignored."
    )
    inputs: list[InferInput] = Field(min_length=1)
    outputs: list[RequestedOutput] | None = Field(None, description="The outputs to return; all when omitted.")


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
                    "model_name": "default",
                    "model_version": "20260101T000000000000Z",
                    "id": "42",
                    "parameters": {"tolerance_mm": 1.35},
                    "outputs": [{"name": "trajectory_pass", "shape": [1], "datatype": "BOOL", "data": [True]}],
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


def _metadata(name: str, version: str, study: Study) -> dict[str, Any]:
    n_steps, n_columns = study.n_steps, study.n_columns
    return {
        "name": name,
        "versions": [version],
        "platform": "ur5-atgp",
        "inputs": [{"name": INPUT_NAME, "datatype": "FP64", "shape": [-1, n_steps, n_columns]}],
        "outputs": [
            {"name": output.name, "datatype": DATATYPES[output.dtype], "shape": [-1, *output.shape(1, n_steps)[1:]]}
            for output in outputs_of(study)
        ],
    }


class ModelMetadata(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [_metadata("default", "20260101T000000000000Z", SPEC_STUDY)]})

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
    model_config = ConfigDict(json_schema_extra={"examples": [{"name": "default", "ready": True}]})

    name: str
    ready: bool


def model_metadata(loaded: Loaded) -> dict[str, Any]:
    return _metadata(loaded.ref["name"], loaded.ref["version"], loaded.model.study)


def _bad(msg: str, *loc: str | int) -> ApiProblem:
    return invalid_input([{"loc": ["body", *loc], "msg": msg}])


@dataclass(frozen=True)
class Inference:
    """What an OIP request asks for, checked before any scoring."""

    dh: NDArray[np.float64]  # (n, T, C)
    tolerance_mm: float | None  # None: the model's
    outputs: list[str]


def parse_infer(request: InferRequest, loaded: Loaded, catalog: Catalog, limit: int) -> Inference:
    names = [tensor.name for tensor in request.inputs]
    if names != [INPUT_NAME]:
        raise _bad(f"expected exactly one input, {INPUT_NAME!r}; got {names}", "inputs")
    dh = _dh(request.inputs[0], loaded, catalog, limit)
    return Inference(dh, _tolerance(request.parameters), _outputs(request.outputs, loaded.model.study))


def _dh(tensor: InferInput, loaded: Loaded, catalog: Catalog, limit: int) -> NDArray[np.float64]:
    study = loaded.model.study
    dtype = INPUT_DATATYPES.get(tensor.datatype)
    if dtype is None:
        raise _bad(f"datatype must be FP32 or FP64, got {tensor.datatype!r}", "inputs", 0, "datatype")
    shape = tuple(tensor.shape)
    if len(shape) != 3:
        msg = f"shape must be [N, {study.n_steps}, {study.n_columns}] for study {study.name}, got {list(shape)}"
        raise _bad(msg, "inputs", 0, "shape")
    if shape[1:] != (study.n_steps, study.n_columns):
        raise wrong_shape(loaded, catalog, shape[1:], ["body", "inputs", 0, "shape"], "the tensor")
    check_batch_size(shape[0], limit, ["body", "inputs", 0, "shape", 0], "ATGP_MAX_BATCH_JSON")
    nested = bool(tensor.data) and isinstance(tensor.data[0], list)
    try:
        values = (_nested(study.n_steps, study.n_columns) if nested else _FLAT).validate_python(tensor.data)
    except ValidationError as exc:
        raise from_validation_error(exc, _DATA_LOC) from None
    with np.errstate(over="ignore"):  # FP32 overflow becomes inf, which the study refuses
        dh = np.asarray(values, dtype=dtype)
    if dh.size != math.prod(shape) or (nested and dh.shape != shape):
        got = list(dh.shape) if nested else f"{dh.size} values"
        raise _bad(f"data ({got}) does not match shape {list(shape)}", *_DATA_LOC[1:])
    dh = dh.reshape(shape).astype(np.float64)
    check_dh(loaded, dh, _DATA_LOC, layout="batch" if nested else "flat")
    return dh


def _tolerance(parameters: dict[str, Any] | None) -> float | None:
    value = (parameters or {}).get("tolerance_mm")
    if value is None:
        return None
    try:
        return float(_TOLERANCE.validate_python(value))
    except ValidationError as exc:
        raise from_validation_error(exc, ("body", "parameters", "tolerance_mm")) from None


def _outputs(requested: list[RequestedOutput] | None, study: Study) -> list[str]:
    names = [output.name for output in outputs_of(study)]
    if not requested:
        return names
    wanted = list(dict.fromkeys(output.name for output in requested))
    unknown = [name for name in wanted if name not in names]
    if unknown:
        raise _bad(f"unknown outputs {unknown}; this model has {names}", "outputs")
    return wanted


def infer_response(inference: Inference, request_id: str | None, loaded: Loaded, scores: Scores) -> dict[str, Any]:
    """The OIP response: the requested outputs, flat, row-major."""
    n = len(inference.dh)
    by_name = {output.name: output for output in outputs_of(loaded.model.study)}
    outputs = []
    for name in inference.outputs:
        output = by_name[name]
        array = np.asarray(getattr(scores, name), dtype=output.numpy_dtype)
        outputs.append(
            {
                "name": name,
                "shape": list(output.shape(n, scores.mean_mm.shape[1])),
                "datatype": DATATYPES[output.dtype],
                "data": array.ravel().tolist(),
            }
        )
    return {
        "model_name": loaded.ref["name"],
        "model_version": loaded.ref["version"],
        "id": request_id,
        "parameters": {"tolerance_mm": scores.tolerance_mm},
        "outputs": outputs,
    }
