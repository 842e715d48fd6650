"""Fixtures for the service tests.

Everything is built on ``served_model`` (and ``other_model``, of another study): swap it
for a loaded bundle (``app.bundles.load.load_served_model``) to run the whole suite against a
trained model.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from app.api.main import create_app
from app.api.runtime import Source
from app.api.settings import ENV_PREFIX, Settings
from app.scoring import ServedModel

from . import fake
from .helpers import TestClient

MakeClient = Callable[..., TestClient]


@pytest.fixture(autouse=True)
def _no_atgp_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Settings come from the test, never from the caller's ATGP_* variables."""
    for key in list(os.environ):
        if key.startswith(ENV_PREFIX):
            monkeypatch.delenv(key)


@pytest.fixture(scope="session")
def served_model() -> ServedModel:
    """The default model every test serves (immutable, so shared)."""
    return fake.served_model()


@pytest.fixture(scope="session")
def other_model() -> ServedModel:
    """A second served model, of another study (UR10e, 8 × 15)."""
    return fake.other_model()


@pytest.fixture
def settings(tmp_path: Any) -> Settings:
    return Settings(store=tmp_path)


@pytest.fixture
def make_client(settings: Settings, served_model: ServedModel, other_model: ServedModel) -> MakeClient:
    """``make_client(source=None, **settings)`` → a TestClient, to enter with ``with``; the
    default source serves ``served_model`` (the default) and ``other_model``."""

    def make(source: Source | None = None, **overrides: Any) -> TestClient:
        app = create_app(settings.model_copy(update=overrides), source or fake.serving(served_model, other_model))
        return TestClient(app)

    return make


@pytest.fixture
def client(make_client: MakeClient) -> Iterator[TestClient]:
    with make_client() as test_client:
        yield test_client
