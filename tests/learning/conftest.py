"""Fixtures of the model's tests: 400 trajectories of SPEC's study with their chain and a
30-trajectory synthetic source, and 300 test trajectories."""

from __future__ import annotations

from typing import Any

import pytest

from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import simulate
from app.learning.preprocessing import PreprocessingChain
from app.learning.source_domain import synthetic_source


@pytest.fixture(scope="module")
def tiny() -> dict[str, Any]:
    dh, pos = simulate(400, 3, study=SPEC_STUDY)
    chain = PreprocessingChain().fit(dh, pos)
    source_dh, source_mm = synthetic_source(chain, 30, 0.1, seed=0, study=SPEC_STUDY)
    test_dh, test_mm = simulate(300, 9, study=SPEC_STUDY)
    return {
        "dh": dh,
        "pos": pos,
        "chain": chain,
        "source": (source_dh, source_mm),
        "test": (test_dh, test_mm),
    }
