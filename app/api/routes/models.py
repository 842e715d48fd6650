"""``/v1/models/{name}/…``: every served model by name, each validating against its own study.

The operations are those of the default model (:mod:`app.api.routes.v1`, whose handlers
they share), with the model named in the path: 404 for a name not served, 503 for one whose
bundle failed to load. An operation added here is documented for every served model (its
``{name}`` replaced by each name, :mod:`app.api.openapi`): take the model as a
:data:`~app.api.deps.ModelDep` and refer to study-dependent schemas with
:func:`~app.api.openapi.kind`.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from app.api.body import JSON, NPY
from app.api.deps import ModelDep, named_model
from app.api.openapi import kind, problems, request_body
from app.api.routes.v1 import (
    BATCH_DOC,
    BATCH_RESPONSES,
    BINARY,
    HotRoute,
    QueryTolerance,
    SummaryOnly,
    predict_batch,
    predict_one,
    predict_operation,
)
from app.api.schemas import ApiSchema, ModelManifest, model_schema

__all__ = ["HOT_ROUTES", "OPENAPI_PATHS", "router"]

PREFIX = "/v1/models/{name}"
router = APIRouter(prefix=PREFIX, tags=["v1, by model"], responses=problems(404))

_NAME = {"name": "name", "in": "path", "required": True, "schema": {"type": "string"}}


async def predict(request: Request) -> Response:
    return await predict_one(named_model(request, request.path_params["name"]), request)


HOT_ROUTES = [HotRoute(PREFIX + "/predict", predict, methods=["POST"], name="model_predict")]
OPENAPI_PATHS: dict[str, Any] = {
    PREFIX + "/predict": {
        "post": {
            **predict_operation("model_predict", list(router.tags), [_NAME]),  # type: ignore[arg-type]
            "responses": {**predict_operation("", [], [])["responses"], **problems(404)},
        }
    }
}


@router.get(
    "",
    summary="The model's manifest",
    operation_id="model_manifest",
    response_class=Response,
    responses={200: {"model": ModelManifest, "description": "The bundle's manifest."}, **problems(503)},
)
async def manifest(serving: ModelDep) -> Response:
    """Name, version, creation time, the study, the training config, schema, nominal
    trajectory, default tolerance and training summary."""
    return Response(serving.loaded.manifest_json, media_type=JSON)


@router.get(
    "/schema",
    summary="The model's input and output schema",
    operation_id="model_schema",
    response_model=ApiSchema,
    responses=problems(503),
)
async def schema(serving: ModelDep) -> dict[str, Any]:
    """The study's DH columns in order with units and accepted bounds, and the outputs."""
    return model_schema(serving.loaded.ref, serving.loaded.model.study)


@router.post(
    "/predict/batch",
    summary="Score a batch of trajectories (JSON or NPY in, JSON or NPZ out)",
    description=BATCH_DOC,
    operation_id="model_predict_batch",
    response_class=Response,
    responses=BATCH_RESPONSES,
    openapi_extra=request_body(kind("BatchRequest"), **{NPY: BINARY}),
)
async def batch(
    request: Request, serving: ModelDep, summary_only: SummaryOnly = False, tolerance_mm: QueryTolerance = None
) -> Response:
    return await predict_batch(serving, request, summary_only, tolerance_mm)
