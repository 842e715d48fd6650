"""The OpenAPI document: one concrete set of paths per served model, each with its study's schemas.

What a prediction accepts depends on the model's study (T × C, the columns' bounds), and a
client generator wants one exact type per operation, not a union it cannot tie to a path.
So the document is built from the catalog the service holds when it is asked, and rebuilt
after every reload: each route with ``{name}`` in its path (and ``{version}``) appears once
per served model with the name (and the served version) written in, and the default
model's routes (``/v1/predict`` …) with the default's schemas.

Routes refer to study-dependent schemas by *kind* (:func:`kind`, the names in
:data:`app.api.contract.KINDS`); here each reference becomes that model's component
(``PredictRequest_<model>``, built by :func:`app.api.contract.components`). The prediction
routes parse raw bytes (to enforce size limits while reading and to skip FastAPI's
re-validation), so their bodies are declared through ``openapi_extra`` (:func:`request_body`)
and the hot routes' operations are written by hand (:func:`app.api.routes.v1.model_routes`).

With API keys, the document declares the bearer scheme (``APIKey``) and on each operation the
scope its route was registered with (:func:`app.api.deps.required_scope`; none on health and
readiness), so that Swagger UI's Authorize button sends the key, and clients and schemathesis
know which operations need one.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel

from app.api.deps import scoped_routes
from app.api.errors import PROBLEM_MEDIA_TYPE
from app.api.schemas import Problem

if TYPE_CHECKING:
    from app.api.runtime import Catalog, Runtime

__all__ = ["install", "kind", "oip_errors", "problems", "ref", "request_body"]

_REF = "#/components/schemas/{model}"

_PHRASES = {
    400: "Malformed body (not JSON, not NPY, bad Content-Length).",
    401: "No API key, or one that is not valid: send `Authorization: Bearer <key>` (WWW-Authenticate).",
    403: "The API key lacks the scope of this operation.",
    404: "Unknown model or route.",
    408: "The body did not arrive within ATGP_BODY_TIMEOUT_S.",
    413: "Body or batch over its limit, or its estimated memory over the whole ATGP_MEMORY_BUDGET_MB.",
    415: "Unsupported Content-Type.",
    422: "Invalid input: wrong shape, non-numeric, non-finite or out-of-range value, unknown field.",
    429: "Too many analyses running at once; retry after the Retry-After seconds.",
    503: "The model does not serve (not loaded yet, or its load failed), the memory budget busy past "
    "ATGP_QUEUE_TIMEOUT_S, or shutting down; the detail says which, Retry-After when to retry.",
    504: "The work did not finish within ATGP_WORK_TIMEOUT_S.",
}


def ref(model: type[BaseModel]) -> dict[str, str]:
    return {"$ref": _REF.format(model=model.__name__)}


def kind(name: str) -> dict[str, str]:
    """A reference to a study-dependent schema (a kind of :data:`app.api.contract.KINDS`),
    resolved to the model's own component in the document."""
    from app.api.contract import KINDS

    assert name in KINDS, name
    return {"$ref": _REF.format(model=name)}


def request_body(schema: dict[str, Any], **extra_content: Any) -> dict[str, Any]:
    """``openapi_extra`` for a JSON body of ``schema`` (plus other media types)."""
    content = {"application/json": {"schema": schema}, **extra_content}
    return {"requestBody": {"required": True, "content": content}}


