"""Helpers shared by the service tests."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.api.metrics import Metrics
from app.api.runtime import Catalog, Runtime
from app.api.settings import Settings
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.scoring import ServedModel

from . import fake

with warnings.catch_warnings():
    # Starlette 1.x deprecates its TestClient on httpx in favour of httpx2, which the
    # project does not depend on yet; the client works the same either way.
    warnings.filterwarnings("ignore", r"Using `httpx` with `starlette.testclient` is deprecated")
    from fastapi.testclient import TestClient

__all__ = ["ADMIN_TOKEN", "TestClient", "assert_problem", "catalog", "nominal", "perturbed"]

ADMIN_TOKEN = "test-admin-token"


def nominal() -> list[list[float]]:
    result: list[list[float]] = SPEC_STUDY.nominal_dh().tolist()
    return result


def perturbed(n: int, seed: int = 0) -> NDArray[np.float64]:
    """SPEC-distributed DH matrices; a few fail the default tolerance."""
    return sample_dh(n, seed, study=SPEC_STUDY)


def assert_problem(response: Any, status: int, loc: list[Any] | None = None) -> dict[str, Any]:
    """The response is problem+json with ``status`` (and an error at ``loc``, when given)."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body: dict[str, Any] = response.json()
    assert set(body) == {"type", "title", "status", "detail", "instance", "errors"}
    assert body["status"] == status
    assert body["detail"]
    if loc is not None:
        locs = [e["loc"] for e in body["errors"]]
        assert loc in locs, locs
    return body


def catalog(*models: ServedModel) -> Catalog:
    """What a runtime serving ``models`` (the first the default) holds after loading them."""
    runtime = Runtime(Settings(), fake.serving(*models), Metrics())
    runtime.reload_sync("startup")
    return runtime.catalog
