"""``/v1``: score trajectories, and describe the model and its schema.

``POST /v1/predict`` is the hot path: a bare Starlette route that reads and validates the
body itself, scores inline (one trajectory costs well under a millisecond; a thread hop
would cost more than it saves), and serialises the response once. Batches are decoded,
scored and encoded in the thread pool so that the event loop keeps serving.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from starlette.routing import Match, Route
from starlette.types import Scope

from app.api import admission, arrays
from app.api.body import JSON, NPY, NPZ, read_body, require_media, wants_npz
from app.api.deps import LoadedDep, RuntimeDep, serving
from app.api.errors import invalid_input
from app.api.limits import run_blocking
from app.api.openapi import problems, ref, request_body
from app.api.runtime import Loaded, Runtime
from app.api.schemas import (
    BATCH_EXAMPLE,
    PREDICT_EXAMPLE,
    SCHEMA,
    TOLERANCE_MAX_MM,
    ApiSchema,
    BatchRequest,
    ModelManifest,
    PredictRequest,
    PredictResponse,
)

router = APIRouter(prefix="/v1", tags=["v1"])

_SCHEMA_JSON = arrays.json_bytes(SCHEMA)
_BINARY = {"schema": {"type": "string", "format": "binary"}}

_BATCH_DOC = """Score N trajectories.

**Request**: `application/json` (`{"dh": N×10×15, "tolerance_mm"?}`, N ≤ `ATGP_MAX_BATCH_JSON`), or
`application/x-npy`: the bytes of an `.npy` file holding one float32 or float64 (N, 10, 15) array
(either byte order, C or Fortran order, no pickles; N ≤ `ATGP_MAX_BATCH_NPY`), with the tolerance,
if any, in the `tolerance_mm` query parameter. Bodies over `ATGP_MAX_BODY_BYTES` get 413.

