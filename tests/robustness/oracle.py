"""What the service should answer, computed independently of it from the request alone.

Given a route, the shape of the model it names and the request (body text parsed the way
Python's ``json`` parses it: last duplicate key wins, ``NaN``/``Infinity`` literals become
non-finite floats), each function returns ``None`` when the request is invalid, else the
:class:`Expected` scoring call. The bounds and strictness rules are those of
``docs/service.md`` and STUDY.md (angles within ±360 deg; a length keeps its nominal's
sign, within 10,000 mm), restated here rather than imported, so that a change in the
service shows up as a disagreement. What the oracle takes from a study is only its facts:
the number of steps, the columns' names and the nominal row.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.domain.study import Study

OUTPUTS = ("mean_mm", "std_mm", "deviation_mm", "p_fail", "step_pass", "trajectory_pass", "out_of_domain")
TOLERANCE_MAX_MM = 1e6  # the service's upper bound on tolerance_mm (app.domain.study.TOLERANCE_MAX_MM)


@dataclass(frozen=True)
class Shape:
    """What the oracle knows of a model's study: its facts, not its rules."""

    steps: int
    columns: tuple[str, ...]
    nominal: NDArray[np.float64]  # (C,): the first row of the nominal matrix

    @classmethod
    def of(cls, study: Study) -> Shape:
        return cls(study.n_steps, study.columns, study.nominal_dh()[0])

    @property
    def width(self) -> int:
        return len(self.columns)

    @property
    def angles(self) -> NDArray[np.bool_]:
        return np.array([c.startswith(("theta", "alpha")) for c in self.columns])


@dataclass(frozen=True)
class Expected:
    dh: NDArray[np.float64]  # (n, 10, 15), as the service will score it
    tolerance_mm: float | None  # None: the model's default
    outputs: tuple[str, ...] = OUTPUTS  # OIP: the requested outputs, in order


def parse(text: str | bytes) -> Any:
    """The JSON document, or a marker object for text Python's json refuses."""
    try:
        return json.loads(text)
    except (ValueError, RecursionError):
        return _UNPARSEABLE


_UNPARSEABLE = object()


