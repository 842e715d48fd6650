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


ORIENTATION_STUDY = {  # SPEC's UR5 with a 150 mm tool and an orientation tolerance
    "name": "ur5-drill",
    "robot": {"dh": [{"d": 89.2, "a": 0, "alpha": 90}, {"d": 0, "a": 425, "alpha": 0},
                     {"d": 0, "a": 392, "alpha": 0}, {"d": 109.4, "a": 0, "alpha": 90},
                     {"d": 94.75, "a": 0, "alpha": -90}, {"d": 82.5, "a": 0, "alpha": 0}]},
    "path": [[90, -28.4, 89.82, 58.67, theta5, -179.99] for theta5 in range(-90, 91, 30)],
    "uncertainty": {
        "theta1": {"dist": "uniform", "std": 0.0183}, "theta5": {"dist": "uniform", "std": 0.0183},
        "theta4": {"dist": "uniform", "std": 0.0183},
        "a2": {"dist": "normal", "rel_std": 0.001}, "a3": {"dist": "normal", "rel_std": 0.001},
        "tool.z": {"dist": "normal", "std": 0.2},
    },
    "tolerance_mm": 1.35,
    "tool": {"xyz": [0, 0, 150], "rpy": [0, 0, 0]},
    "orientation_tolerance_deg": 0.056,
}  # fmt: skip


@pytest.fixture(scope="session")
def orientation_bundle(tmp_path_factory: pytest.TempPathFactory) -> Bundle:
    """The default preset on a study with a tool and an orientation tolerance (7 steps, a
    1,000-trajectory pool), published alone to a session store."""
    from app.domain.study import Study
    from app.runs.train import train

    study = Study.from_dict(ORIENTATION_STUDY)
    return train(load_config("default", pool_size=1000), tmp_path_factory.mktemp("orientation"), study=study, name=study.name)


@pytest.fixture(scope="session")
def orientation_store(orientation_bundle: Bundle) -> Path:
    return orientation_bundle.path.parent.parent
