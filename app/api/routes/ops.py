"""Operations: Prometheus metrics (the ``metrics`` scope), and the admin routes (``admin``):
reload the models and the API keys, and read a model's full manifest."""

from __future__ import annotations

from typing import Any, cast

from fastapi import APIRouter, Depends, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.api.body import JSON
from app.api.deps import ModelDep, Requires, RuntimeDep
from app.api.errors import ApiProblem
from app.api.openapi import problems
from app.api.runtime import Catalog
from app.api.schemas import FULL_MANIFEST_EXAMPLE, ReloadResult
from app.api.workers import Change, Report, Workers
from app.bundles.manifest import Manifest

__all__ = ["admin_router", "reload_failed", "router", "workers_of"]

router = APIRouter()
admin_router = APIRouter(prefix="/admin", tags=["admin"], dependencies=[Depends(Requires("admin"))])


@router.get("/metrics", include_in_schema=False, dependencies=[Depends(Requires("metrics"))])
async def metrics(request: Request, runtime: RuntimeDep) -> Response:
    workers = workers_of(request)
    if workers.shared:  # every worker's versions, as their state files say
        runtime.metrics.workers_seen(workers.states())
    return Response(runtime.metrics.render(), media_type=CONTENT_TYPE_LATEST)


@admin_router.post(
    "/reload",
    summary="Reload the models and the API keys without downtime",
    response_model=ReloadResult,
    responses=problems(503),
)
async def reload(request: Request, runtime: RuntimeDep) -> dict[str, Any]:
    """Read the API keys file again and load every served model again (each name's latest
    version, the default's pinned one if ``ATGP_MODEL_VERSION`` is set) and swap them in, in
    every worker process. A keys file that cannot be used is logged and the keys in force
    stay; a model whose load fails keeps serving its previous version (or is not served, if it
    had none); either way the answer is 503, and the rest is swapped in all the same.
    ``workers`` says how many worker processes switched, and which did not."""
    previous = runtime.current
    report = await workers_of(request).trigger(Change("http"))
    catalog = runtime.catalog
    current = catalog.current
    if not report.ok:
        raise reload_failed(report, catalog)
    return {
        "ok": True,
        "model": current.ref if current else None,
        "previous": previous.ref if previous else None,
        "models": [e.as_dict() for e in catalog.index],
        "workers": report.as_dict(),
    }


def workers_of(request: Request) -> Workers:
    return cast(Workers, request.app.state.workers)


def reload_failed(report: Report, catalog: Catalog) -> ApiProblem:
    """503 naming what failed (here, or in another worker) and what serves."""
    serving = ", ".join(f"{e.name} {e.version}" for e in catalog.index if e.state == "READY") or "nothing"
    own = report.outcome.error if report.outcome is not None and not report.outcome.ok else None
    detail = f"reload failed: {own}; " if own else "reload failed: "
    return ApiProblem(
        503, "reload-failed", f"{detail}{report.summary()}; serving {serving}", title="Reload failed"
    )


@admin_router.get(
    "/models/{name}/manifest",
    summary="A model's full manifest",
    operation_id="admin_manifest",
    response_class=Response,
    responses={
        200: {
            "model": Manifest,
            "description": "The bundle's manifest as the trainer wrote it.",
            "content": {JSON: {"example": FULL_MANIFEST_EXAMPLE}},
        },
        **problems(404, 503),
    },
)
async def full_manifest(serving: ModelDep) -> Response:
    """The manifest as the trainer wrote it, with what the public one (``GET /v1/models/{name}``)
    leaves out: its ``provenance`` (label command lines, local paths of training data)."""
    return Response(serving.loaded.admin_manifest_json, media_type=JSON)
