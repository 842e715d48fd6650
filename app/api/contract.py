"""What one served model accepts and returns, as JSON Schema: the OpenAPI components of its study.

Everything here is derived from the model's study (its columns, their units and
:attr:`app.domain.study.Study.bounds`) and from :func:`app.scoring.outputs_of` it, so that the
document says exactly what the service accepts: per-column bounds and the sign rule are
``minimum`` / ``exclusiveMinimum`` / ``maximum`` / ``exclusiveMaximum`` keywords on
``prefixItems``, shapes are ``minItems`` / ``maxItems``. :func:`components` gives one model's
components under names ending in ``_<model name>``; :data:`KINDS` lists them, and the
operations of :mod:`app.api.routes` refer to them by kind (``#/components/schemas/<kind>``),
which :mod:`app.api.openapi` resolves per model.

FP32 tensors of the Open Inference Protocol are rounded to float32 before the bounds are
checked, so their bounds are those of the float64 numbers that round into bounds
(:func:`_fp32_bounds`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import TypeAdapter

from app.api.runtime import Loaded
from app.domain.study import Study, Tolerance
from app.scoring import Output, outputs_of, score

__all__ = ["KINDS", "components", "generic_components", "result_fields"]

KINDS = (
    "PredictRequest",
    "PredictResponse",
    "BatchRequest",
    "BatchResponse",
    "SummaryOnlyResponse",
    "InferRequest",
)
_REF = "#/components/schemas/{name}"
TOLERANCE: dict[str, Any] = {
    "type": "number",
    **TypeAdapter(Tolerance).json_schema(),  # the bounds
    "description": "Step tolerance in mm; the model's default when omitted.",
}
_MODEL_REF = {"$ref": _REF.format(name="ModelRef")}
_SUMMARY = {"$ref": _REF.format(name="Summary")}


def _nullable(schema: dict[str, Any]) -> dict[str, Any]:
    return {"anyOf": [schema, {"type": "null"}]}


def _array(items: dict[str, Any], length: int | None = None, *, min_items: int = 1) -> dict[str, Any]:
    if length is None:
        return {"type": "array", "items": items, "minItems": min_items}
    return {"type": "array", "items": items, "minItems": length, "maxItems": length}


# -- input --------------------------------------------------------------------------------
def _fp32_bounds(low: float, high: float, low_x: bool, high_x: bool) -> tuple[float, float, bool, bool]:
    """The float64 interval whose numbers round (to float32, nearest-even) into the given
    bounds: (low, high, low exclusive, high exclusive)."""
    f32 = np.float32
    lo = f32(low)  # comparisons below in float64 (Python floats), not float32
    if float(lo) < low or (low_x and float(lo) == low):
        lo = np.nextafter(lo, f32(np.inf))
    hi = f32(high)
    if float(hi) > high or (high_x and float(hi) == high):
        hi = np.nextafter(hi, f32(-np.inf))
    # Halfway to the neighbouring float32 (exact in float64); a tie rounds to the even one.
    lo_edge = (float(np.nextafter(lo, f32(-np.inf))) + float(lo)) / 2
    hi_edge = (float(hi) + float(np.nextafter(hi, f32(np.inf)))) / 2
    return lo_edge, hi_edge, f32(lo_edge) != lo, f32(hi_edge) != hi


def _column(study: Study, j: int, fp32: bool) -> dict[str, Any]:
    low, high, low_x, high_x = (b[j].item() for b in study.bounds)
    if fp32:
        low, high, low_x, high_x = _fp32_bounds(low, high, low_x, high_x)
    schema: dict[str, Any] = {"type": "number", "title": study.columns[j]}
    schema["exclusiveMinimum" if low_x else "minimum"] = low
    schema["exclusiveMaximum" if high_x else "maximum"] = high
    schema["description"] = f"{study.columns[j]}, {study.units[j]}, in {study.describe_bounds(j)}"
    return schema


def _row(study: Study, fp32: bool = False) -> dict[str, Any]:
    columns = [_column(study, j, fp32) for j in range(study.n_columns)]
    return {"type": "array", "prefixItems": columns, "items": False, "minItems": len(columns), "maxItems": len(columns)}


def _trajectory(study: Study, fp32: bool = False) -> dict[str, Any]:
    schema = _array(_row(study, fp32), study.n_steps)
    schema["description"] = (
        f"{study.n_steps} time steps × {study.n_columns} DH parameters of study {study.name}, in the "
        f"order {' '.join(study.columns)} (degrees, millimetres)."
    )
    return schema


def _body(properties: dict[str, Any], required: list[str], example: Any) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": properties,
        "required": required,
        "additionalProperties": False,
        "examples": [example],
    }


# -- outputs ------------------------------------------------------------------------------
def _output(output: Output, study: Study, single: bool) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "number" if output.dtype == "float64" else "boolean"}
    if output.minimum is not None:
        schema["minimum"] = output.minimum
    if output.maximum is not None:
        schema["maximum"] = output.maximum
    for dim in reversed(output.dims[1:] if single else output.dims):
        schema = _array(schema, None if dim == "n" else study.n_steps if dim == "T" else int(dim))
    schema["description"] = output.meaning
    return schema


def _nominal(study: Study) -> dict[str, Any]:
    schema = _array(_array({"type": "number"}, 3), study.n_steps)
    schema["description"] = f"The nominal trajectory ({study.n_steps} × 3, mm); the same for every trajectory."
    return schema


def result_fields(loaded: Loaded, single: bool) -> dict[str, Any]:
    """The properties of a prediction response of this model: the model, the tolerance, the
    nominal trajectory and every output of :data:`OUTPUTS`."""
    study = loaded.model.study
    return {
        "model": _MODEL_REF,
        "tolerance_mm": {"type": "number", "description": "The tolerance the steps were judged against, mm."},
        "nominal_mm": _nominal(study),
        **{output.name: _output(output, study, single) for output in outputs_of(study)},
    }


# -- OIP ----------------------------------------------------------------------------------
def _tensor(study: Study, datatype: str) -> dict[str, Any]:
    fp32 = datatype == "FP32"
    flat = _row(study, fp32)
    flat["prefixItems"] = flat["prefixItems"] * study.n_steps
    flat["minItems"] = flat["maxItems"] = study.n_steps * study.n_columns
    shape = [{"const": 1}, {"const": study.n_steps}, {"const": study.n_columns}]
    return {
        "type": "object",
        "properties": {
            "name": {"const": "dh"},
            "shape": {"type": "array", "prefixItems": shape, "items": False, "minItems": 3, "maxItems": 3},
            "datatype": {"const": datatype},
            "parameters": _nullable({"type": "object"}),
            "data": {"oneOf": [flat, _array(_trajectory(study, fp32), 1)]},
        },
        "required": ["name", "shape", "datatype", "data"],
        "additionalProperties": False,
    }


def _infer_request(study: Study, nominal: list[Any]) -> dict[str, Any]:
    outputs = {
        "type": "object",
        "properties": {"name": {"enum": [o.name for o in outputs_of(study)]}, "parameters": _nullable({"type": "object"})},
        "required": ["name"],
        "additionalProperties": False,
    }
    example = {
        "id": "42",
        "parameters": {"tolerance_mm": study.tolerance_mm},
        "inputs": [{"name": "dh", "shape": [1, study.n_steps, study.n_columns], "datatype": "FP64", "data": nominal}],
        "outputs": [{"name": "p_fail"}, {"name": "step_pass"}],
    }
    return _body(
        {
            "id": _nullable({"type": "string"}),
            "parameters": _nullable(
                {
                    "type": "object",
                    "properties": {"tolerance_mm": _nullable(TOLERANCE)},
                    "description": "tolerance_mm is honoured (null: the model's); other parameters are ignored.",
                }
            ),
            "inputs": {
                "type": "array",
                "items": {"oneOf": [_tensor(study, "FP64"), _tensor(study, "FP32")]},
                "minItems": 1,
                "maxItems": 1,
            },
            "outputs": _nullable({"type": "array", "items": outputs, "description": "All outputs when omitted."}),
        },
        ["inputs"],
        example,
    )


# -- components ---------------------------------------------------------------------------
def components(loaded: Loaded, max_batch: int) -> dict[str, dict[str, Any]]:
    """This model's components, named ``<kind>_<model name>`` for every kind of :data:`KINDS`."""
    from app.api.encode import result_body

    study = loaded.model.study
    nominal = study.nominal_dh()
    scores = score(loaded.model, nominal[None])
    single, batch = result_body(loaded, scores, single=True), result_body(loaded, scores, single=False)
    tolerance = _nullable(TOLERANCE)
    trajectories = _array(_trajectory(study), None)
    trajectories["maxItems"] = max_batch
    request = {"dh": _trajectory(study), "tolerance_mm": tolerance}
    made = {
        "PredictRequest": _body(request, ["dh"], {"dh": nominal.tolist()}),
        "PredictResponse": _body(result_fields(loaded, single=True), list(single), single),
        "BatchRequest": _body({**request, "dh": trajectories}, ["dh"], {"dh": [nominal.tolist()]}),
        "BatchResponse": _body(
            {**result_fields(loaded, single=False), "summary": _SUMMARY},
            [*batch, "summary"],
            {**batch, "summary": scores.summary.as_dict()},
        ),
        "SummaryOnlyResponse": _body(
            {"model": _MODEL_REF, "tolerance_mm": result_fields(loaded, True)["tolerance_mm"], "summary": _SUMMARY},
            ["model", "tolerance_mm", "summary"],
            {"model": loaded.ref, "tolerance_mm": scores.tolerance_mm, "summary": scores.summary.as_dict()},
        ),
        "InferRequest": _infer_request(study, nominal.ravel().tolist()),
    }
    return {f"{kind}_{loaded.name}": schema for kind, schema in made.items()}


def generic_components() -> dict[str, dict[str, Any]]:
    """Stand-ins under the plain kind names, for unnamed routes while no default model serves."""
    stand_in = {"type": "object", "description": "No default model serves: its schema is not known."}
    return {kind: {**stand_in, "examples": [{}]} for kind in KINDS}
