"""Fixtures of the evaluator's tests and of the tests of the files it writes: the default
preset trained on a 2,000-trajectory pool, and its report on N trajectories of seed SEED."""

from __future__ import annotations

from typing import Any

import pytest

from app.analysis.report import evaluate
from app.bundles.keys import SIGNING_KEY_FILE_ENV, VERIFY_KEY_FILE_ENV
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY
from app.learning.config import load_config
from app.runs.train import train
from app.scoring import ServedModel

from analysis.helpers import CHUNK, SEED, N


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> ServedModel:
    store_dir = tmp_path_factory.mktemp("store")
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv(SIGNING_KEY_FILE_ENV, raising=False)
        mp.delenv(VERIFY_KEY_FILE_ENV, raising=False)
        train(load_config("default", pool_size=2000), store_dir, study=SPEC_STUDY)
        return load_served_model(store_dir)


@pytest.fixture(scope="module")
def progress_calls() -> list[tuple[int, int]]:
    return []


@pytest.fixture(scope="module")
def report(model: ServedModel, progress_calls: list[tuple[int, int]]) -> dict[str, Any]:
    return evaluate(
        model, N, SEED, chunk=CHUNK, progress=lambda done, total: progress_calls.append((done, total))
    )
