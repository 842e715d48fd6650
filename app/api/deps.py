"""Dependencies, as ``Annotated`` aliases. All are ``async def``: FastAPI runs a plain
``def`` dependency in the thread pool, which would cost the hot path a thread hop."""

from __future__ import annotations

from typing import Annotated, cast

from fastapi import Depends, Request

from app.api.errors import ApiProblem
from app.api.runtime import Loaded, Runtime

__all__ = ["LoadedDep", "RuntimeDep", "serving"]


async def get_runtime(request: Request) -> Runtime:
    return cast(Runtime, request.app.state.runtime)


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def serving(request: Request) -> tuple[Runtime, Loaded]:
    """The runtime and the model snapshot this request will use throughout; 503 while none
    is loaded. The hot path, a plain Starlette route without dependencies, calls it directly."""
    runtime = cast(Runtime, request.app.state.runtime)
    loaded = runtime.current
    if loaded is None:
        raise ApiProblem(503, "not-ready", runtime.not_ready_message, headers={"Retry-After": "5"})
    return runtime, loaded


async def get_loaded(request: Request) -> Loaded:
    return serving(request)[1]


LoadedDep = Annotated[Loaded, Depends(get_loaded)]
