"""Request and response models of ``/v1`` and the service's operational routes.

The request models validate bodies (parsed with ``model_validate_json`` straight from the
bytes: strict numbers, no NaN or ±Infinity, no unknown fields, exact shapes; the first bad
element stops validation so a huge bad batch costs one error, not millions). The response
models only document the schema: responses are serialised once from arrays, not
re-validated. Column-dependent bounds (angles vs lengths) cannot be expressed per list
item, so :mod:`app.api.arrays` checks them; they are stated here and in ``GET /v1/schema``.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, Strict
from pydantic.types import FailFast

from app.domain.kinematics import (
    ANGLE_COLUMNS,
    COLUMNS,
    N_COLUMNS,
    N_STEPS,
    nominal_dh,
    nominal_trajectory_mm,
)

__all__ = [
    "ANGLE_LIMIT_DEG",
    "LENGTH_MAX_MM",
    "TOLERANCE_MAX_MM",
    "ApiSchema",
    "BatchRequest",
    "BatchResponse",
    "Liveness",
    "ModelManifest",
    "ModelRef",
    "PredictRequest",
    "PredictResponse",
    "Problem",
    "Readiness",
    "ReloadResult",
    "Summary",
    "SummaryOnlyResponse",
    "Tolerance",
    "Trajectory",
]

ANGLE_LIMIT_DEG = 360.0  # |angle| ≤ 360 deg
LENGTH_MAX_MM = 10_000.0  # 0 < length ≤ 10,000 mm
BOUNDS_TEXT = (
    f"Angles (theta*, alpha*) in degrees with |angle| ≤ {ANGLE_LIMIT_DEG:g}; lengths (d*, a*) in "
    f"millimetres with 0 < length ≤ {LENGTH_MAX_MM:g}. Numbers only: no strings, booleans, null, NaN or "
    "±Infinity."
)

Number = Annotated[float, Strict(), AllowInfNan(False)]
Row = Annotated[list[Number], Field(min_length=N_COLUMNS, max_length=N_COLUMNS), FailFast()]
Trajectory = Annotated[
    list[Row],
    Field(
        min_length=N_STEPS,
        max_length=N_STEPS,
        description=f"{N_STEPS} time steps × {N_COLUMNS} DH parameters, columns in the order "
        f"{' '.join(COLUMNS)}. {BOUNDS_TEXT}",
    ),
    FailFast(),
]
# A kilometre: far beyond any deviation a UR5 can show, and small enough to square (p_fail
# works with tolerance², which overflows float64 above ~1.3e154 mm).
TOLERANCE_MAX_MM = 1e6
Tolerance = Annotated[
    float,
    Strict(),
    AllowInfNan(False),
    Field(
        gt=0,
        le=TOLERANCE_MAX_MM,
        description="Step tolerance in mm (0 < tolerance ≤ 1e6); the model's default when omitted.",
    ),
]

_NOMINAL_DH = nominal_dh().tolist()
_NOMINAL_MM = np.round(nominal_trajectory_mm(), 3).tolist()
_MODEL_EXAMPLE: dict[str, Any] = {"name": "ur5-atgp", "version": "20260101T000000Z"}
_SUMMARY_EXAMPLE: dict[str, Any] = {
    "n": 1,
    "failures": 0,
    "pf": 0.0,
    "reliability": 1.0,
    "pf_ci95": [0.0, 0.7935],
}
_RESULT_EXAMPLE: dict[str, Any] = {
    "model": _MODEL_EXAMPLE,
    "tolerance_mm": 1.35,
    "mean_mm": _NOMINAL_MM,
    "std_mm": [[0.001] * 3] * N_STEPS,
    "nominal_mm": _NOMINAL_MM,
    "deviation_mm": [0.0] * N_STEPS,
    "p_fail": [0.0] * N_STEPS,
    "pass": [True] * N_STEPS,
    "trajectory_pass": True,
    "out_of_domain": False,
}
PREDICT_EXAMPLE: dict[str, Any] = {"dh": _NOMINAL_DH, "tolerance_mm": 1.35}
BATCH_EXAMPLE: dict[str, Any] = {"dh": [_NOMINAL_DH], "tolerance_mm": 1.35}


def _batched(example: dict[str, Any]) -> dict[str, Any]:
    out = {k: [v] if k not in ("model", "tolerance_mm", "nominal_mm") else v for k, v in example.items()}
    return {**out, "summary": _SUMMARY_EXAMPLE}


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PredictRequest(_Request):
    """One trajectory to score."""

    model_config = ConfigDict(json_schema_extra={"examples": [PREDICT_EXAMPLE]})

    dh: Trajectory
    tolerance_mm: Tolerance | None = None


class BatchRequest(_Request):
    """N trajectories to score (N ≥ 1, at most ``ATGP_MAX_BATCH_JSON``)."""

    model_config = ConfigDict(json_schema_extra={"examples": [BATCH_EXAMPLE]})

    dh: Annotated[list[Trajectory], Field(min_length=1, description="N × 10 × 15."), FailFast()]
    tolerance_mm: Tolerance | None = None


class ModelRef(BaseModel):
    name: str
    version: str


class Summary(BaseModel):
    """Crude Monte Carlo over the batch: failures = trajectories with a failing step."""

    model_config = ConfigDict(json_schema_extra={"examples": [_SUMMARY_EXAMPLE]})

    n: int
    failures: int
    pf: float
    reliability: float
    pf_ci95: tuple[float, float] = Field(description="95 % Wilson interval for pf.")


_ARRAY_DOCS = {
    "mean_mm": "Predicted end-effector (x, y, z) per step, mm.",
    "std_mm": "Predictive standard deviation per step and axis, mm.",
    "nominal_mm": "Nominal trajectory (10 × 3, mm); the same for every trajectory.",
    "deviation_mm": "‖mean − nominal‖ per step, mm.",
    "p_fail": "P(true deviation > tolerance) per step under the predictive distribution.",
    "pass": "deviation_mm ≤ tolerance_mm per step.",
    "trajectory_pass": "Every step passes.",
    "out_of_domain": "The surrogate flags the input as outside its training domain.",
}


def _doc(name: str) -> Any:
    return Field(description=_ARRAY_DOCS[name])


class PredictResponse(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [_RESULT_EXAMPLE]})

    model: ModelRef
    tolerance_mm: float
    mean_mm: list[list[float]] = _doc("mean_mm")
    std_mm: list[list[float]] = _doc("std_mm")
    nominal_mm: list[list[float]] = _doc("nominal_mm")
    deviation_mm: list[float] = _doc("deviation_mm")
    p_fail: list[float] = _doc("p_fail")
    pass_: list[bool] = Field(alias="pass", description=_ARRAY_DOCS["pass"])
    trajectory_pass: bool = _doc("trajectory_pass")
    out_of_domain: bool = _doc("out_of_domain")


class BatchResponse(BaseModel):
    """The fields of :class:`PredictResponse` with a leading N axis, plus the summary."""

    model_config = ConfigDict(json_schema_extra={"examples": [_batched(_RESULT_EXAMPLE)]})

    model: ModelRef
    tolerance_mm: float
    mean_mm: list[list[list[float]]] = _doc("mean_mm")
    std_mm: list[list[list[float]]] = _doc("std_mm")
    nominal_mm: list[list[float]] = _doc("nominal_mm")
    deviation_mm: list[list[float]] = _doc("deviation_mm")
    p_fail: list[list[float]] = _doc("p_fail")
    pass_: list[list[bool]] = Field(alias="pass", description=_ARRAY_DOCS["pass"])
    trajectory_pass: list[bool] = _doc("trajectory_pass")
    out_of_domain: list[bool] = _doc("out_of_domain")
    summary: Summary


class SummaryOnlyResponse(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={"examples": [{"model": _MODEL_EXAMPLE, "summary": _SUMMARY_EXAMPLE}]}
    )

    model: ModelRef
    summary: Summary


class ProblemField(BaseModel):
    loc: list[str | int] = Field(description='Path to the offending value, e.g. ["body", "dh", 3, 7].')
    msg: str
    type: str | None = None


class Problem(BaseModel):
    """RFC 9457 problem details."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "type": "urn:ur5-atgp:problem:invalid-input",
                    "title": "Invalid input",
                    "status": 422,
                    "detail": "body.dh[3][0]: theta1 = 400 deg is out of range (|angle| ≤ 360)",
                    "instance": "/v1/predict",
                    "errors": [
                        {
                            "loc": ["body", "dh", 3, 0],
                            "msg": "theta1 = 400 deg is out of range (|angle| ≤ 360)",
                            "type": "out_of_range",
                        }
                    ],
                }
            ]
        }
    )

    type: str
    title: str
    status: int
    detail: str
    instance: str
    errors: list[ProblemField]


