"""Shared fixtures: one BLAS thread, and one small default-preset bundle for the whole session."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from threadpoolctl import threadpool_limits

from app.learning.config import TrainConfig, load_config
from app.store import Bundle


@pytest.fixture(autouse=True, scope="session")
def _one_blas_thread() -> Iterator[None]:
    """On the shared 2-core machine, OpenBLAS's spinning threads thrash under load: one
    active loop measured 36 s with 2 threads and 1.4 s with 1. Results do not depend on it."""
    with threadpool_limits(limits=1):
        yield


@pytest.fixture(scope="session")
def default_config() -> TrainConfig:
    return load_config("default", pool_size=3000)


@pytest.fixture(scope="session")
def default_bundle(tmp_path_factory: pytest.TempPathFactory, default_config: TrainConfig) -> Bundle:
    """The default preset on a 3,000-trajectory pool (seed 0), published to a session store."""
    from app.train import train

    return train(default_config, tmp_path_factory.mktemp("store"))


@pytest.fixture(scope="session")
def default_store(default_bundle: Bundle) -> Path:
    return default_bundle.path.parent.parent
