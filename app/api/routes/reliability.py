"""``POST …/reliability``: the reliability analysis of ``atgp reliability`` over HTTP, returning
the document of ``reliability.json`` (registered for every model by
:func:`app.api.routes.v1.model_routes`, with the ``analyze`` scope).

The work is :func:`analyse` (plain, synchronous: a served model, the request, the settings
→ the document), run in a worker thread so the event loop keeps serving. It is bounded by
the settings: at most ``ATGP_RELIABILITY_MAX_SAMPLES`` samples a stage and
``ATGP_RELIABILITY_MAX_SECONDS`` seconds (a request may ask for less with ``max_seconds``;
the deadline is checked between chunks of work), and at most
``ATGP_RELIABILITY_CONCURRENCY`` analyses at a time per process (429 beyond), of which one API
key may hold ``ATGP_CLIENT_SHARE`` (at least one). Options past
the limits get 422 before any work; an analysis that runs past its time gets 504
``work-timeout``, as any work past its limit does (:mod:`app.api.limits`). What an analysis
holds in memory does not grow with its samples (it evaluates chunks of
:data:`app.analysis.response.CHUNK`): it reserves :data:`ANALYSIS_BYTES` of the memory budget
(:func:`app.api.admission.reserve`), so that analyses and batches share one budget. A client
that hangs up stops its analysis at the next chunk (:func:`app.api.limits.checkpoint`).

The body must be ``application/json`` (``{}`` for every default): a web page's cross-site
form post, whose types are text/plain and the form encodings, is refused with 415.
"""

from __future__ import annotations

import threading
from typing import Annotated, Any, Literal

from fastapi import Request, Response
from pydantic import AllowInfNan, BaseModel, ConfigDict, Field

from app.analysis.reliability import DEFAULT_SAMPLES, MAX_SAMPLES, MAX_TOLERANCES, reliability
from app.analysis.response import WorkLimitExceeded
from app.api.admission import reserve
from app.api.auth import KeyRing
from app.api.body import JSON, parse_json, read_body, require_media
from app.api.deps import Serving, principal_of
from app.api.encode import json_bytes
from app.api.errors import ApiProblem, invalid_input
from app.api.limits import checkpoint, run_blocking_for
from app.api.openapi import problems, ref, request_body
from app.api.settings import Settings
from app.domain.study import TOLERANCE_MAX_MM
from app.scoring import ServedModel

__all__ = ["DOC", "OPENAPI", "RESPONSES", "ReliabilityDocument", "ReliabilityRequest", "analyse", "serve"]

# Measured (tracemalloc, default model): 77 MiB peak for 10^5 and 10^6 samples of crude MC,
# 79 MiB with --sensitivity, 108 MiB for method auto (importance sampling and subset
# simulation); the margin covers the interpreter's own allocations.
ANALYSIS_BYTES = 128 * 2**20
# The analysis checks its own deadline between chunks; the thread's limit is a backstop for
# a chunk that never returns, a little later so that the analysis's own check answers first.
_BACKSTOP_S = 5.0

Tolerance = Annotated[float, AllowInfNan(False), Field(gt=0, le=TOLERANCE_MAX_MM)]


