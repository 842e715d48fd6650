"""Open Inference Protocol (KServe V2) tensors: the request and response models and the
conversion between OIP tensors and the service's arrays, whatever carries them.

The one input is ``dh``, datatype FP32 or FP64, shape [N, T, C] of the model's study. Over
REST its numbers come as JSON ``data`` (flat row-major, or nested to the shape), or as
binary data after the JSON header (``parameters.binary_data_size``, the binary tensor
extension: :mod:`app.api.binary`); over gRPC as ``raw_input_contents`` or typed contents
(:mod:`app.api.grpc_server`). Each becomes a :class:`Tensor` and then one (n, T, C) float64
array through :func:`dh_from_tensor`, the one path, so every transport gives the same
numbers and the same errors. JSON values and typed contents count against
``ATGP_MAX_BATCH_JSON``; bytes (binary data, raw contents) against ``ATGP_MAX_BATCH_NPY``,
as NPY bodies do. The outputs are :func:`app.scoring.outputs_of` the model's study (FP64 or
BOOL, shape [N, ...]); a request may ask for a subset in ``outputs``, each as JSON or binary
data. ``parameters.tolerance_mm`` overrides the model's default tolerance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, Strict, TypeAdapter, ValidationError
from pydantic.types import FailFast

from app import __version__
from app.api.binary import input_bytes
from app.api.decode import check_batch_size, check_dh, wrong_shape
from app.api.errors import ApiProblem, from_validation_error, invalid_input
from app.api.runtime import Catalog, Loaded
from app.api.schemas import Number, Tolerance, trajectory_type
from app.api.settings import Settings
from app.domain.study import SPEC_STUDY, Study
from app.scoring import OUTPUTS, Scores, outputs_of

__all__ = [
    "DATATYPES",
    "INPUT_DATATYPES",
    "INPUT_NAME",
    "InferRequest",
    "InferResponse",
    "Inference",
    "ModelMetadata",
    "ModelReady",
    "ServerMetadata",
    "Tensor",
    "dh_from_tensor",
    "infer_response",
    "model_metadata",
    "output_arrays",
    "parse_infer",
    "parse_tolerance",
    "select_outputs",
]

INPUT_NAME = "dh"
# The protocol's binary data and raw contents are little-endian, row-major.
INPUT_DATATYPES: dict[str, np.dtype[Any]] = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}
DATATYPES = {"float64": "FP64", "bool": "BOOL"}  # an output's dtype (app.scoring.Output) → OIP datatype
_FLAT = TypeAdapter(Annotated[list[Number], FailFast()])
_TOLERANCE = TypeAdapter(Tolerance)
_INPUT_LOC = ("body", "inputs", 0)
# Parameters of the protocol's extensions this service does not offer: refused, not ignored,
# since ignoring them would answer something else than was asked.
_UNSUPPORTED = ("shared_memory_region", "shared_memory_byte_size", "shared_memory_offset", "classification")

Loc = tuple[str | int, ...]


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
    parameters: dict[str, Any] | None = Field(
        None, description="binary_data_size: the tensor's bytes follow the JSON header (binary tensor extension)."
    )
    data: list[Any] | None = Field(
        None, description="Row-major, flat or nested to the shape; bounds: the model's study. Absent for binary data."
    )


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
    parameters: dict[str, Any] | None = Field(
        None, description="binary_data_size, for an output sent as binary data after the JSON header."
    )
    data: list[float] | list[bool] | None = Field(None, description="Absent for an output sent as binary data.")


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
        json_schema_extra={"examples": [{"name": "ur5-atgp", "version": __version__, "extensions": ["binary_tensor_data", "model_repository"]}]}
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
    return invalid_input([{"loc": list(loc), "msg": msg}])


@dataclass(frozen=True)
class Tensor:
    """The ``dh`` input as a transport carries it, before any check.

    ``data`` is JSON values (flat or nested to the shape), a flat array of the datatype's
    numbers (gRPC typed contents), or bytes (binary data, raw contents: little-endian,
    row-major). ``loc`` is where the tensor is in the request and ``data_loc`` where its
    numbers are, both as the client wrote them; ``counted_as`` says which batch limit applies.
    """

    datatype: str
    shape: Sequence[int]
    data: list[Any] | NDArray[Any] | bytes | memoryview
    loc: Loc
    data_loc: Loc
    counted_as: Literal["json", "binary"]


@dataclass(frozen=True)
class Inference:
    """What an OIP request asks for, checked before any scoring."""

    dh: NDArray[np.float64]  # (n, T, C)
    tolerance_mm: float | None  # None: the model's
    outputs: list[str]
    binary: frozenset[str] = frozenset()  # the outputs to send as binary data


def parse_infer(
    request: InferRequest, loaded: Loaded, catalog: Catalog, settings: Settings, binary: memoryview | None = None
) -> Inference:
    """A REST request (its JSON header, and ``binary``: the bytes after it, if any) as an
    :class:`Inference`; 400 naming the field for anything wrong."""
    names = [tensor.name for tensor in request.inputs]
    if names != [INPUT_NAME]:
        raise _bad(f"expected exactly one input, {INPUT_NAME!r}; got {names}", "body", "inputs")
    given = request.inputs[0]
    _refuse_unsupported(given.parameters, (*_INPUT_LOC, "parameters"))
    raw = input_bytes(given.parameters, given.data is not None, binary)
    if raw is not None:
        tensor = Tensor(given.datatype, given.shape, raw, _INPUT_LOC, (*_INPUT_LOC, "binary_data"), "binary")
    elif given.data is not None:
        tensor = Tensor(given.datatype, given.shape, given.data, _INPUT_LOC, (*_INPUT_LOC, "data"), "json")
    else:
        raise _bad("give the numbers as data, or as binary data with parameters.binary_data_size", *_INPUT_LOC)
    dh = dh_from_tensor(tensor, loaded, catalog, settings)
    parameters = request.parameters or {}
    outputs, as_binary = select_outputs(
        [(o.name, o.parameters or {}) for o in request.outputs or ()],
        loaded.model.study,
        parameters.get("binary_data_output"),
    )
    return Inference(dh, parse_tolerance(parameters.get("tolerance_mm"), ("body", "parameters")), outputs, as_binary)


def _refuse_unsupported(parameters: dict[str, Any] | None, loc: Loc) -> None:
    for key in _UNSUPPORTED:
        if key in (parameters or {}):
            raise _bad(f"{key} is not supported by this server (no shared memory, no classification)", *loc, key)


def dh_from_tensor(tensor: Tensor, loaded: Loaded, catalog: Catalog, settings: Settings) -> NDArray[np.float64]:
    """The tensor as an (n, T, C) float64 array, checked by the model's study: its datatype,
    shape, batch size and number count first (nothing is decoded before), then every value."""
    study = loaded.model.study
    loc = tensor.loc
    dtype = INPUT_DATATYPES.get(tensor.datatype)
    if dtype is None:
        raise _bad(f"datatype must be FP32 or FP64, got {tensor.datatype!r}", *loc, "datatype")
    shape = tuple(tensor.shape)
    if len(shape) != 3:
        msg = f"shape must be [N, {study.n_steps}, {study.n_columns}] for study {study.name}, got {list(shape)}"
        raise _bad(msg, *loc, "shape")
    if shape[1:] != (study.n_steps, study.n_columns):
        raise wrong_shape(loaded, catalog, shape[1:], [*loc, "shape"], "the tensor")
    if tensor.counted_as == "binary":
        check_batch_size(shape[0], settings.max_batch_npy, [*loc, "shape", 0], "ATGP_MAX_BATCH_NPY")
    else:
        check_batch_size(shape[0], settings.max_batch_json, [*loc, "shape", 0], "ATGP_MAX_BATCH_JSON")
    count = math.prod(shape)
    data, nested = tensor.data, False
    if isinstance(data, bytes | memoryview):
        if len(data) != count * dtype.itemsize:
            msg = (
                f"shape {list(shape)} of {tensor.datatype} needs {count * dtype.itemsize} bytes "
                f"({count} values of {dtype.itemsize}), got {len(data)}"
            )
            raise _bad(msg, *tensor.data_loc)
        values: NDArray[Any] = np.frombuffer(data, dtype=dtype)
    elif isinstance(data, np.ndarray):
        values = data
    else:
        nested = bool(data) and isinstance(data[0], list)
        try:
            listed = (_nested(study.n_steps, study.n_columns) if nested else _FLAT).validate_python(data)
        except ValidationError as exc:
            raise from_validation_error(exc, tensor.data_loc) from None
        with np.errstate(over="ignore"):  # FP32 overflow becomes inf, which the study refuses
            values = np.asarray(listed, dtype=dtype)
    if values.size != count or (nested and values.shape != shape):
        got = list(values.shape) if nested else f"{values.size} values"
        raise _bad(f"data ({got}) does not match shape {list(shape)}", *tensor.data_loc)
    # float64 in C order, aligned (binary data sits at any offset of the body): a copy
    # unless it is already that, as an NPY body's little-endian float64 is.
    dh = np.require(values.reshape(shape), dtype=np.float64, requirements=("C", "A"))
    check_dh(loaded, dh, tensor.data_loc, layout="batch" if nested else "flat")
    return dh


def parse_tolerance(value: Any, loc: Loc) -> float | None:
    """``parameters.tolerance_mm`` (None: the model's), 400 naming it when out of bounds."""
    if value is None:
        return None
    try:
        return float(_TOLERANCE.validate_python(value))
    except ValidationError as exc:
        raise from_validation_error(exc, (*loc, "tolerance_mm")) from None


def select_outputs(
    requested: Sequence[tuple[str, dict[str, Any]]], study: Study, binary_data_output: Any = None
) -> tuple[list[str], frozenset[str]]:
    """The outputs to return, in the requested order (all of the study's, when none is
    named), and those to send as binary data: an output's ``binary_data`` parameter, else the
    request's ``binary_data_output`` (as Triton's clients set them)."""
    if binary_data_output is not None and not isinstance(binary_data_output, bool):
        raise _bad("binary_data_output must be true or false", "body", "parameters", "binary_data_output")
    everything = bool(binary_data_output)
    names = [output.name for output in outputs_of(study)]
    if not requested:
        return names, frozenset(names if everything else ())
    wanted = list(dict.fromkeys(name for name, _ in requested))
    unknown = [name for name in wanted if name not in names]
    if unknown:
        needs = [o.name for o in OUTPUTS if o.orientation and o.name in unknown]
        why = f"; {', '.join(needs)}: only a study with orientation_tolerance_deg has {'it' if len(needs) == 1 else 'them'}" if needs else ""
        raise _bad(f"unknown outputs {unknown}; this model has {names}{why}", "body", "outputs")
    binary = set()
    for i, (name, parameters) in enumerate(requested):
        _refuse_unsupported(parameters, ("body", "outputs", i, "parameters"))
        flag = parameters.get("binary_data", everything)
        if not isinstance(flag, bool):
            raise _bad("binary_data must be true or false", "body", "outputs", i, "parameters", "binary_data")
        if flag:
            binary.add(name)
    return wanted, frozenset(binary)


def output_arrays(inference: Inference, scores: Scores) -> dict[str, NDArray[Any]]:
    """The requested outputs (checked against the model's study by :func:`select_outputs`) as
    arrays of their table dtype, in the requested order."""
    by_name = {output.name: output for output in OUTPUTS}
    return {name: np.asarray(getattr(scores, name), dtype=by_name[name].numpy_dtype) for name in inference.outputs}


def infer_response(
    inference: Inference, request_id: str | None, loaded: Loaded, scores: Scores
) -> tuple[dict[str, Any], list[NDArray[Any]]]:
    """The OIP response: the requested outputs, flat, row-major; those asked for as binary
    data carry ``parameters.binary_data_size`` instead of ``data``, and come back as the
    arrays to send after the JSON, in order."""
    outputs, binary = [], []
    for name, array in output_arrays(inference, scores).items():
        output: dict[str, Any] = {"name": name, "shape": list(array.shape), "datatype": DATATYPES[str(array.dtype)]}
        if name in inference.binary:
            output["parameters"] = {"binary_data_size": array.nbytes}
            binary.append(array)
        else:
            output["data"] = array.ravel().tolist()
        outputs.append(output)
    response = {
        "model_name": loaded.ref["name"],
        "model_version": loaded.ref["version"],
        "id": request_id,
        "parameters": {"tolerance_mm": scores.tolerance_mm},
        "outputs": outputs,
    }
    return response, binary