class ModelManifest(BaseModel):
    """The bundle's manifest as written by the trainer (extra keys are passed through)."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={
            "examples": [
                {
                    **_MODEL_EXAMPLE,
                    "created": "2026-01-01T00:00:00Z",
                    "config": {"preset": "paper"},
                    "schema": {"input": {"shape": [N_STEPS, N_COLUMNS], "columns": list(COLUMNS)}},
                    "nominal_mm": _NOMINAL_MM,
                    "tolerance_mm": 1.35,
                    "training": {"n_target": 27, "seconds": 3.1},
                    "evaluation": {"rmse_mm": [0.01, 0.01, 0.01]},
                }
            ]
        },
    )

    name: str
    version: str
    created: str | None = None
    config: dict[str, Any] = Field(default_factory=dict)
    schema_: dict[str, Any] = Field(default_factory=dict, alias="schema")
    nominal_mm: list[list[float]]
    tolerance_mm: float = Field(
        description="The served default tolerance (ATGP_TOLERANCE_MM overrides the bundle's)."
    )
    training: dict[str, Any] = Field(default_factory=dict)
    evaluation: dict[str, Any] | None = None


class ColumnSpec(BaseModel):
    name: str
    unit: str
    min: float
    max: float
    min_exclusive: bool


class TensorSpec(BaseModel):
    shape: list[int | str]
    batch_shape: list[int | str]
    columns: list[ColumnSpec] | list[str]
    units: str


def _column(name: str) -> dict[str, Any]:
    if name in ANGLE_COLUMNS:
        return {
            "name": name,
            "unit": "deg",
            "min": -ANGLE_LIMIT_DEG,
            "max": ANGLE_LIMIT_DEG,
            "min_exclusive": False,
        }
    return {"name": name, "unit": "mm", "min": 0.0, "max": LENGTH_MAX_MM, "min_exclusive": True}


SCHEMA: dict[str, Any] = {
    "input": {
        "name": "dh",
        "shape": [N_STEPS, N_COLUMNS],
        "batch_shape": ["N", N_STEPS, N_COLUMNS],
        "columns": [_column(c) for c in COLUMNS],
        "units": "deg for angles, mm for lengths",
    },
    "output": {
        "name": "position_mm",
        "shape": [N_STEPS, 3],
        "batch_shape": ["N", N_STEPS, 3],
        "columns": ["x", "y", "z"],
        "units": "mm",
    },
}


class ApiSchema(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [SCHEMA]})

    input: TensorSpec
    output: TensorSpec


class ReloadStatus(BaseModel):
    ok: bool
    at: str = Field(description="UTC time of the attempt, ISO 8601.")
    trigger: str = Field(description="startup, signal or http.")
    error: str | None = None


class Liveness(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"live": True}]})

    live: bool


class Readiness(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {"ready": True, "model": _MODEL_EXAMPLE, "reason": None, "last_reload": None},
                {
                    "ready": False,
                    "model": None,
                    "reason": "BundleNotFound: no bundle in model_store",
                    "last_reload": {
                        "ok": False,
                        "at": "2026-01-01T00:00:00Z",
                        "trigger": "startup",
                        "error": "BundleNotFound: no bundle in model_store",
                    },
                },
            ]
        }
    )

    ready: bool
    model: ModelRef | None
    reason: str | None
    last_reload: ReloadStatus | None


class ReloadResult(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={"examples": [{"ok": True, "model": _MODEL_EXAMPLE, "previous": _MODEL_EXAMPLE}]}
    )

    ok: bool
    model: ModelRef
    previous: ModelRef | None