class ReliabilityRequest(BaseModel):
    """The options of ``atgp reliability``, with the same defaults."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,  # JSON's own types: no "1" for 1, no false for 0
        json_schema_extra={"examples": [{"tolerance_mm": [1.35, 2.0, 2.4], "samples": 200_000, "sensitivity": True}]},
    )

    tolerance_mm: list[Tolerance] | None = Field(
        None,
        min_length=1,
        max_length=MAX_TOLERANCES,
        description="Tolerances (mm); default: 25 over [0.5, 2] × the study's, the study's among them.",
    )
    samples: int = Field(
        DEFAULT_SAMPLES,
        ge=1,
        le=MAX_SAMPLES,
        description="Surrogate evaluations of each stage (crude MC, each rare-event run, the Sobol "
        "design); at most ATGP_RELIABILITY_MAX_SAMPLES.",
    )
    method: Literal["auto", "mc", "subset", "is"] = Field(
        "auto",
        description="mc: crude Monte Carlo; is: cross-entropy importance sampling; subset: subset "
        "simulation; auto: crude MC, then the rare-event methods where its CoV exceeds 10 %.",
    )
    sensitivity: bool = Field(False, description="Also the Sobol indices of the largest deviation.")
    seed: int = Field(1, ge=0, le=2**63 - 1, description="Seed of every draw.")
    max_seconds: Annotated[float, AllowInfNan(False)] | None = Field(
        None, gt=0, description="Time limit of this analysis (s); default and most: ATGP_RELIABILITY_MAX_SECONDS."
    )


class CurvePoint(BaseModel):
    tolerance_mm: float
    pf: float
    pf_ci95: list[float] = Field(min_length=2, max_length=2, description="95 % interval [low, high].")
    cov: float | None = Field(description="Coefficient of variation; null where Pf is 0.")
    method: Literal["mc", "subset", "is"]
    evaluations: int = Field(description="Surrogate evaluations of the run that gave this point.")


class Sensitivity(BaseModel):
    output: Literal["max_deviation_mm"]
    first_order: dict[str, float]
    total: dict[str, float]
    first_order_ci95: dict[str, list[float]]
    total_ci95: dict[str, list[float]]


class ModelName(BaseModel):
    name: str
    version: str


_EXAMPLE: dict[str, Any] = {
    "model": {"name": "default", "version": "20261215T033550215048Z"},
    "study": "ur5-paper",
    "curve": [
        {"tolerance_mm": 1.35, "pf": 0.01395, "pf_ci95": [0.01372, 0.01418], "cov": 0.0084, "method": "mc",
         "evaluations": 1000000},
        {"tolerance_mm": 2.4, "pf": 4.28e-7, "pf_ci95": [4.22e-7, 4.34e-7], "cov": 0.0065, "method": "is",
         "evaluations": 1000000},
    ],
    "sensitivity": {
        "output": "max_deviation_mm",
        "first_order": {"a2": 0.504, "a3": 0.330},
        "total": {"a2": 0.557, "a3": 0.404},
        "first_order_ci95": {"a2": [0.496, 0.513], "a3": [0.323, 0.337]},
        "total_ci95": {"a2": [0.551, 0.563], "a3": [0.398, 0.409]},
    },
    "details": {"method": "auto", "samples": 1000000, "seed": 1, "evaluations": 3000000, "seconds": 9.9},
}  # fmt: skip


class ReliabilityDocument(BaseModel):
    """The document of ``reliability.json``; ``sensitivity`` only when asked."""

    model_config = ConfigDict(json_schema_extra={"examples": [_EXAMPLE]})

    model: ModelName
    study: str
    curve: list[CurvePoint]
    sensitivity: Sensitivity | None = Field(None, description="Present only when asked for.")
    details: dict[str, Any] = Field(description="What the run was: seed, samples, time, evaluations, figures' data.")


DOC = """Pf against tolerance (each with its 95 % interval, CoV, method and surrogate
evaluations), rare events by importance sampling or subset simulation, and optionally Sobol
indices, for the served model's study: the document `atgp reliability` writes as
`reliability.json`. Failure: any step deviating from the nominal trajectory by more than the
tolerance. Send `{}` for every default; the body must be `application/json` (415 otherwise, even
when empty)."""
RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"model": ReliabilityDocument, "description": "The reliability document."},
    **problems(400, 404, 413, 415, 422, 429, 503, 504),
}
OPENAPI = request_body(ref(ReliabilityRequest))

# analyses running in this process, against ATGP_RELIABILITY_CONCURRENCY, and per API key
_running = 0
_by_key: dict[str, int] = {}
_lock = threading.Lock()


def analyse(model: ServedModel, options: ReliabilityRequest, settings: Settings) -> dict[str, Any]:
    """The reliability document of ``model`` for ``options`` within ``settings``' limits.

    Raises :class:`ApiProblem`: 422 for options beyond the limits or that the model's study
    cannot serve, 504 ``work-timeout`` past the time limit. Blocking: run it in a thread.
    """
    if options.samples > settings.reliability_max_samples:
        msg = f"at most {settings.reliability_max_samples:,} samples (ATGP_RELIABILITY_MAX_SAMPLES)"
        raise invalid_input([{"loc": ["body", "samples"], "msg": msg, "type": "less_than_equal"}])
    limit = settings.reliability_max_seconds
    if options.max_seconds is not None and options.max_seconds > limit:
        msg = f"at most {limit:g} s (ATGP_RELIABILITY_MAX_SECONDS)"
        raise invalid_input([{"loc": ["body", "max_seconds"], "msg": msg, "type": "less_than_equal"}])
    seconds = options.max_seconds or limit
    try:
        return reliability(
            model,
            options.tolerance_mm,
            options.samples,
            options.method,
            options.sensitivity,
            options.seed,
            max_seconds=seconds,
            progress=lambda _evaluations, _stage: checkpoint(),  # after every chunk
        )
    except WorkLimitExceeded:
        raise ApiProblem(
            504,
            "work-timeout",
            f"the analysis did not finish within {seconds:g} s; ask for fewer samples or tolerances, "
            "or a larger max_seconds (at most ATGP_RELIABILITY_MAX_SECONDS)",
        ) from None
    except ValueError as exc:  # what the study cannot serve: no uncertain column
        field = "sensitivity" if options.sensitivity else "method"
        raise invalid_input([{"loc": ["body", field], "msg": str(exc), "type": "value_error"}]) from None


def _too_many(detail: str) -> ApiProblem:
    return ApiProblem(429, "too-many-analyses", detail, headers={"Retry-After": "5"})


async def serve(serving: Serving, request: Request) -> Response:
    """The analysis of the model ``serving`` holds, as asked by ``request``'s body."""
    global _running
    settings, model = serving.runtime.settings, serving.loaded.model
    require_media(request, (JSON,))
    body = await read_body(request, settings.max_body_bytes)
    options = parse_json(ReliabilityRequest, body if body.strip() else b"{}")
    await reserve(request, ANALYSIS_BYTES, "a reliability analysis")  # 503 if the budget stays full
    keys: KeyRing = request.app.state.keys
    principal = principal_of(request.scope)
    key = principal.name if keys.enabled and principal is not None else None
    most = max(1, int(settings.client_share * settings.reliability_concurrency))
    with _lock:
        if _running >= settings.reliability_concurrency:
            raise _too_many(
                f"{_running} reliability analyses are running (ATGP_RELIABILITY_CONCURRENCY); retry later"
            )
        if key is not None and _by_key.get(key, 0) >= most:
            raise _too_many(
                f"the API key {key!r} runs {_by_key[key]} reliability analyses, its share "
                "(ATGP_CLIENT_SHARE of ATGP_RELIABILITY_CONCURRENCY); retry when one has finished"
            )
        _running += 1
        if key is not None:
            _by_key[key] = _by_key.get(key, 0) + 1
    try:
        seconds = (options.max_seconds or settings.reliability_max_seconds) + _BACKSTOP_S
        doc = await run_blocking_for(request, seconds, analyse, model, options, settings)
    finally:
        with _lock:
            _running -= 1
            if key is not None:
                _by_key[key] -= 1
                if not _by_key[key]:
                    del _by_key[key]
    return Response(json_bytes(doc), media_type=JSON)
