"""Who a request is from and which model it is for, as dependencies and plain functions.

Every route names the scope it needs once, where it is registered: a FastAPI route with
``dependencies=[Depends(Requires(scope))]``, a hot route or a mounted app through
:func:`authorize` / :class:`Scoped`; :func:`required_scope` reads it back (the OpenAPI
document's security requirements, and the tests that walk the router). The key checks
themselves are :mod:`app.api.auth`'s; here they become 401 and 403 problems.

A request takes the runtime's catalog once (:class:`Serving`) and uses that snapshot
throughout, whatever reloads happen meanwhile. All dependencies are ``async def``: FastAPI
runs a plain ``def`` dependency in the thread pool, which would cost a thread hop; the
hot routes (plain Starlette routes) call :func:`default_model` and :func:`named_model`
directly.
"""

from __future__ import annotations

from collections.abc import Iterator, MutableMapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, cast

from fastapi import Depends, Request
from fastapi.routing import APIRoute, iter_route_contexts
from starlette.routing import BaseRoute, Mount
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api import auth
from app.api.errors import ApiProblem
from app.api.runtime import Catalog, Loaded, Runtime

__all__ = [
    "DefaultDep",
    "ModelDep",
    "Requires",
    "RuntimeDep",
    "Scoped",
    "Serving",
    "authorize",
    "check_key",
    "default_model",
    "named_model",
    "principal_of",
    "required_scope",
    "scoped_routes",
    "serving_of",
]


def authorize(request: Request, scope: auth.Scope) -> auth.Principal:
    """The request's principal if it holds ``scope`` (:func:`check_key`). The principal is
    kept in the request's scope for the access log, the metrics and the admission
    (``atgp.principal``), also when it lacks the scope."""
    keys = cast(auth.KeyRing, request.app.state.keys)
    return check_key(keys, request.headers.get("authorization"), scope, request.scope)


def check_key(
    keys: auth.KeyRing, authorization: str | None, scope: auth.Scope, seen: MutableMapping[str, Any] | None = None
) -> auth.Principal:
    """The principal of an ``Authorization`` value if it holds ``scope``: 401 without a valid
    key, 403 without the scope (with ``WWW-Authenticate``), for any transport (gRPC's
    metadata too). The principal found is put in ``seen["atgp.principal"]``, when given."""
    try:
        principal = keys.authenticate(authorization)
        if seen is not None:
            seen["atgp.principal"] = principal
        auth.require(principal, scope)
    except auth.Unauthenticated as exc:
        raise ApiProblem(401, "unauthorized", str(exc), headers={"WWW-Authenticate": exc.challenge}) from None
    except auth.Forbidden as exc:
        raise ApiProblem(403, "forbidden", str(exc), headers={"WWW-Authenticate": exc.challenge}) from None
    return principal


def principal_of(scope: Scope) -> auth.Principal | None:
    """The principal :func:`authorize` found for a request (None: not authenticated)."""
    principal = scope.get("atgp.principal")
    return principal if isinstance(principal, auth.Principal) else None


class Requires:
    """A route dependency: the request must hold ``scope`` (:func:`authorize`)."""

    def __init__(self, scope: auth.Scope) -> None:
        self.scope = scope

    async def __call__(self, request: Request) -> auth.Principal:
        return authorize(request, self.scope)


class Scoped:
    """An ASGI app (a mounted one: the docs' static files) behind :func:`authorize`."""

    def __init__(self, app: ASGIApp, scope: auth.Scope) -> None:
        self.app = app
        self.scope = scope

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            authorize(Request(scope, receive), self.scope)
        await self.app(scope, receive, send)


def required_scope(route: BaseRoute) -> auth.Scope | None:
    """The scope a route needs, as registered (None: open to all, as health and readiness)."""
    if isinstance(route, APIRoute):
        for dependency in route.dependencies:
            if isinstance(dependency.dependency, Requires):
                return dependency.dependency.scope
        return None
    if isinstance(route, Mount):
        return route.app.scope if isinstance(route.app, Scoped) else None
    scope: auth.Scope | None = getattr(route, "required_scope", None)
    return scope


def scoped_routes(routes: Sequence[BaseRoute]) -> Iterator[tuple[str, frozenset[str], auth.Scope | None]]:
    """(path, methods, scope) of every route an app serves, included routers flattened (a
    mount: GET; a Starlette route's automatic HEAD left out)."""
    for context in iter_route_contexts(routes):
        route = context.route
        methods = frozenset({"GET"}) if isinstance(route, Mount) else frozenset(context.methods or ()) - {"HEAD"}
        yield str(context.path), methods, required_scope(route)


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
