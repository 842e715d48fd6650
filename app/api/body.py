"""Request bodies: media types, size limits enforced while reading, JSON parsing."""

from __future__ import annotations

from typing import TypeVar

from fastapi import Request
from pydantic import BaseModel, ValidationError
from starlette.requests import ClientDisconnect

from app.api.errors import ApiProblem, from_validation_error

__all__ = ["JSON", "NPY", "NPZ", "media_type", "parse_json", "read_body", "require_media", "wants_npz"]

JSON = "application/json"
NPY = "application/x-npy"
NPZ = "application/x-npz"

M = TypeVar("M", bound=BaseModel)


def media_type(value: str | None) -> str | None:
    """``"Application/JSON; charset=utf-8"`` → ``"application/json"``; ``+json`` types count as JSON."""
    if not value:
        return None
    kind = value.split(";", 1)[0].strip().lower()
    return JSON if kind.endswith("+json") else kind


def require_media(request: Request, accepted: tuple[str, ...], *, missing: str | None = None) -> str:
    """The request's media type if it is one of ``accepted`` (``missing`` stands in for none), else 415."""
    kind = media_type(request.headers.get("content-type")) or missing
    if kind in accepted:
        return kind
    raise ApiProblem(
        415,
        "unsupported-media-type",
        f"Content-Type {request.headers.get('content-type')!r} is not accepted; send {' or '.join(accepted)}",
        errors=[{"loc": ["header", "content-type"], "msg": f"expected {' or '.join(accepted)}"}],
    )


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refusing (413) as soon as Content-Length or the bytes received pass ``limit``."""
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.isdigit():
            raise ApiProblem(400, "bad-content-length", f"Content-Length {declared!r} is not a byte count")
        if int(declared) > limit:
            raise _too_large(int(declared), limit)
    chunks: list[bytes] = []
    received = 0
    try:
        async for chunk in request.stream():
            received += len(chunk)
            if received > limit:
                raise _too_large(received, limit)
            chunks.append(chunk)
    except ClientDisconnect:  # the client's fault, not a bug; nobody is left to read the answer
        raise ApiProblem(
            400,
            "incomplete-body",
            f"the client closed the connection after {received} bytes of the body"
            + (f" (Content-Length {declared})" if declared is not None else ""),
            errors=[{"loc": ["body"], "msg": "incomplete body"}],
        ) from None
    return b"".join(chunks)


def _too_large(size: int, limit: int) -> ApiProblem:
    return ApiProblem(
        413,
        "body-too-large",
        f"request body of {size} bytes or more exceeds the limit of {limit} bytes (ATGP_MAX_BODY_BYTES)",
        errors=[{"loc": ["body"], "msg": f"at most {limit} bytes"}],
    )


def parse_json(model: type[M], body: bytes) -> M:
    """Validate a JSON body; 400 if it is not JSON, 422 naming the field if it is wrong."""
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        raise from_validation_error(exc) from None


def wants_npz(accept: str | None) -> bool:
    """True when the Accept header lists ``application/x-npz`` (with a non-zero q)."""
    if not accept:
        return False
    for item in accept.split(","):
        kind, *params = (p.strip() for p in item.split(";"))
        if kind.lower() == NPZ:
            return not any(p.replace(" ", "") in ("q=0", "q=0.0", "q=0.00", "q=0.000") for p in params)
    return False
