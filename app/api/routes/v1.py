"""``/v1``: score trajectories, and describe the models and their schemas.

Every operation exists twice: under ``/v1/models/{name}/…`` for each served model
(:mod:`app.api.routes.models`), and at ``/v1/…`` for the default model. The handlers here
take the model a request is for (a :class:`~app.api.deps.Serving`) and are shared by both.

``POST …/predict`` is the hot path: a bare Starlette route that reads and validates the
body itself, scores inline (one trajectory costs well under a millisecond; a thread hop
would cost more than it saves), and serialises the response once. Batches are decoded,
scored and encoded in the thread pool so that the event loop keeps serving.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from starlette.routing import Match, Route
from starlette.types import Scope

from app.api import admission
from app.api.body import JSON, NPY, NPZ, read_body, require_media, wants_npz
from app.api.decode import check_batch_size, check_dh, dh_from_json, dh_from_npy
from app.api.deps import DefaultDep, RuntimeDep, Serving, default_model
from app.api.encode import batch_body, json_bytes, npz_body, result_body, summary_body
from app.api.limits import run_blocking
from app.api.openapi import kind, problems, request_body
from app.api.schemas import ApiSchema, ModelList, ModelManifest, model_schema
from app.api.workers import Workers
from app.domain.study import TOLERANCE_MAX_MM
from app.scoring import OUTPUTS, numbers_per_step

__all__ = ["HOT_ROUTES", "OPENAPI_PATHS", "HotRoute", "router"]

router = APIRouter(prefix="/v1", tags=["v1 (the default model)"])

BINARY = {"schema": {"type": "string", "format": "binary"}}
_NPZ_MEMBERS = ", ".join(
    f"`{o.name}` ({', '.join(map(str, o.dims)).replace('n', 'N')}{'; with an orientation tolerance' if o.orientation else ''})"
    for o in OUTPUTS
)

BATCH_DOC = f"""Score N trajectories.

**Request**: `application/json` (`{{"dh": N × T × C, "tolerance_mm"?}}`, N ≤ `ATGP_MAX_BATCH_JSON`), or
`application/x-npy`: the bytes of an `.npy` file holding one float32 or float64 (N, T, C) array
(either byte order, C or Fortran order, no pickles; N ≤ `ATGP_MAX_BATCH_NPY`). T × C is the model's
study's (`GET …/schema`). The `tolerance_mm` query parameter, when given, is the tolerance,
whatever the body says; the response's `tolerance_mm` is the one applied. Bodies over
`ATGP_MAX_BODY_BYTES` get 413.

