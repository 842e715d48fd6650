"""OpenAPI for routes that read their bodies themselves.

The prediction routes parse raw bytes (to enforce size limits while reading and to skip
FastAPI's re-validation), so FastAPI cannot see their body models. :func:`request_body`
documents them through ``openapi_extra`` by reference, and :func:`install` adds the
referenced models to ``components.schemas``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel

from app.api.errors import PROBLEM_MEDIA_TYPE
from app.api.schemas import Problem

__all__ = ["install", "oip_errors", "problems", "ref", "request_body"]

_REF = "#/components/schemas/{model}"

_PHRASES = {
    400: "Malformed body (not JSON, not NPY, bad Content-Length).",
    401: "No bearer token.",
    403: "Wrong bearer token.",
    404: "Unknown model or route.",
    408: "The body did not arrive within ATGP_BODY_TIMEOUT_S.",
    413: "Body or batch over its limit, or its estimated memory over the whole ATGP_MEMORY_BUDGET_MB.",
    415: "Unsupported Content-Type.",
    422: "Invalid input: wrong shape, non-numeric, non-finite or out-of-range value, unknown field.",
    429: "Too many analyses running at once; retry after the Retry-After seconds.",
    503: "No model loaded (yet, or its load failed), the memory budget busy past ATGP_QUEUE_TIMEOUT_S, "
    "or shutting down; the detail says which, Retry-After when to retry.",
    504: "The work did not finish within ATGP_WORK_TIMEOUT_S.",
}


def ref(model: type[BaseModel]) -> dict[str, str]:
    return {"$ref": _REF.format(model=model.__name__)}


def request_body(model: type[BaseModel], example: Any, **extra_content: Any) -> dict[str, Any]:
    """``openapi_extra`` for a JSON body validated by ``model`` (plus other media types)."""
    content = {"application/json": {"schema": ref(model), "example": example}, **extra_content}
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


def install(app: FastAPI, models: Iterable[type[BaseModel]], paths: dict[str, Any]) -> None:
    """Generate the schema once, with ``models`` (and what they use) in its components and
    ``paths``, the hand-written path items of routes FastAPI does not document, first."""
    documented: tuple[type[BaseModel], ...] = (*models, Problem)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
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
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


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
