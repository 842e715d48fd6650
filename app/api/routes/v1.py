"""``/v1``: score trajectories, analyse them, and describe the models and their schemas.

Every model operation is registered by one factory, :func:`model_routes`, twice: for the
default model at ``/v1/…`` (:data:`DEFAULT`) and for every served model by name at
``/v1/models/{name}/…`` (:data:`NAMED`: 404 for a name not served, 503 for one whose bundle
failed to load). The factory is also where each operation gets its scope
(:mod:`app.api.auth`): ``infer`` to score, ``analyze`` for a reliability analysis, ``read``
for the manifest and the schema. An operation added there exists, and is documented (the
``{name}`` paths once per served model, :mod:`app.api.openapi`), for both.

``POST …/predict`` is the hot path: a bare Starlette route that reads and validates the
body itself, scores inline (one trajectory costs well under a millisecond; a thread hop
would cost more than it saves), and serialises the response once. Batches are decoded,
scored and encoded in the thread pool so that the event loop keeps serving.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import asdict, dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request, Response
from starlette.routing import Match, Route
from starlette.types import Scope

from app.api import admission, auth
from app.api.body import JSON, NPY, NPZ, read_body, require_media, wants_npz
from app.api.cost import Output
from app.api.decode import check_batch_size, check_dh, dh_from_json, dh_from_npy
from app.api.deps import Requires, RuntimeDep, Serving, authorize, default_model, named_model
from app.api.encode import batch_body, json_bytes, npz_body, result_body, summary_body
from app.api.limits import checkpoint, run_blocking
from app.api.openapi import kind, problems, request_body
from app.api.routes import reliability
from app.api.schemas import ApiSchema, ModelList, ModelManifest, model_schema
from app.api.workers import Workers
from app.domain.study import TOLERANCE_MAX_MM
from app.scoring import OUTPUTS, numbers_per_step

__all__ = ["DEFAULT", "NAMED", "HotRoute", "Target", "model_routes", "routes"]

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


# -- the handlers ----------------------------------------------------------------------------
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
    output: Output = "summary" if summary_only else "npz" if npz else "json"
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
    checkpoint()  # between the stages: a client that has gone stops its work here
    scores = runtime.score(loaded, dh, tolerance_mm)
    checkpoint()
    if summary_only:
        return Response(json_bytes(summary_body(loaded, scores)), media_type=JSON)
    if npz:
        return Response(npz_body(loaded, scores), media_type=NPZ)
    return Response(json_bytes(batch_body(loaded, scores)), media_type=JSON)


async def manifest(serving: Serving) -> Response:
    """The bundle's public manifest: name, version, creation time, the study, the training
    config, schema, nominal trajectory, default tolerance and training summary (no command
    lines, local paths or library versions: the full manifest needs the admin scope)."""
    return Response(serving.loaded.manifest_json, media_type=JSON)


async def schema(serving: Serving) -> dict[str, Any]:
    """The study's DH columns in order with units and accepted bounds, and the outputs."""
    return model_schema(serving.loaded.ref, serving.loaded.model.study)


# -- the factory -----------------------------------------------------------------------------
class HotRoute(Route):
    """A plain Starlette route that names itself in the scope, as FastAPI's do (the request
    middleware reads the route template from ``scope["route"]``), and checks its scope
    (``required_scope``) before its endpoint runs.

    FastAPI's handling around an endpoint (dependency solving, parameter and response
    machinery) cost ~90 µs a request, a fifth of the single prediction's in-process time; so
    the ``…/predict`` routes are these, and documented by hand (:func:`predict_operation`).
    """

    def __init__(
        self, path: str, endpoint: Callable[[Request], Awaitable[Response]], *, name: str, scope: auth.Scope
    ) -> None:
        async def checked(request: Request) -> Response:
            authorize(request, scope)
            return await endpoint(request)

        super().__init__(path, checked, methods=["POST"], name=name)
        self.required_scope = scope

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        match, child_scope = super().matches(scope)
        if match is not Match.NONE:
            child_scope["route"] = self
        return match, child_scope


def predict_operation(operation_id: str, tags: list[str], statuses: tuple[int, ...]) -> dict[str, Any]:
    """The OpenAPI operation of a hand-documented ``…/predict`` route."""
    return {
        "tags": tags,
        "summary": "Score one trajectory",
        "description": predict_one.__doc__,
        "operationId": operation_id,
        **request_body(kind("PredictRequest")),
        "responses": {
            "200": {"description": "Scores per step.", "content": {JSON: {"schema": kind("PredictResponse")}}},
            **problems(*sorted({400, 408, 413, 415, 422, 503, *statuses})),
        },
    }


