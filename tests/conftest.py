"""Shared fixtures: one BLAS thread, one small default-preset bundle for the whole session, a
store holding two bundles of different studies (SPEC's and a UR10e one), a headless
browser (tests/browser.py), and Debian's nginx (tests/test_proxy.py)."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from threadpoolctl import threadpool_limits

from app.bundles.store import Bundle
from app.domain.study import SPEC_STUDY
from app.learning.config import TrainConfig, load_config

from browser import REQUIRE_ENV, Browser, find_chromium

FIXTURES = Path(__file__).resolve().parent / "fixtures"
OTHER_STUDY_FILE = FIXTURES / "ur10e-place.study.json"  # 8 steps, encoder noise on all six joints


@pytest.fixture(autouse=True, scope="session")
def _one_blas_thread() -> Iterator[None]:
    """On the shared 2-core machine, OpenBLAS's spinning threads thrash under load: one
    active loop measured 36 s with 2 threads and 1.4 s with 1. Results do not depend on it."""
    with threadpool_limits(limits=1):
        yield


@pytest.fixture(scope="session")
def bool_shape_npy() -> bytes:
    """An NPY file of one trajectory whose header's shape is (True, 10, 15), which numpy's
    header parser accepts and numpy's reshape then refuses with a TypeError."""
    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (True, 10, 15), }"
    header += b" " * (117 - len(header)) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + bytes(1200)


@pytest.fixture(scope="session")
def default_config() -> TrainConfig:
    return load_config("default", pool_size=3000)


@pytest.fixture(scope="session")
def default_bundle(tmp_path_factory: pytest.TempPathFactory, default_config: TrainConfig) -> Bundle:
    """The default preset on a 3,000-trajectory pool (seed 0), published to a session store."""
    from app.runs.train import train

    return train(default_config, tmp_path_factory.mktemp("store"), study=SPEC_STUDY)


@pytest.fixture(scope="session")
def default_store(default_bundle: Bundle) -> Path:
    return default_bundle.path.parent.parent


@pytest.fixture(scope="session")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Browser:
    """Headless Chromium; missing, it fails the test where $TESTS_REQUIRE_BROWSER is set (CI)
    and skips it elsewhere."""
    executable = find_chromium()
    if executable is None:
        message = "no chromium on PATH (Debian: apt-get install chromium)"
        if os.environ.get(REQUIRE_ENV):
            pytest.fail(f"{message}, and ${REQUIRE_ENV} requires it")
        pytest.skip(message)
    return Browser(executable, tmp_path_factory.mktemp("chromium"))


NGINX_REQUIRE_ENV = "TESTS_REQUIRE_NGINX"


@pytest.fixture(scope="session")
def nginx() -> str:
    """Debian's nginx executable; missing, it fails the test where $TESTS_REQUIRE_NGINX is set
    (CI) and skips it elsewhere."""
    executable = shutil.which("nginx") or shutil.which("nginx", path="/usr/sbin:/sbin")
    if executable is None:
        message = "no nginx on PATH (Debian: apt-get install nginx)"
        if os.environ.get(NGINX_REQUIRE_ENV):
            pytest.fail(f"{message}, and ${NGINX_REQUIRE_ENV} requires it")
        pytest.skip(message)
    return executable


@pytest.fixture(scope="session")
def two_study_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``ur10e-place`` (the UR10e study of tests/fixtures, 8 × 15) and ``default`` (SPEC's,
    10 × 15), small pools, published in that order: the store's latest is ``default``."""
    from app.domain.study import load_study
    from app.runs.train import train

    store_dir = tmp_path_factory.mktemp("two-studies")
    study = load_study(OTHER_STUDY_FILE)
    train(load_config("default", pool_size=300), store_dir, study=study, name=study.name)
    train(load_config("default", pool_size=300), store_dir, study=SPEC_STUDY)
    return store_dir