**Response**: JSON by default: the fields of `/v1/predict` with a leading N axis (`nominal_mm`
stays 10×3) plus `summary`. With `Accept: application/x-npz`: an NPZ file (`numpy.savez`, no
pickles) with the arrays `mean_mm` (N,10,3), `std_mm` (N,10,3), `nominal_mm` (10,3),
`deviation_mm` (N,10), `p_fail` (N,10), `pass` (N,10), `trajectory_pass` (N,), `out_of_domain` (N,),
and `header`, a uint8 array holding UTF-8 JSON `{"model", "tolerance_mm", "summary"}`: read it with
`json.loads(np.load(f)["header"].tobytes())`. With `summary_only=true`: JSON `{"model", "summary"}`
whatever the Accept header.
"""


async def predict(request: Request) -> Response:
    """Predicted positions, their uncertainty and pass/fail per step for one (10, 15) DH matrix."""
    runtime, loaded = serving(request)
    require_media(request, (JSON,))
    dh, tolerance_mm = arrays.dh_from_json(
        PredictRequest, await read_body(request, runtime.settings.max_body_bytes)
    )
    arrays.check_dh(dh, ("body", "dh"), layout="single")
    scores = runtime.score(loaded, dh, tolerance_mm)
    return Response(arrays.json_bytes(arrays.result_fields(loaded, scores, single=True)), media_type=JSON)


# A plain Starlette route, added to the app as it is: FastAPI's handling around an endpoint
# (dependency solving, parameter and response machinery) costs ~90 µs a request, a fifth of
# this route's in-process time. So it is documented here by hand instead of by FastAPI.
class _Route(Route):
    """A Starlette route that names itself in the scope, as FastAPI's do: the request
    middleware reads the route template from ``scope["route"]``."""

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        match, child_scope = super().matches(scope)
        if match is not Match.NONE:
            child_scope["route"] = self
        return match, child_scope


HOT_ROUTES = [_Route("/v1/predict", predict, methods=["POST"], name="predict")]
OPENAPI_PATHS: dict[str, Any] = {
    "/v1/predict": {
        "post": {
            "tags": ["v1"],
            "summary": "Score one trajectory",
            "description": predict.__doc__,
            "operationId": "predict_v1_predict_post",
            **request_body(PredictRequest, PREDICT_EXAMPLE),
            "responses": {
                "200": {
                    "description": "Scores per step.",
                    "content": {JSON: {"schema": ref(PredictResponse)}},
                },
                **problems(400, 408, 413, 415, 422, 503),
            },
        }
    }
}


@router.post(
    "/predict/batch",
    summary="Score a batch of trajectories (JSON or NPY in, JSON or NPZ out)",
    description=_BATCH_DOC,
    response_class=Response,
    responses={
        200: {
            "description": "Scores per trajectory and step, and the batch's failure estimate.",
            "content": {
                JSON: {
                    "schema": {
                        "anyOf": [
                            {"$ref": "#/components/schemas/BatchResponse"},
                            {"$ref": "#/components/schemas/SummaryOnlyResponse"},
                        ]
                    }
                },
                NPZ: _BINARY,
            },
        },
        **problems(400, 408, 413, 415, 422, 503, 504),
    },
    openapi_extra=request_body(BatchRequest, BATCH_EXAMPLE, **{NPY: _BINARY}),
)
async def predict_batch(
    request: Request,
    runtime: RuntimeDep,
    loaded: LoadedDep,
    summary_only: Annotated[bool, Query(description="Return only the model and the summary.")] = False,
    tolerance_mm: Annotated[
        float | None,
        Query(
            gt=0,
            le=TOLERANCE_MAX_MM,
            allow_inf_nan=False,
            description="Tolerance (mm), for NPY bodies especially.",
        ),
    ] = None,
) -> Response:
    kind = require_media(request, (JSON, NPY))
    npz = wants_npz(request.headers.get("accept")) and not summary_only
    admission.declare_output(request, "summary" if summary_only else "npz" if npz else "json")
    body = await read_body(request, runtime.settings.max_body_bytes)
    return await run_blocking(request, _score_batch, runtime, loaded, kind, body, tolerance_mm, summary_only, npz)


def _score_batch(
    runtime: Runtime,
    loaded: Loaded,
    kind: str,
    body: bytes,
    query_tolerance_mm: float | None,
    summary_only: bool,
    npz: bool,
) -> Response:
    settings = runtime.settings
    if kind == NPY:
        dh, tolerance_mm = arrays.dh_from_npy(body, settings.max_batch_npy), query_tolerance_mm
    else:
        dh, body_tolerance_mm = arrays.dh_from_json(BatchRequest, body)
        arrays.check_batch_size(len(dh), settings.max_batch_json, ["body", "dh"], "ATGP_MAX_BATCH_JSON")
        if query_tolerance_mm is not None and body_tolerance_mm is not None:
            msg = "give tolerance_mm in the body or in the query, not both"
            raise invalid_input([{"loc": ["query", "tolerance_mm"], "msg": msg, "type": "conflict"}])
        arrays.check_dh(dh, ("body", "dh"))
        tolerance_mm = body_tolerance_mm if body_tolerance_mm is not None else query_tolerance_mm
    scores = runtime.score(loaded, dh, tolerance_mm)
    if summary_only:
        return Response(
            arrays.json_bytes({"model": loaded.ref, "summary": scores.summary.as_dict()}), media_type=JSON
        )
    if npz:
        return Response(arrays.npz_body(loaded, scores), media_type=NPZ)
    fields = arrays.result_fields(loaded, scores, single=False)
    return Response(arrays.json_bytes({**fields, "summary": scores.summary.as_dict()}), media_type=JSON)


@router.get(
    "/model",
    summary="The served model's manifest",
    response_class=Response,
    responses={200: {"model": ModelManifest, "description": "The bundle's manifest."}, **problems(503)},
)
async def model(loaded: LoadedDep) -> Response:
    """Name, version, creation time, training config, schema, nominal trajectory, default
    tolerance, training summary and evaluation metrics (when the bundle has them)."""
    return Response(loaded.manifest_json, media_type=JSON)


@router.get(
    "/schema",
    summary="The input and output schema",
    response_class=Response,
    responses={200: {"model": ApiSchema, "description": "Columns, units, bounds and shapes."}},
)
async def schema() -> Response:
    """The DH columns in order with units and accepted bounds, and the output axes and shapes."""
    return Response(_SCHEMA_JSON, media_type=JSON)
