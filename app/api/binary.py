"""The Open Inference Protocol's binary tensor data extension, over REST.

A request whose tensors travel as bytes says so with the ``Inference-Header-Content-Length``
header: the body is that many bytes of JSON (the usual inference request, each binary input
with ``parameters.binary_data_size`` instead of ``data``), then the inputs' bytes back to
back, in the order of the inputs (little-endian, row-major). A response does the same when
the request asks for an output as binary data (``binary_data`` on the output, or
``binary_data_output`` on the request: Triton's clients ask for every output so by default):
the header says where its JSON ends, the body is ``application/octet-stream``, and each
binary output has ``parameters.binary_data_size``. JSON and binary tensors mix freely.

The admission costs such a body before it is read, as it does an NPY body: the JSON header
is read first (:func:`body_cost`), and its shape, datatype and ``binary_data_size`` say how
many trajectories follow and whether their answer is binary or JSON.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pydantic_core
from numpy.typing import NDArray

from app.api.body import JSON
from app.api.cost import SPEC_NUMBERS_PER_STEP, SPEC_SHAPE, BodyCost, Output, estimate
from app.api.cost import body_cost as json_body_cost
from app.api.encode import json_bytes
from app.api.errors import ApiProblem, invalid_input

__all__ = ["HEADER", "body_cost", "encode", "header_length", "input_bytes", "split"]

HEADER = "Inference-Header-Content-Length"
_HEADER_LOC: tuple[str, ...] = ("header", HEADER.lower())
_SIZE_LOC: tuple[str | int, ...] = ("body", "inputs", 0, "parameters", "binary_data_size")
_BYTES = {"FP32": 4, "FP64": 8}


def _bad(msg: str, loc: Sequence[str | int]) -> ApiProblem:
    return invalid_input([{"loc": list(loc), "msg": msg}])


def header_length(value: str | None) -> int | None:
    """The ``Inference-Header-Content-Length`` header as a byte count (None when absent)."""
    if value is None:
        return None
    if not value.strip().isdigit():
        raise _bad(f"{HEADER} must be a byte count, got {value!r}", _HEADER_LOC)
    return int(value)


def split(body: bytes, length: int | None) -> tuple[bytes, memoryview | None]:
    """The JSON header and the binary data after it (None without the header)."""
    if length is None:
        return body, None
    if length > len(body):
        raise _bad(f"{HEADER} is {length} bytes, beyond the body's {len(body)}", _HEADER_LOC)
    view = memoryview(body)
    return bytes(view[:length]), view[length:]


def input_bytes(parameters: dict[str, Any] | None, has_data: bool, binary: memoryview | None) -> memoryview | None:
    """The bytes of the one input, when its ``binary_data_size`` claims them; 400 naming the
    field when the sizes and the body disagree. ``binary`` is what follows the JSON header."""
    size = (parameters or {}).get("binary_data_size")
    available = 0 if binary is None else len(binary)
    if size is None:
        if available:
            msg = f"the body holds {available} bytes after its JSON header that no input claims with binary_data_size"
            raise _bad(msg, _HEADER_LOC)
        return None
    if type(size) is not int or size < 0:
        raise _bad(f"binary_data_size must be a byte count, got {size!r}", _SIZE_LOC)
    if has_data:
        raise _bad("an input has either data or binary_data_size, not both", _SIZE_LOC)
    if binary is None:
        raise _bad(f"binary_data_size needs the {HEADER} header, which says where the binary data begins", _HEADER_LOC)
    if size != available:
        more = "less" if size > available else "more"
        msg = f"binary_data_size is {size} bytes, but the body holds {available} after its JSON header ({more})"
        raise _bad(msg, _SIZE_LOC)
    return binary


def encode(response: dict[str, Any], arrays: Sequence[NDArray[Any]]) -> tuple[bytes | memoryview, int | None]:
    """The response body: its JSON, then ``arrays`` (the binary outputs, in order) as
    little-endian bytes; and the JSON's length for the header (None: all JSON)."""
    header = json_bytes(response)
    if not arrays:
        return header, None
    buffer = bytearray(len(header) + sum(array.nbytes for array in arrays))
    buffer[: len(header)] = header
    offset = len(header)
    for array in arrays:  # written in place: one copy of each output, no join
        target = np.frombuffer(buffer, dtype=array.dtype.newbyteorder("<"), count=array.size, offset=offset)
        target[...] = array.ravel()
        offset += array.nbytes
    return memoryview(buffer), len(header)


