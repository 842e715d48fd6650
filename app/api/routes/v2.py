"""The Open Inference Protocol (KServe V2) over REST: health, metadata and inference.

Errors under ``/v2`` have the protocol's ``{"error": "..."}`` body (see
:mod:`app.api.errors`). Every model route also exists under ``/versions/{version}``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse

from app.api import arrays
from app.api.body import JSON, parse_json, read_body, require_media
from app.api.deps import RuntimeDep, serving
from app.api.errors import ApiProblem
from app.api.limits import run_blocking
from app.api.oip import (
    INFER_EXAMPLE,
    InferRequest,
    InferResponse,
    ModelMetadata,
    ModelReady,
    ServerMetadata,
    infer_response,
    model_metadata,
    parse_infer,
)
from app.api.openapi import oip_errors, request_body
from app.api.runtime import Loaded, Runtime
from app.api.schemas import Liveness, Readiness

router = APIRouter(prefix="/v2", tags=["Open Inference Protocol (v2)"])

SERVER_NAME = "ur5-atgp"
_OCTET = "application/octet-stream"
_VERSION_PARAM = {
    "parameters": [{"name": "version", "in": "path", "required": True, "schema": {"type": "string"}}]
}


@router.get("/health/live", summary="Liveness", response_model=Liveness)
async def live() -> dict[str, bool]:
    """200 whenever the process serves HTTP, model or no model."""
    return {"live": True}


@router.get(
    "/health/ready",
    summary="Readiness",
    response_model=Readiness,
    responses={503: {"model": Readiness, "description": "No model loaded, or shutting down; `reason` says why."}},
)
async def ready(request: Request, runtime: RuntimeDep) -> JSONResponse:
    """200 with the model once one is loaded, else 503 with the reason; 503 too from a stop
    signal on (the server drains). ``last_reload`` is the latest load attempt: a failed
    reload leaves the previous model serving."""
    loaded = runtime.current
    draining = request.app.state.guard.draining
    reason = "shutting down" if draining else None if loaded else runtime.not_ready_message
    body: dict[str, Any] = {
        "ready": reason is None,
        "model": loaded.ref if loaded else None,
        "reason": reason,
        "last_reload": runtime.last_reload.as_dict() if runtime.last_reload else None,
    }
    return JSONResponse(body, 200 if reason is None else 503)


@router.get("", summary="Server metadata", response_model=ServerMetadata)
async def server_metadata(request: Request) -> dict[str, Any]:
    return {"name": SERVER_NAME, "version": request.app.version, "extensions": []}


async def served_model(request: Request, name: str) -> Loaded:
    """The loaded model if ``name`` (and ``version``, on versioned routes) names it; 404 otherwise."""
    _, loaded = serving(request)
    version = request.path_params.get("version")
    if name != loaded.ref["name"] or version not in (None, loaded.ref["version"]):
        wanted = name if version is None else f"{name} version {version}"
        served = f"{loaded.ref['name']} version {loaded.ref['version']}"
        raise ApiProblem(404, "unknown-model", f"unknown model {wanted!r}; this server serves {served}")
    return loaded


ModelDep = Annotated[Loaded, Depends(served_model)]


async def metadata(loaded: ModelDep) -> dict[str, Any]:
    """Name, versions, and the input and output tensors."""
    return model_metadata(loaded)


async def model_ready(loaded: ModelDep) -> dict[str, Any]:
    """200 when the named model is loaded, 404 for another name, 503 while none is."""
    return {"name": loaded.ref["name"], "ready": True}


async def infer(request: Request, runtime: RuntimeDep, loaded: ModelDep) -> Response:
    """Score the ``dh`` tensor ([N, 10, 15], FP32 or FP64, flat or nested data)."""
    if "inference-header-content-length" in request.headers:
        raise ApiProblem(400, "unsupported-extension", "the binary tensor data extension is not supported")
    # KServe and Triton clients do not always label their JSON.
    require_media(request, (JSON, _OCTET), missing=JSON)
    body = await read_body(request, runtime.settings.max_body_bytes)
    request_id = request.scope.get("atgp.request_id")
    return await run_blocking(request, _infer, runtime, loaded, body, request_id)


def _infer(runtime: Runtime, loaded: Loaded, body: bytes, request_id: str | None) -> Response:
    request = parse_json(InferRequest, body)
    inference = parse_infer(request, runtime.settings.max_batch_json)
    scores = runtime.score(loaded, inference.dh, inference.tolerance_mm)
    response = infer_response(inference, request.id or request_id, loaded, scores)
    return Response(arrays.json_bytes(response), media_type=JSON)


def _model_route(path: str, endpoint: Callable[..., Any], method: str, **kwargs: Any) -> None:
    """Register ``endpoint`` at /models/{name}<path> and /models/{name}/versions/{version}<path>."""
    extra = kwargs.pop("openapi_extra", {})
    for prefix, more in (("/models/{name}", {}), ("/models/{name}/versions/{version}", _VERSION_PARAM)):
        router.add_api_route(
            prefix + path, endpoint, methods=[method], openapi_extra={**extra, **more}, **kwargs
        )


_model_route(
    "",
    metadata,
    "GET",
    summary="Model metadata",
    response_model=ModelMetadata,
    responses=oip_errors(404, 503),
)
_model_route(
    "/ready",
    model_ready,
    "GET",
    summary="Model readiness",
    response_model=ModelReady,
    responses=oip_errors(404, 503),
)
_model_route(
    "/infer",
    infer,
    "POST",
    summary="Inference",
    response_class=Response,
    responses={
        200: {"model": InferResponse, "description": "The requested outputs."},
        **oip_errors(400, 404, 408, 413, 415, 503, 504),
    },
    openapi_extra=request_body(InferRequest, INFER_EXAMPLE),
)
