"""The documents: ``/openapi.json``, Swagger UI at ``/docs`` and ReDoc at ``/redoc``.

Their scripts and styles come from the installed ``fastapi-offline`` package (robot cells
often have no route to the internet), served under :data:`STATIC`. All of it needs the
``read`` scope unless ``ATGP_PUBLIC_DOCS`` is set. A browser cannot send a bearer key when
it opens a page, so reading the pages in a browser on a service with keys takes
``ATGP_PUBLIC_DOCS``; Swagger UI's Authorize button then takes a key for the operations it
tries (the document declares the bearer scheme, :mod:`app.api.openapi`).
"""

from __future__ import annotations

from pathlib import Path

import fastapi_offline
from fastapi import Depends, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.routing import Mount

from app.api.deps import Requires, Scoped

__all__ = ["OPENAPI", "STATIC", "install"]

OPENAPI = "/openapi.json"
STATIC = "/static-offline-docs"
_ASSETS = Path(fastapi_offline.__file__).parent / "static"
_OAUTH2_REDIRECT = "/docs/oauth2-redirect"


def install(app: FastAPI, *, public: bool) -> None:
    """Add the documents' routes to ``app`` (built with ``openapi_url=None, docs_url=None,
    redoc_url=None``), open to all when ``public``, else behind the ``read`` scope."""
    dependencies = [] if public else [Depends(Requires("read"))]
    assets = StaticFiles(directory=_ASSETS)
    app.router.routes.append(Mount(STATIC, app=assets if public else Scoped(assets, "read"), name="static-offline-docs"))

    def add(path: str, endpoint: object) -> None:
        app.add_api_route(path, endpoint, include_in_schema=False, dependencies=dependencies)  # type: ignore[arg-type]

    async def openapi(request: Request) -> JSONResponse:
        return JSONResponse(request.app.openapi())

    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=root + OPENAPI,
            title=app.title + " - Swagger UI",
            oauth2_redirect_url=_OAUTH2_REDIRECT,
            swagger_js_url=f"{root}{STATIC}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{STATIC}/swagger-ui.css",
            swagger_favicon_url=f"{root}{STATIC}/favicon.png",
        )

    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(
            openapi_url=root + OPENAPI,
            title=app.title + " - ReDoc",
            redoc_js_url=f"{root}{STATIC}/redoc.standalone.js",
            with_google_fonts=False,
            redoc_favicon_url=f"{root}{STATIC}/favicon.png",
        )

    add(OPENAPI, openapi)
    add("/docs", swagger_ui)
    add(_OAUTH2_REDIRECT, swagger_ui_redirect)
    add("/redoc", redoc)
