"""Request and response models of ``/v1`` and the service's operational routes.

The request models validate bodies (parsed with ``model_validate_json`` straight from the
bytes: strict numbers, no NaN or ±Infinity, no unknown fields, exact shapes; the first bad
element stops validation so a huge bad batch costs one error, not millions). Their shape is
the study's, so they are built per (T, C) by :func:`request_models`; bounds are the study's
own check (:meth:`app.domain.study.Study.check_dh`), applied after parsing. The response
models here only document routes whose shape does not depend on a study; what does
(predictions, OIP tensors) is written from the study and :func:`app.scoring.outputs_of` by
:mod:`app.api.contract`.
"""

from __future__ import annotations

from functools import cache
from typing import Annotated, Any, Literal, cast

from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, Strict, create_model
from pydantic.types import FailFast

from app.bundles.manifest import Artifact, Manifest
from app.domain.study import SPEC_STUDY, Study
from app.domain.study import Tolerance as StepTolerance
from app.domain.study_io import io_schema
from app.scoring import outputs_of

__all__ = [
    "ApiSchema",
    "Liveness",
    "ModelList",
    "ModelManifest",
    "ModelRef",
    "Number",
    "Options",
    "Problem",
    "Readiness",
    "ReloadResult",
    "RepositoryIndexEntry",
    "RepositoryIndexRequest",
    "Summary",
    "Tolerance",
    "WorkerEntry",
    "WorkersReport",
    "model_schema",
    "request_models",
    "trajectory_type",
]

Number = Annotated[float, Strict(), AllowInfNan(False)]
Tolerance = Annotated[
    StepTolerance,
    Strict(),
    Field(description="Step tolerance in mm (0 < tolerance ≤ 1e6); the model's default when omitted."),
]


class Options(BaseModel):
    """The fields of a ``/v1`` prediction body other than ``dh``, with their rules. The request
    models extend it, so that these fields can be judged alone by the same rules."""

    model_config = ConfigDict(extra="forbid")

    tolerance_mm: Tolerance | None = None


@cache
def trajectory_type(n_steps: int, n_columns: int) -> Any:
    """The type of one (T, C) DH matrix as nested lists: T rows of C strict numbers."""
    row = Annotated[list[Number], Field(min_length=n_columns, max_length=n_columns), FailFast()]
    return Annotated[list[row], Field(min_length=n_steps, max_length=n_steps), FailFast()]


@cache
def request_models(n_steps: int, n_columns: int) -> tuple[type[Options], type[Options]]:
    """The single and batch request models of (T, C) = (n_steps, n_columns) DH matrices."""
    trajectory = trajectory_type(n_steps, n_columns)
    single = create_model(f"PredictRequest{n_steps}x{n_columns}", __base__=Options, dh=(trajectory, ...))
    batch = create_model(
        f"BatchRequest{n_steps}x{n_columns}",
        __base__=Options,
        dh=(Annotated[list[trajectory], Field(min_length=1), FailFast()], ...),  # type: ignore[valid-type]
    )
    return cast(type[Options], single), cast(type[Options], batch)


_MODEL_EXAMPLE: dict[str, Any] = {"name": "default", "version": "20260101T000000000000Z"}
_SUMMARY_EXAMPLE: dict[str, Any] = {
    "n": 1,
    "failures": 0,
    "pf": 0.0,
    "reliability": 1.0,
    "pf_ci95": [0.0, 0.7935],
}


