"""The Open Inference Protocol (KServe V2) over REST: health, metadata, inference (with the
binary tensor data extension, :mod:`app.api.binary`), and the model-repository extension's
index (its load and unload: :mod:`app.api.routes.repository`).

Errors under ``/v2`` have the protocol's ``{"error": "..."}`` body (see
:mod:`app.api.errors`). Every served model has its metadata, readiness and inference
routes, each also under ``/versions/{version}`` for the version served.

Scopes (:mod:`app.api.auth`), as Triton's restricted API groups: health and readiness (the
server's and each model's) are open, so that probes need no key; inference needs ``infer``;
the server's and the models' metadata and the repository index need ``read``; the
repository's load and unload need ``admin``. OIP clients
send the key as every client does (tritonclient: ``headers={"Authorization": "Bearer …"}``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse

from app.api import admission, binary
from app.api.auth import Scope
from app.api.body import JSON, parse_json, read_body, require_media
from app.api.deps import ModelDep, Requires, RuntimeDep, Serving
from app.api.errors import ApiProblem
from app.api.limits import run_blocking
from app.api.oip import (
    InferRequest,
    InferResponse,
    ModelMetadata,
    ModelReady,
    ServerMetadata,
    infer_response,
    model_metadata,
    parse_infer,
)
from app.api.openapi import kind, oip_errors, request_body
from app.api.schemas import Liveness, Readiness, RepositoryIndexEntry, RepositoryIndexRequest
from app.scoring import numbers_per_step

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
    responses={
        503: {"model": Readiness, "description": "The default model does not serve, or shutting down; `reason` says why."}
    },
)
async def ready(request: Request, runtime: RuntimeDep) -> JSONResponse:
    """200 with the default model once it serves, else 503 with the reason; 503 too from a
    stop signal on (the server drains). ``last_reload`` is the latest load attempt: a failed
    reload leaves the previous models serving. Each model's own readiness:
    ``/v2/models/{name}/ready``, and ``POST /v2/repository/index``."""
    loaded = runtime.current
    draining = request.app.state.guard.draining
    reason = "shutting down" if draining else None if loaded else runtime.not_ready_message()
    body: dict[str, Any] = {
        "ready": reason is None,
        "model": loaded.ref if loaded else None,
        "reason": reason,
        "last_reload": runtime.last_reload.as_dict() if runtime.last_reload else None,
    }
    return JSONResponse(body, 200 if reason is None else 503)


def extensions() -> list[str]:
    """The protocol's extensions this server offers (REST and gRPC alike)."""
    return ["binary_tensor_data", "model_repository"]


@router.get("", summary="Server metadata", response_model=ServerMetadata, dependencies=[Depends(Requires("read"))])
async def server_metadata(request: Request) -> dict[str, Any]:
    return {"name": SERVER_NAME, "version": request.app.version, "extensions": extensions()}


@router.post(
    "/repository/index",
    summary="Model repository index",
    operation_id="repository_index",
    dependencies=[Depends(Requires("read"))],
    response_model=list[RepositoryIndexEntry],
    responses={
        200: {
            "description": "One entry per bundle name.",
            "content": {
                JSON: {
                    "example": [
                        {"name": "default", "version": "20260101T000000000000Z", "state": "READY", "reason": ""},
                        {"name": "ur10e-place", "version": None, "state": "UNAVAILABLE", "reason": "BundleInvalid: …"},
                    ]
                }
            },
        },
        **oip_errors(400, 408, 415),
    },
    openapi_extra={
        "requestBody": {
            "required": False,
            "content": {JSON: {"schema": {"$ref": "#/components/schemas/RepositoryIndexRequest"}, "example": {"ready": False}}},
        }
    },
)
async def repository_index(request: Request, runtime: RuntimeDep) -> list[dict[str, Any]]:
    """Every bundle name the service was asked to serve (or loaded since), with its version,
    state (READY or UNAVAILABLE) and the reason (a failed load, a failed reload while the
    previous version keeps serving, or "unloaded"). ``{"ready": true}`` lists only the
    ready ones. Load and unload: ``POST /v2/repository/models/{name}/load|unload``."""
    # tritonclient sends no Content-Type with its empty body; any other type is refused
    require_media(request, (JSON,), missing=JSON)
    body = await read_body(request, runtime.settings.max_body_bytes)
    only_ready = parse_json(RepositoryIndexRequest, body).ready if body else False  # empty: no request; blanks are no JSON
    return [e.as_dict() for e in runtime.catalog.index if not only_ready or e.state == "READY"]


async def metadata(serving: ModelDep) -> dict[str, Any]:
    """Name, versions, and the input and output tensors of the model's study."""
    return model_metadata(serving.loaded)


