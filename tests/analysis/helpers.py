"""A served model whose surrogate is the study's exact forward kinematics (no training), and the
population the evaluator's report is tested on (tests/analysis/conftest.py's ``report``)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.domain.study import Study
from app.scoring import ServedModel

N = 20_000
SEED = 1  # the bundle is trained on seed 0
CHUNK = 7_000  # not a multiple of the accumulation block, nor a divisor of N


class ExactSurrogate:
    """predict = the exact FK, std 0; nothing is out of domain."""

    def __init__(self, study: Study) -> None:
        self.study = study

    def predict(self, dh: NDArray[np.floating], return_std: bool = False) -> Any:
        mean = self.study.forward_kinematics(np.asarray(dh, dtype=np.float64))
        return (mean, np.zeros_like(mean)) if return_std else mean

    def out_of_domain(self, dh: NDArray[np.floating]) -> NDArray[np.bool_]:
        return np.zeros(len(dh), dtype=bool)


def exact_model(study: Study, name: str = "exact") -> ServedModel:
    return ServedModel(
        name, "v1", ExactSurrogate(study), study.nominal_trajectory_mm(), study.tolerance_mm, {}, study=study
    )
