"""Robustness tests: bad input by class, store faults through the CLI and the service, reload
under load, reproducibility. Reuses ``default_store`` (tests/conftest.py)."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from . import support


@pytest.fixture(autouse=True, scope="session")
def _write_case_counts() -> Iterator[None]:
    yield
    support.write_counts()


@pytest.fixture(autouse=True)
def _no_atgp_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """In-process settings and store loads come from the test, never from the caller's ATGP_*."""
    for key in list(os.environ):
        if key.startswith("ATGP_") and key not in (support.COUNTS_ENV, support.EXTENDED_ENV):
            monkeypatch.delenv(key)