def _named(request: Request) -> Serving:
    return named_model(request, request.path_params["name"])


@dataclass(frozen=True)
class Target:
    """Where one set of model routes lives, and how a request finds its model there."""

    prefix: str  # "/v1" or "/v1/models/{name}"
    manifest_path: str  # the manifest's path below the prefix
    tag: str
    whose: str  # in the summaries: "The default model's", "The model's"
    serving: Callable[[Request], Serving]
    operation_ids: dict[str, str]  # predict, predict_batch, manifest, schema, reliability → operationId
    statuses: tuple[int, ...] = ()  # problems every operation may answer besides its own


DEFAULT = Target(
    "/v1",
    "/model",
    "v1 (the default model)",
    "The default model's",
    default_model,
    {"predict": "predict", "predict_batch": "predict_batch", "manifest": "model", "schema": "schema",
     "reliability": "reliability"},
)  # fmt: skip
NAMED = Target(
    "/v1/models/{name}",
    "",
    "v1, by model",
    "The model's",
    _named,
    {"predict": "model_predict", "predict_batch": "model_predict_batch", "manifest": "model_manifest",
     "schema": "model_schema", "reliability": "model_reliability"},
    (404,),
)  # fmt: skip


def model_routes(target: Target) -> tuple[HotRoute, APIRouter, dict[str, Any]]:
    """The operations on one model at ``target``: its hot predict route, a router with the
    others (each with its scope), and the hot route's hand-written OpenAPI path."""
    router = APIRouter(prefix=target.prefix, tags=[target.tag], responses=problems(*target.statuses))
    ids = target.operation_ids

    def add(path: str, endpoint: Callable[..., Any], method: str, scope: auth.Scope, **kwargs: Any) -> None:
        router.add_api_route(
            path, endpoint, methods=[method], dependencies=[Depends(Requires(scope))], **kwargs
        )

    async def predict(request: Request) -> Response:
        return await predict_one(target.serving(request), request)

    async def batch(
        request: Request, summary_only: SummaryOnly = False, tolerance_mm: QueryTolerance = None
    ) -> Response:
        return await predict_batch(target.serving(request), request, summary_only, tolerance_mm)

    async def get_manifest(request: Request) -> Response:
        return await manifest(target.serving(request))

    async def get_schema(request: Request) -> dict[str, Any]:
        return await schema(target.serving(request))

    async def analyse(request: Request) -> Response:
        return await reliability.serve(target.serving(request), request)

    add(
        "/predict/batch",
        batch,
        "POST",
        "infer",
        summary="Score a batch of trajectories (JSON or NPY in, JSON or NPZ out)",
        description=BATCH_DOC,
        operation_id=ids["predict_batch"],
        response_class=Response,
        responses=BATCH_RESPONSES,
        openapi_extra=request_body(kind("BatchRequest"), **{NPY: BINARY}),
    )
    add(
        target.manifest_path,
        get_manifest,
        "GET",
        "read",
        summary=f"{target.whose} manifest",
        description=manifest.__doc__,
        operation_id=ids["manifest"],
        response_class=Response,
        responses={200: {"model": ModelManifest, "description": "The bundle's public manifest."}, **problems(503)},
    )
    add(
        "/schema",
        get_schema,
        "GET",
        "read",
        summary=f"{target.whose} input and output schema",
        description=schema.__doc__,
        operation_id=ids["schema"],
        response_model=ApiSchema,
        responses=problems(503),
    )
    add(
        "/reliability",
        analyse,
        "POST",
        "analyze",
        summary=f"Reliability analysis of {target.whose.lower()} study",
        description=reliability.DOC,
        operation_id=ids["reliability"],
        response_class=Response,
        responses=reliability.RESPONSES,
        openapi_extra=reliability.OPENAPI,
    )
    path = target.prefix + "/predict"
    hot = HotRoute(path, predict, name=ids["predict"], scope="infer")
    operation = predict_operation(ids["predict"], [target.tag], target.statuses)
    return hot, router, {path: {"post": operation}}


listing = APIRouter(prefix="/v1", tags=[DEFAULT.tag])


@listing.get(
    "/models",
    summary="The served models",
    operation_id="models",
    response_model=ModelList,
    dependencies=[Depends(Requires("read"))],
)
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


def routes() -> tuple[list[HotRoute], list[APIRouter], dict[str, Any]]:
    """Everything under ``/v1``: the hot routes (to go first in the app's router), the
    routers, and the hot routes' OpenAPI paths."""
    hot, routers, paths = [], [listing], {}
    for target in (DEFAULT, NAMED):
        route, router, path = model_routes(target)
        hot.append(route)
        routers.append(router)
        paths.update(path)
    return hot, routers, paths
