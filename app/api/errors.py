"""Problem details (RFC 9457): the service's exception type and all its handlers.

Every error leaves the service as ``application/problem+json``::

    {"type", "title", "status", "detail", "instance", "errors": [{"loc": [...], "msg": ...}]}

except under ``/v2`` (the Open Inference Protocol), whose spec fixes the body as
``{"error": "<message>"}`` and validation failures as 400 rather than 422.

    ApiProblem          raised by routes and the body/array helpers (an AtgpError)
    AtgpError           any other error the client can act on, by its class (:data:`STATUS`):
                        BadInput and BadFile 422, BundleRefused and Unavailable 503,
                        WorkTimeout 504
    RequestValidationError, HTTPException   FastAPI's and Starlette's, re-rendered
    Exception           anything else: a bug, logged with its traceback, 500
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException

from app.errors import AtgpError, BadFile, BadInput, BundleRefused, Unavailable, WorkTimeout

__all__ = [
    "PROBLEM_MEDIA_TYPE",
    "STATUS",
    "ApiProblem",
    "FieldError",
    "format_loc",
    "from_validation_error",
    "install_handlers",
    "invalid_input",
    "oip_message",
    "problem_of",
]

PROBLEM_MEDIA_TYPE = "application/problem+json"
_TYPE_PREFIX = "urn:ur5-atgp:problem:"
OIP_PREFIX = "/v2"

FieldError = dict[str, Any]  # {"loc": [str | int, ...], "msg": str, "type"?: str}

_log = logging.getLogger("atgp.error")


class ApiProblem(AtgpError):
    """An error with an HTTP status, rendered as problem+json (or OIP's ``{"error"}``)."""

    def __init__(
        self,
        status: int,
        slug: str,
        detail: str,
        *,
        errors: Sequence[FieldError] = (),
        headers: Mapping[str, str] | None = None,
        title: str | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.type = _TYPE_PREFIX + slug
        self.title = title or HTTPStatus(status).phrase
        self.detail = detail
        self.errors = list(errors)
        self.headers = dict(headers or {})


# An AtgpError that reaches the service's edge, by its class: (status, problem type slug).
STATUS: tuple[tuple[type[AtgpError], int, str], ...] = (
    (BadInput, 422, "invalid-input"),
    (BadFile, 422, "invalid-input"),
    (BundleRefused, 503, "bundle-refused"),
    (Unavailable, 503, "unavailable"),
    (WorkTimeout, 504, "work-timeout"),
)


def problem_of(exc: AtgpError) -> ApiProblem:
    """The problem an AtgpError is at the HTTP edge (:data:`STATUS`); its message is the detail."""
    if isinstance(exc, ApiProblem):
        return exc
    for kind, status, slug in STATUS:
        if isinstance(exc, kind):
            return ApiProblem(status, slug, str(exc), title="Invalid input" if status == 422 else None)
    return ApiProblem(400, "bad-request", str(exc))


def invalid_input(errors: Sequence[FieldError], detail: str | None = None) -> ApiProblem:
    detail = detail or "; ".join(f"{format_loc(e['loc'])}: {e['msg']}" for e in errors[:3])
    return ApiProblem(422, "invalid-input", detail, errors=errors, title="Invalid input")


def from_validation_error(exc: ValidationError, prefix: Sequence[str | int] = ("body",)) -> ApiProblem:
    """Pydantic's errors as a 400 (unparseable JSON) or 422 (well-formed but wrong) problem."""
    details = exc.errors(include_url=False, include_input=False, include_context=False)
    for err in details:
        if err["type"] == "json_invalid":
            return ApiProblem(
                400, "malformed-json", err["msg"], errors=[_field(prefix, err)], title="Malformed JSON"
            )
    return invalid_input([_field(prefix, err) for err in details[:50]])


def _field(prefix: Sequence[str | int], err: Mapping[str, Any]) -> FieldError:
    return {"loc": [*prefix, *err["loc"]], "msg": err["msg"], "type": err["type"]}


def format_loc(loc: Iterable[str | int]) -> str:
    """``["body", "dh", 0, 3]`` → ``body.dh[0][3]``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "body"


def render(request: Request, problem: ApiProblem) -> JSONResponse:
    headers = dict(problem.headers)
    if request.url.path == OIP_PREFIX or request.url.path.startswith(OIP_PREFIX + "/"):
        return _render_oip(problem, headers)
    body = {
        "type": problem.type,
        "title": problem.title,
        "status": problem.status,
        "detail": problem.detail,
        "instance": request.url.path,
        "errors": problem.errors,
    }
    return JSONResponse(body, problem.status, headers=headers, media_type=PROBLEM_MEDIA_TYPE)


def _render_oip(problem: ApiProblem, headers: dict[str, str]) -> JSONResponse:
    status = 400 if problem.status == 422 else problem.status
    return JSONResponse({"error": oip_message(problem)}, status, headers=headers)


def oip_message(problem: ApiProblem) -> str:
    """The Open Inference Protocol's error message (REST's ``error``, gRPC's status details):
    the field errors, each naming its field, else the detail."""
    if problem.errors and problem.status == 422:
        return "; ".join(f"{format_loc(_strip_body(e['loc']))}: {e['msg']}" for e in problem.errors[:3])
    return problem.detail


def _strip_body(loc: Sequence[str | int]) -> Sequence[str | int]:
    return loc[1:] if loc and loc[0] == "body" else loc


async def _on_problem(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, AtgpError)  # an ApiProblem itself, or any other error of the tree
    return render(request, problem_of(exc))


async def _on_request_validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in exc.errors()[:50]]
    return render(request, invalid_input(errors))


async def _on_http(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, HTTPException)
    slug = HTTPStatus(exc.status_code).phrase.lower().replace(" ", "-")
    detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).description
    if exc.status_code == 404:
        detail = f"no route {request.method} {request.url.path}"
    elif exc.status_code == 405:
        detail = f"{request.method} is not allowed on {request.url.path}"
    return render(request, ApiProblem(exc.status_code, slug, detail, headers=exc.headers))


async def _on_bug(request: Request, exc: Exception) -> JSONResponse:
    _log.error(
        "unhandled error",
        exc_info=exc,
        extra={"request_id": request.scope.get("atgp.request_id"), "path": request.url.path},
    )
    # This response is sent outside the request middleware, which would otherwise add the id.
    request_id = request.scope.get("atgp.request_id")
    headers = {"X-Request-ID": request_id} if request_id else None
    problem = ApiProblem(500, "internal-error", "internal server error; it has been logged", headers=headers)
    return render(request, problem)


def install_handlers(app: FastAPI) -> None:
    app.add_exception_handler(AtgpError, _on_problem)  # ApiProblem among them
    app.add_exception_handler(RequestValidationError, _on_request_validation)
    app.add_exception_handler(HTTPException, _on_http)
    app.add_exception_handler(Exception, _on_bug)
