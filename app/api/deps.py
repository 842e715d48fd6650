"""Which model a request is for, as dependencies (``Annotated`` aliases) and plain functions.

A request takes the runtime's catalog once (:class:`Serving`) and uses that snapshot
throughout, whatever reloads happen meanwhile. All dependencies are ``async def``: FastAPI
runs a plain ``def`` dependency in the thread pool, which would cost a thread hop; the
hot routes (plain Starlette routes) call :func:`default_model` and :func:`named_model`
directly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, cast

from fastapi import Depends, Request

from app.api.errors import ApiProblem
from app.api.runtime import Catalog, Loaded, Runtime

__all__ = ["DefaultDep", "ModelDep", "RuntimeDep", "Serving", "default_model", "named_model", "serving_of"]


@dataclass(frozen=True)
class Serving:
    """The model a request is for, with the runtime and the catalog it was taken from."""

    runtime: Runtime
    catalog: Catalog
    loaded: Loaded


async def get_runtime(request: Request) -> Runtime:
    return cast(Runtime, request.app.state.runtime)


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def default_model(request: Request) -> Serving:
    """The default model (``ATGP_MODEL``, else the store's latest); 503 while it does not serve."""
    runtime = cast(Runtime, request.app.state.runtime)
    catalog = runtime.catalog
    loaded = catalog.current
    if loaded is None:
        raise ApiProblem(503, "not-ready", runtime.not_ready_message(), headers={"Retry-After": "5"})
    return Serving(runtime, catalog, loaded)


def named_model(request: Request, name: str, version: str | None = None) -> Serving:
    """The served model ``name`` (at ``version``, when given); 404 for a name or version not
    served, 503 for a name whose bundle could not be loaded (or while nothing could be listed)."""
    return serving_of(cast(Runtime, request.app.state.runtime), name, version)


def serving_of(runtime: Runtime, name: str, version: str | None = None) -> Serving:
    """:func:`named_model` for any transport (gRPC's requests are no HTTP requests)."""
    catalog = runtime.catalog
    loaded = catalog.models.get(name)
    if loaded is None:
        if catalog.state(name) is not None or not catalog.index:  # failed to load, or nothing listed yet
            raise ApiProblem(503, "not-ready", runtime.not_ready_message(name), headers={"Retry-After": "5"})
        served = ", ".join(sorted(catalog.models)) or "no model"
        raise ApiProblem(
            404,
            "unknown-model",
            f"unknown model {name!r}; this server serves {served}",
            errors=[{"loc": ["path", "name"], "msg": "unknown model", "type": "unknown_model"}],
        )
    if version is not None and version != loaded.ref["version"]:
        raise ApiProblem(
            404,
            "unknown-model",
            f"unknown version {version!r} of model {name!r}; this server serves version {loaded.ref['version']}",
            errors=[{"loc": ["path", "version"], "msg": "unknown version", "type": "unknown_model"}],
        )
    return Serving(runtime, catalog, loaded)


async def _default(request: Request) -> Serving:
    return default_model(request)


async def _named(request: Request, name: str) -> Serving:
    return named_model(request, name, request.path_params.get("version"))


DefaultDep = Annotated[Serving, Depends(_default)]
ModelDep = Annotated[Serving, Depends(_named)]
