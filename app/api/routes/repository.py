"""The model-repository extension's load and unload, under the admin scope:
``POST /v2/repository/models/{name}/load`` and ``…/unload`` (the index is in
:mod:`app.api.routes.v2`).

A load reloads that one name (any bundle name in the store, served or not) in every worker
process, the others untouched; a failed load leaves the version that served serving. An
unload stops serving the name in every worker until it is loaded again; reloads leave it
unloaded. Models come from the store: a load's ``config`` or files are refused.

They are not in the OpenAPI document (as ``/metrics`` is not): the document writes every
``{name}`` path out per served model, and a load takes any name in the store; its fuzzing
would unload the models the rest of it exercises. docs/oip.md documents them.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ConfigDict, Field, Strict

from app.api.body import JSON, parse_json, read_body, require_media
from app.api.deps import RuntimeDep
from app.api.routes.ops import reload_failed, require_admin, workers_of
from app.api.schemas import WorkersReport
from app.api.workers import Report

__all__ = ["router"]

router = APIRouter(prefix="/v2/repository", tags=["Open Inference Protocol (v2)"], dependencies=[Depends(require_admin)])


class LoadParameters(BaseModel):
    model_config = ConfigDict(extra="forbid")


class UnloadParameters(BaseModel):
    model_config = ConfigDict(extra="forbid")

    unload_dependents: Annotated[bool, Strict()] = Field(False, description="Accepted; no model has dependents.")


class LoadRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{}]})

    parameters: LoadParameters | None = Field(None, description="None are taken: bundles come from the store.")


class UnloadRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"parameters": {"unload_dependents": False}}]})

    parameters: UnloadParameters | None = None


class RepositoryChange(BaseModel):
    name: str
    state: str = Field(description="READY or UNAVAILABLE, as the index now says.")
    version: str | None
    reason: str
    workers: WorkersReport


async def _body(request: Request, model: type[BaseModel], limit: int) -> None:
    body = await read_body(request, limit)
    if body.strip():
        require_media(request, (JSON,), missing=JSON)
        parse_json(model, body)


def _answer(runtime: Any, name: str, report: Report) -> dict[str, Any]:
    if not report.ok:
        raise reload_failed(report, runtime.catalog)
    entry = runtime.catalog.state(name)
    assert entry is not None
    return {**entry.as_dict(), "workers": report.as_dict()}


@router.post("/models/{name}/load", response_model=RepositoryChange, include_in_schema=False)
async def load(name: str, request: Request, runtime: RuntimeDep) -> dict[str, Any]:
    """Load the bundle ``name``'s latest version (the default model's pinned one) in every
    worker and serve it; 400 for a name the store does not have, 503 when the load fails
    (the version that served keeps serving)."""
    await _body(request, LoadRequest, runtime.settings.max_body_bytes)
    return _answer(runtime, name, await workers_of(request).load(name))


@router.post("/models/{name}/unload", response_model=RepositoryChange, include_in_schema=False)
async def unload(name: str, request: Request, runtime: RuntimeDep) -> dict[str, Any]:
    """Stop serving ``name`` in every worker until it is loaded again; 400 for a name not
    served and for the default model."""
    await _body(request, UnloadRequest, runtime.settings.max_body_bytes)
    return _answer(runtime, name, await workers_of(request).unload(name))
