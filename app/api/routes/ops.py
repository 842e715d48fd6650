"""Operations: Prometheus metrics, and the admin reload (only when ``ATGP_ADMIN_TOKEN`` is set)."""

from __future__ import annotations

import hmac
from typing import Annotated, Any, cast

from fastapi import APIRouter, Depends, Header, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.api.deps import RuntimeDep
from app.api.errors import ApiProblem
from app.api.openapi import problems
from app.api.runtime import Catalog
from app.api.schemas import ReloadResult
from app.api.settings import Settings
from app.api.workers import Change, Report, Workers

__all__ = ["admin_router", "check_admin", "reload_failed", "require_admin", "router", "workers_of"]

router = APIRouter()
admin_router = APIRouter(prefix="/admin", tags=["admin"])


@router.get("/metrics", include_in_schema=False)
async def metrics(request: Request, runtime: RuntimeDep) -> Response:
    workers = workers_of(request)
    if workers.shared:  # every worker's versions, as their state files say
        runtime.metrics.workers_seen(workers.states())
    return Response(runtime.metrics.render(), media_type=CONTENT_TYPE_LATEST)


def check_admin(settings: Settings, authorization: str | None) -> None:
    """The admin scope: ``Authorization: Bearer <ATGP_ADMIN_TOKEN>`` (401 without, 403 wrong or
    when no token is set). A plain function, so that gRPC metadata is judged the same way."""
    token = settings.admin_token
    if token is None:
        raise ApiProblem(403, "forbidden", "this needs the admin scope, and no admin token is set (ATGP_ADMIN_TOKEN)")
    scheme, _, given = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not given.strip():
        raise ApiProblem(
            401,
            "unauthorized",
            "send 'Authorization: Bearer <admin token>'",
            headers={"WWW-Authenticate": 'Bearer realm="atgp-admin"'},
        )
    if not hmac.compare_digest(given.strip().encode(), token.get_secret_value().encode()):
        raise ApiProblem(403, "forbidden", "the admin token is wrong")


async def require_admin(
    runtime: RuntimeDep, authorization: Annotated[str | None, Header(include_in_schema=False)] = None
) -> None:
    check_admin(runtime.settings, authorization)


@admin_router.post(
    "/reload",
    summary="Reload the models without downtime",
    response_model=ReloadResult,
    dependencies=[Depends(require_admin)],
    responses=problems(401, 403, 503),
)
async def reload(request: Request, runtime: RuntimeDep) -> dict[str, Any]:
    """Load every served model again (each name's latest version, the default's pinned one
    if ``ATGP_MODEL_VERSION`` is set) and swap them in, in every worker process. A model
    whose load fails keeps serving its previous version (or is not served, if it had none)
    and the answer is 503; the others are swapped in all the same. ``workers`` says how
    many worker processes switched, and which did not."""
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