def number(value: Any) -> float | None:
    """A strict JSON number as float: no bool, no string, finite."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        f = float(value)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def in_bounds(dh: NDArray[np.float64], shape: Shape) -> bool:
    angles = shape.angles
    angles_ok = (np.abs(dh) <= 360.0) | ~angles
    positive, negative = shape.nominal > 0, shape.nominal < 0
    lengths_ok = np.where(
        positive, (dh > 0.0) & (dh <= 10_000.0), np.where(negative, (dh < 0.0) & (dh >= -10_000.0), np.abs(dh) <= 10_000.0)
    )
    return bool(np.all(angles_ok & (lengths_ok | angles) & np.isfinite(dh)))


def trajectory(value: Any, shape: Shape) -> list[list[float]] | None:
    if not (isinstance(value, list) and len(value) == shape.steps):
        return None
    rows = []
    for row in value:
        if not (isinstance(row, list) and len(row) == shape.width):
            return None
        numbers = [number(v) for v in row]
        if any(v is None for v in numbers):
            return None
        rows.append(numbers)
    return rows  # type: ignore[return-value]


_INVALID = object()


def tolerance(doc: dict[str, Any], key: str = "tolerance_mm") -> float | object | None:
    """The tolerance, None when absent or null, _INVALID when wrong."""
    if key not in doc or doc[key] is None:
        return None
    t = number(doc[key])
    return t if t is not None and 0.0 < t <= TOLERANCE_MAX_MM else _INVALID


def query_tolerance(text: str | None) -> float | object | None:
    if text is None:
        return None
    try:
        t = float(text.strip())
    except ValueError:
        return _INVALID
    return t if math.isfinite(t) and 0.0 < t <= TOLERANCE_MAX_MM else _INVALID


def predict(doc: Any, shape: Shape) -> Expected | None:
    if doc is _UNPARSEABLE or not isinstance(doc, dict) or not set(doc) <= {"dh", "tolerance_mm"}:
        return None
    rows = trajectory(doc.get("dh"), shape)
    tol = tolerance(doc)
    if rows is None or tol is _INVALID:
        return None
    dh = np.asarray([rows], dtype=np.float64)
    return Expected(dh, tol) if in_bounds(dh, shape) else None  # type: ignore[arg-type]


def batch(doc: Any, limit: int, shape: Shape, query_tol: str | None = None) -> Expected | None:
    """A batch; a valid query tolerance, when given, is the one applied, whatever the body says."""
    if doc is _UNPARSEABLE or not isinstance(doc, dict) or not set(doc) <= {"dh", "tolerance_mm"}:
        return None
    items = doc.get("dh")
    if not (isinstance(items, list) and 1 <= len(items) <= limit):
        return None
    rows = [trajectory(item, shape) for item in items]
    body_tol, q_tol = tolerance(doc), query_tolerance(query_tol)
    if any(r is None for r in rows) or _INVALID in (body_tol, q_tol):
        return None
    dh = np.asarray(rows, dtype=np.float64)
    tol = q_tol if q_tol is not None else body_tol
    return Expected(dh, tol) if in_bounds(dh, shape) else None  # type: ignore[arg-type]


def _strict_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _optional_dict(value: Any) -> bool:
    return value is None or isinstance(value, dict)


def infer(doc: Any, limit: int, shape: Shape) -> Expected | None:
    """An Open Inference Protocol request (the models of app/api/oip.py, extra fields forbidden)."""
    if doc is _UNPARSEABLE or not isinstance(doc, dict):
        return None
    if not set(doc) <= {"id", "parameters", "inputs", "outputs"} or "inputs" not in doc:
        return None
    if not (doc.get("id") is None or isinstance(doc["id"], str)) or not _optional_dict(doc.get("parameters")):
        return None
    inputs, outputs = doc["inputs"], doc.get("outputs")
    if not (isinstance(inputs, list) and len(inputs) == 1):
        return None  # also: more than one input, or none, is refused
    tensor = inputs[0]
    if not (isinstance(tensor, dict) and set(tensor) <= {"name", "shape", "datatype", "parameters", "data"}):
        return None
    if not {"name", "shape", "datatype", "data"} <= set(tensor) or not _optional_dict(
        tensor.get("parameters")
    ):
        return None
    model = shape
    name, declared, datatype, data = tensor["name"], tensor["shape"], tensor["datatype"], tensor["data"]
    if name != "dh" or datatype not in ("FP32", "FP64") or not isinstance(data, list):
        return None
    if not (isinstance(declared, list) and all(_strict_int(s) and s >= 0 for s in declared)):
        return None
    if len(declared) != 3 or declared[1:] != [model.steps, model.width] or not 1 <= declared[0] <= limit:
        return None
    if outputs is not None:
        if not isinstance(outputs, list):
            return None
        for out in outputs:
            if not (isinstance(out, dict) and set(out) <= {"name", "parameters"} and "name" in out):
                return None
            if not isinstance(out["name"], str) or not _optional_dict(out.get("parameters")):
                return None
    wanted = tuple(dict.fromkeys(o["name"] for o in outputs)) if outputs else OUTPUTS
    if not set(wanted) <= set(OUTPUTS):
        return None
    nested = bool(data) and isinstance(data[0], list)
    if nested:
        rows = [trajectory(item, model) for item in data]
        if any(r is None for r in rows) or len(rows) != declared[0]:
            return None
        values: list[Any] = rows
    else:
        values = [number(v) for v in data]
        if any(v is None for v in values) or len(values) != math.prod(declared):
            return None
    dtype = np.float32 if datatype == "FP32" else np.float64
    with np.errstate(over="ignore"):  # FP32 overflow is inf, and inf is out of bounds
        dh = np.asarray(values, dtype=dtype).reshape(declared).astype(np.float64)
    tol = tolerance(doc.get("parameters") or {})
    if tol is _INVALID or not in_bounds(dh, model):
        return None
    return Expected(dh, tol, wanted)  # type: ignore[arg-type]