def problems(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """``responses`` entries for problem+json errors."""
    return {
        str(status): {
            "description": _PHRASES[status],
            "content": {PROBLEM_MEDIA_TYPE: {"schema": ref(Problem)}},
        }
        for status in statuses
    }


def oip_errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """``responses`` entries for the Open Inference Protocol's ``{"error": "..."}`` errors."""
    schema = {"type": "object", "properties": {"error": {"type": "string"}}, "required": ["error"]}
    example = {"error": "inputs[0].data[3]: Input should be a finite number"}
    return {
        str(status): {
            "description": _PHRASES[status].replace("Invalid input", "Invalid input (400 under /v2)"),
            "content": {"application/json": {"schema": schema, "example": example}},
        }
        for status in statuses
    }


SCHEME = "APIKey"
_SCHEME_DOC = (
    "An API key of the service's keys file (ATGP_API_KEYS_FILE), sent as `Authorization: Bearer <key>`. "
    "Each operation names the scope it needs: infer, analyze, read, metrics or admin."
)


def install(
    app: FastAPI, models: Iterable[type[BaseModel]], paths: dict[str, Any], *, secured: bool = False
) -> None:
    """Serve the document for the current catalog: FastAPI's (with ``models`` and what they
    use in its components, and ``paths``, the hand-written operations, first) generated
    once, then expanded per served model each time the catalog changes. ``secured``: the
    service checks API keys, and the document says so (the scheme, each operation's scope)."""
    documented: tuple[type[BaseModel], ...] = (*models, Problem)
    cached: dict[str, Any] = {}

    def base() -> dict[str, Any]:
        if "base" not in cached:
            schema = get_openapi(
                title=app.title,
                version=app.version,
                summary=app.summary,
                description=app.description,
                routes=app.routes,
                tags=app.openapi_tags,
            )
            schema["paths"] = {**paths, **schema.get("paths", {})}
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            _replace_default_422(schema["paths"])
            components.pop("HTTPValidationError", None)
            components.pop("ValidationError", None)
            for model in documented:
                model_schema = model.model_json_schema(ref_template=_REF)
                components.update(model_schema.pop("$defs", {}))
                components.setdefault(model.__name__, model_schema)
            if secured:
                _secure(schema, app)
            cached["base"] = schema
        document: dict[str, Any] = cached["base"]
        return document

    def openapi() -> dict[str, Any]:
        runtime: Runtime = app.state.runtime
        catalog = runtime.catalog
        if cached.get("catalog") is not catalog:
            cached["document"] = expand(base(), catalog, runtime.settings.max_batch_json)
            cached["catalog"] = catalog
        document: dict[str, Any] = cached["document"]
        return document

    app.openapi = openapi  # type: ignore[method-assign]


def _secure(schema: dict[str, Any], app: FastAPI) -> None:
    """The bearer scheme, and on each operation its route's scope with the 401 and 403 it may
    answer (an open operation: an empty requirement)."""
    schema["components"]["securitySchemes"] = {
        SCHEME: {"type": "http", "scheme": "bearer", "description": _SCHEME_DOC}
    }
    for path, methods, scope in scoped_routes(app.routes):
        operations = schema["paths"].get(path, {})
        for method in methods:
            operation = operations.get(method.lower())
            if operation is None:
                continue
            operation["security"] = [{SCHEME: [scope]}] if scope else []
            if scope:
                operation.setdefault("responses", {}).update(problems(401, 403))


def expand(base: dict[str, Any], catalog: Catalog, max_batch: int) -> dict[str, Any]:
    """``base`` with its ``{name}`` paths written out for every served model and every kind
    reference resolved to the model's component."""
    from app.api.contract import components, generic_components

    document = copy.deepcopy(base)
    schemas = document["components"]["schemas"]
    default = catalog.default if catalog.current is not None else None
    paths: dict[str, Any] = {}
    named: dict[str, Any] = {}
    for path, operations in base["paths"].items():
        if "{name}" not in path:
            paths[path] = {method: _for_model(op, default, False) for method, op in operations.items()}
            continue
        for name in sorted(catalog.models):
            concrete = path.replace("{name}", name).replace("{version}", catalog.models[name].ref["version"])
            named[concrete] = {method: _for_model(op, name, True) for method, op in operations.items()}
    document["paths"] = {**paths, **named}
    for loaded in catalog.models.values():
        schemas.update(components(loaded, max_batch))
    if default is None:
        schemas.update(generic_components())
    return document


def _for_model(operation: dict[str, Any], name: str | None, named: bool) -> dict[str, Any]:
    """One operation for the model ``name``: its path parameters written in (``named``), its
    kind references resolved (to the generic stand-ins when ``name`` is None)."""
    from app.api.contract import KINDS

    op = copy.deepcopy(operation)
    if named:
        assert name is not None
        params = [p for p in op.get("parameters", []) if not (p["in"] == "path" and p["name"] in ("name", "version"))]
        if params:
            op["parameters"] = params
        else:
            op.pop("parameters", None)
        op["operationId"] = f"{op['operationId']}_{re.sub(r'[^A-Za-z0-9]+', '_', name)}"
        if op.get("tags") == ["v1, by model"]:
            op["tags"] = [f"v1, model {name}"]
    if name is not None:
        kinds = {_REF.format(model=k): _REF.format(model=f"{k}_{name}") for k in KINDS}
        _rewrite_refs(op, kinds)
    return op


def _rewrite_refs(node: Any, refs: dict[str, str]) -> None:
    if isinstance(node, dict):
        target = node.get("$ref")
        if isinstance(target, str) and target in refs:
            node["$ref"] = refs[target]
        for value in node.values():
            _rewrite_refs(value, refs)
    elif isinstance(node, list):
        for value in node:
            _rewrite_refs(value, refs)


def _replace_default_422(paths: dict[str, Any]) -> None:
    """FastAPI documents its own 422 body on routes with parameters; ours is problem+json,
    or under /v2 a 400 ``{"error"}`` (documented on each route)."""
    for path, operations in paths.items():
        for operation in operations.values():
            responses = operation.get("responses", {})
            if "HTTPValidationError" not in str(responses.get("422", "")):
                continue
            if path.startswith("/v2"):
                del responses["422"]
            else:
                responses["422"] = problems(422)["422"]