async def model_ready(serving: ModelDep) -> dict[str, Any]:
    """200 when the named model serves, 404 for a name (or version) not served, 503 for a
    name whose bundle failed to load."""
    return {"name": serving.loaded.ref["name"], "ready": True}


async def infer(request: Request, serving: ModelDep) -> Response:
    """Score the ``dh`` tensor ([N, T, C] of the model's study, FP32 or FP64, flat or nested
    data). The document shows one trajectory (shape [1, T, C]): JSON Schema cannot tie the
    length of ``data`` to ``shape[0]``; N trajectories (shape [N, T, C], N ≤
    ``ATGP_MAX_BATCH_JSON``, data N·T·C flat or N nested) are accepted all the same.

    The binary tensor data extension too, as Triton's clients send it by default: with an
    ``Inference-Header-Content-Length`` header, the body is that many bytes of this JSON
    (the input with ``parameters.binary_data_size`` instead of ``data``) followed by the
    tensor's bytes, little-endian row-major (N ≤ ``ATGP_MAX_BATCH_NPY``). Outputs asked for
    with ``parameters.binary_data`` (or all, with the request's ``binary_data_output``) come
    back the same way: ``application/octet-stream``, the header saying where the JSON ends."""
    # KServe and Triton clients do not always label their JSON.
    require_media(request, (JSON, _OCTET), missing=JSON)
    encoding = request.headers.get("content-encoding", "identity").strip().lower()
    if encoding != "identity":  # tritonclient compresses when asked to: say so, not "malformed JSON"
        raise ApiProblem(
            415,
            "unsupported-encoding",
            f"Content-Encoding {encoding!r} is not accepted; send the body uncompressed",
            errors=[{"loc": ["header", "content-encoding"], "msg": "expected identity"}],
        )
    header_bytes = binary.header_length(request.headers.get(binary.HEADER))
    settings = serving.runtime.settings
    study = serving.loaded.model.study
    shape = (study.n_steps, study.n_columns)
    per_step_numbers = numbers_per_step(study)
    admission.declare_output(request, "json", shape, per_step_numbers)
    if header_bytes is not None:
        coster = functools.partial(
            binary.body_cost,
            header_bytes=header_bytes,
            max_body_bytes=settings.max_body_bytes,
            max_json_trajectories=settings.max_batch_json,
            shape=shape,
            per_step_numbers=per_step_numbers,
        )
        admission.declare_body(request, header_bytes, coster)
    body = await read_body(request, settings.max_body_bytes)
    request_id = request.scope.get("atgp.request_id")
    return await run_blocking(request, _infer, serving, body, header_bytes, request_id)


def _infer(serving: Serving, body: bytes, header_bytes: int | None, request_id: str | None) -> Response:
    runtime, loaded = serving.runtime, serving.loaded
    header, tail = binary.split(body, header_bytes)
    request = parse_json(InferRequest, header)
    inference = parse_infer(request, loaded, serving.catalog, runtime.settings, tail)
    scores = runtime.score(loaded, inference.dh, inference.tolerance_mm)
    response, arrays = infer_response(inference, request.id or request_id, loaded, scores)
    content, json_length = binary.encode(response, arrays)
    if json_length is None:
        return Response(content, media_type=JSON)
    return Response(content, media_type=_OCTET, headers={binary.HEADER: str(json_length)})


def _model_route(
    path: str, endpoint: Callable[..., Any], method: str, scope: Scope | None, **kwargs: Any
) -> None:
    """Register ``endpoint`` at /models/{name}<path> and /models/{name}/versions/{version}<path>,
    needing ``scope`` (None: open)."""
    extra = kwargs.pop("openapi_extra", {})
    dependencies = [] if scope is None else [Depends(Requires(scope))]
    for prefix, more in (("/models/{name}", {}), ("/models/{name}/versions/{version}", _VERSION_PARAM)):
        router.add_api_route(
            prefix + path,
            endpoint,
            methods=[method],
            openapi_extra={**extra, **more},
            dependencies=dependencies,
            **kwargs,
        )


_model_route(
    "",
    metadata,
    "GET",
    "read",
    summary="Model metadata",
    response_model=ModelMetadata,
    responses=oip_errors(404, 503),
)
_model_route(
    "/ready",
    model_ready,
    "GET",
    None,
    summary="Model readiness",
    response_model=ModelReady,
    responses=oip_errors(404, 503),
)
_model_route(
    "/infer",
    infer,
    "POST",
    "infer",
    summary="Inference",
    response_class=Response,
    responses={
        200: {"model": InferResponse, "description": "The requested outputs."},
        **oip_errors(400, 404, 408, 413, 415, 503, 504),
    },
    openapi_extra=request_body(kind("InferRequest")),
)
