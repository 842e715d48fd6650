"""Operations: Prometheus metrics, and the admin reload (only when ``ATGP_ADMIN_TOKEN`` is set)."""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.api.deps import RuntimeDep
from app.api.errors import ApiProblem
from app.api.openapi import problems
from app.api.schemas import ReloadResult

__all__ = ["admin_router", "router"]

router = APIRouter()
admin_router = APIRouter(prefix="/admin", tags=["admin"])


@router.get("/metrics", include_in_schema=False)
async def metrics(runtime: RuntimeDep) -> Response:
    return Response(runtime.metrics.render(), media_type=CONTENT_TYPE_LATEST)


async def require_admin(
    runtime: RuntimeDep, authorization: Annotated[str | None, Header(include_in_schema=False)] = None
) -> None:
    token = runtime.settings.admin_token
    assert token is not None  # the router is only mounted with a token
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


@admin_router.post(
    "/reload",
    summary="Reload the models without downtime",
    response_model=ReloadResult,
    dependencies=[Depends(require_admin)],
    responses=problems(401, 403, 503),
)
async def reload(runtime: RuntimeDep) -> dict[str, Any]:
    """Load every served model again (each name's latest version, the default's pinned one
    if ``ATGP_MODEL_VERSION`` is set) and swap them in. A model whose load fails keeps
    serving its previous version (or is not served, if it had none) and the answer is 503;
    the others are swapped in all the same."""
    previous = runtime.current
    outcome = await runtime.reload("http")
    catalog = runtime.catalog
    current = catalog.current
    if not outcome.ok:
        serving = ", ".join(f"{e.name} {e.version}" for e in catalog.index if e.state == "READY") or "nothing"
        raise ApiProblem(
            503, "reload-failed", f"reload failed: {outcome.error}; serving {serving}", title="Reload failed"
        )
    return {
        "ok": True,
        "model": current.ref if current else None,
        "previous": previous.ref if previous else None,
        "models": [e.as_dict() for e in catalog.index],
    }