def body_cost(
    prefix: bytes | None,
    declared: int | None,
    *,
    header_bytes: int,
    max_body_bytes: int,
    max_json_trajectories: int,
    shape: tuple[int, int] = SPEC_SHAPE,
    per_step_numbers: int = SPEC_NUMBERS_PER_STEP,
) -> BodyCost:
    """The admission's estimate for a body whose first ``header_bytes`` are its JSON header
    (``prefix``: what has arrived of the body, None before anything has), for a model of
    ``shape`` (T, C) whose outputs have ``per_step_numbers`` numbers a step.

    From the header: the trajectories its binary input declares (exact; 0 for one the route
    will refuse before decoding it) and whether any output is asked for as JSON (the dearest
    answer). Before anything has arrived (a client waiting for "100 Continue"), the body is
    taken to be what Triton's client sends by default: FP64 bytes, every output as binary
    data; the header, once read, corrects that, as an NPY header does. A header too long
    to be read first (over 64 KiB) holds numbers of its own: that body is costed as JSON.
    """
    size = declared if declared is not None else max_body_bytes
    values = shape[0] * shape[1]
    if prefix is not None and len(prefix) < header_bytes:  # only a header this long holds its numbers
        return _as_json(prefix, declared, max_body_bytes, max_json_trajectories, shape, per_step_numbers)
    request = _header(prefix, header_bytes)
    if request is not None and _json_input(request):
        return _as_json(prefix, declared, max_body_bytes, max_json_trajectories, shape, per_step_numbers)
    limit = None
    output: Output = "binary"
    if prefix is None:
        datatype, n, data_bytes = "FP64", max(0, size - header_bytes) // (values * 8), size - header_bytes
    elif request is None:  # not a JSON object: refused before anything is decoded
        datatype, n, data_bytes = "unreadable", 0, size - header_bytes
    else:
        datatype, n, data_bytes = _binary_input(request, shape)
        n = min(n, data_bytes // (values * _BYTES.get(datatype, 8)))
        output = "json" if _any_json_output(request) else "binary"
        if declared is None:  # the header says how long the body is
            size = limit = header_bytes + data_bytes
    what = f"{n:,} {datatype} trajectories as binary tensors, answered as {output}"
    # converted: FP32 to float64, or FP64 copied to an aligned array (the header ends anywhere)
    cost = estimate(size, output=output, npy=(n, True), shape=shape, per_step_numbers=per_step_numbers)
    return BodyCost(cost, what, body_limit=limit)


def _as_json(
    prefix: bytes | None,
    declared: int | None,
    max_body_bytes: int,
    max_json_trajectories: int,
    shape: tuple[int, int],
    per_step_numbers: int,
) -> BodyCost:
    return json_body_cost(
        JSON, declared, prefix, output="json", max_body_bytes=max_body_bytes,
        max_json_trajectories=max_json_trajectories, shape=shape, per_step_numbers=per_step_numbers,
    )  # fmt: skip


def _header(prefix: bytes | None, header_bytes: int) -> dict[str, Any] | None:
    if prefix is None or len(prefix) < header_bytes:
        return None
    try:
        parsed = pydantic_core.from_json(prefix[:header_bytes])
    except ValueError:
        return None
    return parsed if isinstance(parsed, dict) else None


def _input(request: dict[str, Any]) -> dict[str, Any]:
    inputs = request.get("inputs")
    first = inputs[0] if isinstance(inputs, list) and inputs else None
    return first if isinstance(first, dict) else {}


def _json_input(request: dict[str, Any]) -> bool:
    return "data" in _input(request)


def _binary_input(request: dict[str, Any], expected: tuple[int, int]) -> tuple[str, int, int]:
    """(datatype, trajectories, binary_data_size) of the request's input: its trajectories
    are 0 unless the route will decode them (FP32 or FP64, the model's shape, the bytes
    that shape needs)."""
    tensor = _input(request)
    datatype, shape = tensor.get("datatype"), tensor.get("shape")
    parameters = tensor.get("parameters")
    size = parameters.get("binary_data_size") if isinstance(parameters, dict) else None
    size = size if type(size) is int and size >= 0 else 0
    if not isinstance(datatype, str) or datatype not in _BYTES:
        return str(datatype), 0, size
    if not isinstance(shape, list) or len(shape) != 3 or not all(type(d) is int and d >= 0 for d in shape):
        return datatype, 0, size
    if tuple(shape[1:]) != expected or math.prod(shape) * _BYTES[datatype] != size:
        return datatype, 0, size
    return datatype, shape[0], size


def _any_json_output(request: dict[str, Any] | None) -> bool:
    request = request or {}
    everything = (request.get("parameters") or {}).get("binary_data_output") is True
    outputs = request.get("outputs") or []
    if not outputs:
        return not everything
    return any(
        (o.get("parameters") or {}).get("binary_data", everything) is not True for o in outputs if isinstance(o, dict)
    )