class ModelRef(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [_MODEL_EXAMPLE]})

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
                    "detail": "body.dh[3][0]: theta1 = 400 deg is outside [-360, 360] deg",
                    "instance": "/v1/predict",
                    "errors": [
                        {
                            "loc": ["body", "dh", 3, 0],
                            "msg": "theta1 = 400 deg is outside [-360, 360] deg",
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


# The public manifest of a default-preset bundle, made by the one manifest model (so it
# cannot drift from what the store writes); tests/bundles/test_manifest.py holds a trained
# bundle's public manifest to ModelManifest.
_FULL_MANIFEST = Manifest(
    format=2,
    **_MODEL_EXAMPLE,
    created="2026-01-01T00:00:00.000000Z",
    sequence=1,
    libraries={"python": "3.11.7", "numpy": "2.4.6", "scikit-learn": "1.9.1"},
    artifacts={
        "surrogate.json": Artifact(file="surrogate.json", sha256="5e98" + "0" * 60, bytes=7638),
        "surrogate.npz": Artifact(file="surrogate.npz", sha256="d65a" + "0" * 60, bytes=4748294),
    },
    study=SPEC_STUDY.to_dict(),
    config={"preset": "default", "seed": 0, "pool_size": 20000, "max_labels": 30},
    seed=0,
    model={"features": "kinematic", "kernel": "linear", "angle_squares": "largest", "prior": "none"},
    schema_=io_schema(SPEC_STUDY),
    nominal_mm=SPEC_STUDY.nominal_trajectory_mm()[:1].tolist(),
    tolerance_mm=1.35,
    fallback_std_mm=[0.0026, 0.0027, 0.0011],
    training={"target_labels": 26, "source_samples": 100, "stopped": "target", "seconds": 2.75},
    provenance={"labels": {"source": "command", "command": "/opt/cell/bin/measure --arm 3"}},
)
_MANIFEST_EXAMPLE: dict[str, Any] = _FULL_MANIFEST.public()
FULL_MANIFEST_EXAMPLE: dict[str, Any] = _FULL_MANIFEST.to_dict()  # what admin sees: the provenance too

# The manifest as anyone with ``read`` sees it: every field of the manifest but
# ``provenance`` (local paths and command lines: admin only).
ModelManifest = create_model(
    "ModelManifest",
    __config__=ConfigDict(populate_by_name=True, json_schema_extra={"examples": [_MANIFEST_EXAMPLE]}),
    __doc__="The bundle's public manifest: identity, format, study, config, schema and the training summary.",
    **{k: (f.annotation, f) for k, f in Manifest.model_fields.items() if k != "provenance"},  # type: ignore[call-overload]
)


class ColumnSpec(BaseModel):
    name: str
    unit: Literal["deg", "mm"]
    min: float
    max: float
    min_exclusive: bool
    max_exclusive: bool


class InputSpec(BaseModel):
    name: str
    shape: list[int]
    batch_shape: list[int | str]
    columns: list[ColumnSpec]
    convention: str


class OutputSpec(BaseModel):
    name: str
    dtype: Literal["float64", "bool"]
    shape: list[int | str] = Field(description='"N" is the number of trajectories.')
    meaning: str


def model_schema(ref: dict[str, str], study: Study) -> dict[str, Any]:
    """A model's input (its study's columns, units and bounds) and its outputs, as ``…/schema`` says."""
    low, high, low_x, high_x = study.bounds
    steps, columns = study.n_steps, study.n_columns
    return {
        "model": ref,
        "study": study.name,
        "input": {
            "name": "dh",
            "shape": [steps, columns],
            "batch_shape": ["N", steps, columns],
            "columns": [
                {
                    "name": name,
                    "unit": study.units[j],
                    "min": float(low[j]),
                    "max": float(high[j]),
                    "min_exclusive": bool(low_x[j]),
                    "max_exclusive": bool(high_x[j]),
                }
                for j, name in enumerate(study.columns)
            ],
            "convention": io_schema(study)["input"]["convention"],
        },
        "outputs": [
            {
                "name": output.name,
                "dtype": output.dtype,
                "shape": ["N" if d == "n" else steps if d == "T" else d for d in output.dims],
                "meaning": output.meaning,
            }
            for output in outputs_of(study)
        ],
    }


class ApiSchema(BaseModel):
    """A model's input (its study's DH columns, units and bounds) and outputs."""

    model_config = ConfigDict(json_schema_extra={"examples": [model_schema(_MODEL_EXAMPLE, SPEC_STUDY)]})

    model: ModelRef
    study: str
    input: InputSpec
    outputs: list[OutputSpec]


class ModelListEntry(BaseModel):
    name: str
    version: str | None
    state: Literal["READY", "UNAVAILABLE"]
    reason: str
    default: bool
    study: str | None = Field(description="The study's name; null while the model does not serve.")
    shape: list[int] | None = Field(description="[T, C] of one trajectory's DH matrix.")


class WorkerEntry(BaseModel):
    pid: int
    generation: int = Field(description="The reloads this worker has applied (app.api.workers).")
    models: dict[str, str] = Field(description="Name → the version it serves.")
    ok: bool = Field(description="Its last reload succeeded.")
    error: str | None = Field(None, description="Why not: it kept its previous versions.")


class ModelList(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "default": "default",
                    "models": [
                        {
                            **_MODEL_EXAMPLE,
                            "state": "READY",
                            "reason": "",
                            "default": True,
                            "study": "ur5-paper",
                            "shape": [10, 15],
                        }
                    ],
                }
            ]
        }
    )

    default: str | None
    models: list[ModelListEntry]
    workers: list[WorkerEntry] | None = Field(
        None, description="With several worker processes: each one's versions (null with one)."
    )


class RepositoryIndexRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"ready": True}]})

    ready: Annotated[bool, Strict()] = Field(False, description="Only the models ready for inference.")


class RepositoryIndexEntry(BaseModel):
    name: str
    version: str | None = None
    state: Literal["READY", "UNAVAILABLE"]
    reason: str


class ReloadStatus(BaseModel):
    ok: bool
    at: str = Field(description="UTC time of the attempt, ISO 8601.")
    trigger: str = Field(description="startup, signal, http, load or unload.")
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
                    "reason": "model not ready: BundleNotFound: no bundle in store model_store",
                    "last_reload": {
                        "ok": False,
                        "at": "2026-01-01T00:00:00Z",
                        "trigger": "startup",
                        "error": "BundleNotFound: no bundle in store model_store",
                    },
                },
            ]
        }
    )

    ready: bool = Field(description="The default model serves.")
    model: ModelRef | None
    reason: str | None
    last_reload: ReloadStatus | None


class WorkerFailure(BaseModel):
    pid: int
    error: str


class WorkersReport(BaseModel):
    """How the worker processes took a reload (app.api.workers)."""

    generation: int
    workers: int = Field(description="The live workers asked.")
    switched: int = Field(description="The workers that reloaded without error.")
    failed: list[WorkerFailure] = Field(description="Workers whose load failed: each keeps its previous version.")
    late: list[int] = Field(description="Workers that had not reloaded within ATGP_RELOAD_TIMEOUT_S.")


class ReloadResult(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "ok": True,
                    "model": _MODEL_EXAMPLE,
                    "previous": _MODEL_EXAMPLE,
                    "models": [{**_MODEL_EXAMPLE, "state": "READY", "reason": ""}],
                }
            ]
        }
    )

    ok: bool
    model: ModelRef | None = Field(description="The default model after the reload.")
    previous: ModelRef | None
    models: list[RepositoryIndexEntry]
    workers: WorkersReport | None = None

