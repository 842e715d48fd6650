"""Operations: Prometheus metrics (the ``metrics`` scope), and the admin routes (``admin``):
reload the models and the API keys, and read a model's full manifest."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.api.auth import KeyRing
from app.api.body import JSON
from app.api.deps import ModelDep, Requires, RuntimeDep
from app.api.errors import ApiProblem
from app.api.openapi import problems
from app.api.schemas import ModelManifest, ReloadResult

__all__ = ["admin_router", "router"]

router = APIRouter()
admin_router = APIRouter(prefix="/admin", tags=["admin"], dependencies=[Depends(Requires("admin"))])


@router.get("/metrics", include_in_schema=False, dependencies=[Depends(Requires("metrics"))])
async def metrics(runtime: RuntimeDep) -> Response:
    return Response(runtime.metrics.render(), media_type=CONTENT_TYPE_LATEST)


@admin_router.post(
    "/reload",
    summary="Reload the models and the API keys without downtime",
    response_model=ReloadResult,
    responses=problems(503),
)
async def reload(request: Request, runtime: RuntimeDep) -> dict[str, Any]:
    """Read the API keys file again (a file that cannot be used is logged and the keys in
    force stay: the answer is then 503), and load every served model again (each name's
    latest version, the default's pinned one if ``ATGP_MODEL_VERSION`` is set) and swap them
    in. A model whose load fails keeps serving its previous version (or is not served, if it
    had none) and the answer is 503; the others are swapped in all the same. This reaches the
    one worker process that takes the request: the others take a new keys file within a
    second by themselves, and new models on SIGHUP (docs/deploy.md)."""
    keys: KeyRing = request.app.state.keys
    keys_ok = keys.reload("http")
    previous = runtime.current
    outcome = await runtime.reload("http")
    catalog = runtime.catalog
    current = catalog.current
    if not outcome.ok or not keys_ok:
        serving = ", ".join(f"{e.name} {e.version}" for e in catalog.index if e.state == "READY") or "nothing"
        why = outcome.error if not outcome.ok else f"the API keys file {keys.path} cannot be used (logged)"
        raise ApiProblem(503, "reload-failed", f"reload failed: {why}; serving {serving}", title="Reload failed")
    return {
        "ok": True,
        "model": current.ref if current else None,
        "previous": previous.ref if previous else None,
        "models": [e.as_dict() for e in catalog.index],
    }


@admin_router.get(
    "/models/{name}/manifest",
    summary="A model's full manifest",
    operation_id="admin_manifest",
    response_class=Response,
    responses={
        200: {"model": ModelManifest, "description": "The bundle's manifest as the trainer wrote it."},
        **problems(404, 503),
    },
)
async def full_manifest(serving: ModelDep) -> Response:
    """The manifest as the trainer wrote it, with what the public one (``GET /v1/models/{name}``)
    leaves out: label command lines, local paths of training data, library versions, artifacts."""
    return Response(serving.loaded.manifest_json, media_type=JSON)