**Response**: JSON by default: the fields of `…/predict` with a leading N axis (`nominal_mm`
stays T × 3) plus `summary`. With `Accept: application/x-npz`: an NPZ file (`numpy.savez`, no
pickles) with the arrays {_NPZ_MEMBERS}, `nominal_mm` (T, 3), and `header`, a uint8 array
holding UTF-8 JSON `{{"model", "tolerance_mm", "summary"}}`: read it with
`json.loads(np.load(f)["header"].tobytes())`. With `summary_only=true`: JSON
`{{"model", "tolerance_mm", "summary"}}` whatever the Accept header.
"""

SummaryOnly = Annotated[bool, Query(description="Return only the model, the tolerance and the summary.")]
QueryTolerance = Annotated[
    float | None,
    Query(
        gt=0,
        le=TOLERANCE_MAX_MM,
        allow_inf_nan=False,
        description="Tolerance (mm), for NPY bodies especially; it overrides the body's.",
    ),
]


# -- the handlers, shared by /v1/... and /v1/models/{name}/... --------------------------
async def predict_one(serving: Serving, request: Request) -> Response:
    """Predicted positions, their uncertainty and pass/fail per step for one (T, C) DH matrix."""
    runtime, loaded = serving.runtime, serving.loaded
    require_media(request, (JSON,))
    body = await read_body(request, runtime.settings.max_body_bytes)
    dh, tolerance_mm = dh_from_json(loaded, serving.catalog, body, single=True)
    check_dh(loaded, dh, ("body", "dh"), layout="single")
    scores = runtime.score(loaded, dh, tolerance_mm)
    return Response(json_bytes(result_body(loaded, scores, single=True)), media_type=JSON)


async def predict_batch(
    serving: Serving, request: Request, summary_only: bool, tolerance_mm: float | None
) -> Response:
    kind_ = require_media(request, (JSON, NPY))
    npz = wants_npz(request.headers.get("accept")) and not summary_only
    study = serving.loaded.model.study
    output: admission.Output = "summary" if summary_only else "npz" if npz else "json"
    admission.declare_output(request, output, (study.n_steps, study.n_columns), numbers_per_step(study))
    body = await read_body(request, serving.runtime.settings.max_body_bytes)
    return await run_blocking(request, _score_batch, serving, kind_, body, tolerance_mm, summary_only, npz)


def _score_batch(
    serving: Serving, kind_: str, body: bytes, query_tolerance_mm: float | None, summary_only: bool, npz: bool
) -> Response:
    runtime, loaded, settings = serving.runtime, serving.loaded, serving.runtime.settings
    if kind_ == NPY:
        dh, tolerance_mm = dh_from_npy(loaded, serving.catalog, body, settings.max_batch_npy), None
    else:
        dh, tolerance_mm = dh_from_json(loaded, serving.catalog, body, single=False)
        check_batch_size(len(dh), settings.max_batch_json, ["body", "dh"], "ATGP_MAX_BATCH_JSON")
        check_dh(loaded, dh, ("body", "dh"))
    if query_tolerance_mm is not None:
        tolerance_mm = query_tolerance_mm
    scores = runtime.score(loaded, dh, tolerance_mm)
    if summary_only:
        return Response(json_bytes(summary_body(loaded, scores)), media_type=JSON)
    if npz:
        return Response(npz_body(loaded, scores), media_type=NPZ)
    return Response(json_bytes(batch_body(loaded, scores)), media_type=JSON)


# -- the default model ---------------------------------------------------------------------
async def predict(request: Request) -> Response:
    return await predict_one(default_model(request), request)


class HotRoute(Route):
    """A plain Starlette route that names itself in the scope, as FastAPI's do (the request
    middleware reads the route template from ``scope["route"]``).

    FastAPI's handling around an endpoint (dependency solving, parameter and response
    machinery) cost ~90 µs a request, a fifth of the single prediction's in-process time; so
    the ``…/predict`` routes are these, and documented by hand (:data:`OPENAPI_PATHS`).
    """

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        match, child_scope = super().matches(scope)
        if match is not Match.NONE:
            child_scope["route"] = self
        return match, child_scope


def predict_operation(operation_id: str, tags: list[str], parameters: list[Any]) -> dict[str, Any]:
    """The OpenAPI operation of a hand-documented ``…/predict`` route."""
    return {
        "tags": tags,
        "summary": "Score one trajectory",
        "description": predict_one.__doc__,
        "operationId": operation_id,
        "parameters": parameters,
        **request_body(kind("PredictRequest")),
        "responses": {
            "200": {"description": "Scores per step.", "content": {JSON: {"schema": kind("PredictResponse")}}},
            **problems(400, 408, 413, 415, 422, 503),
        },
    }


HOT_ROUTES = [HotRoute("/v1/predict", predict, methods=["POST"], name="predict")]
OPENAPI_PATHS: dict[str, Any] = {"/v1/predict": {"post": predict_operation("predict", list(router.tags), [])}}  # type: ignore[arg-type]

BATCH_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "Scores per trajectory and step, and the batch's failure estimate.",
        "content": {
            JSON: {"schema": {"anyOf": [kind("BatchResponse"), kind("SummaryOnlyResponse")]}},
            NPZ: BINARY,
        },
    },
    **problems(400, 408, 413, 415, 422, 503, 504),
}


@router.post(
    "/predict/batch",
    summary="Score a batch of trajectories (JSON or NPY in, JSON or NPZ out)",
    description=BATCH_DOC,
    operation_id="predict_batch",
    response_class=Response,
    responses=BATCH_RESPONSES,
    openapi_extra=request_body(kind("BatchRequest"), **{NPY: BINARY}),
)
async def default_predict_batch(
    request: Request, serving: DefaultDep, summary_only: SummaryOnly = False, tolerance_mm: QueryTolerance = None
) -> Response:
    return await predict_batch(serving, request, summary_only, tolerance_mm)


@router.get(
    "/model",
    summary="The default model's manifest",
    operation_id="model",
    response_class=Response,
    responses={200: {"model": ModelManifest, "description": "The bundle's manifest."}, **problems(503)},
)
async def default_manifest(serving: DefaultDep) -> Response:
    """Name, version, creation time, the study, the training config, schema, nominal
    trajectory, default tolerance and training summary."""
    return Response(serving.loaded.manifest_json, media_type=JSON)


@router.get(
    "/schema",
    summary="The default model's input and output schema",
    operation_id="schema",
    response_model=ApiSchema,
    responses=problems(503),
)
async def default_schema(serving: DefaultDep) -> dict[str, Any]:
    """The study's DH columns in order with units and accepted bounds, and the outputs."""
    return model_schema(serving.loaded.ref, serving.loaded.model.study)


@router.get("/models", summary="The served models", operation_id="models", response_model=ModelList)
async def models(request: Request, runtime: RuntimeDep) -> dict[str, Any]:
    """Every bundle name the service was asked to serve: its version, state (READY or
    UNAVAILABLE, with the reason), study and shape, and which one is the default. With
    several worker processes, ``workers`` lists the versions each one serves."""
    catalog = runtime.catalog
    entries = []
    for entry in catalog.index:
        loaded = catalog.models.get(entry.name)
        study = loaded.model.study if loaded else None
        entries.append(
            {
                **entry.as_dict(),
                "default": entry.name == catalog.default,
                "study": study.name if study else None,
                "shape": [study.n_steps, study.n_columns] if study else None,
            }
        )
    workers: Workers = request.app.state.workers
    shared = [asdict(s) for s in workers.states()] if workers.shared else None
    return {"default": catalog.default, "models": entries, "workers": shared}
