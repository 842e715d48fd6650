"""An estimator rebuilt from its saved chain and regressors predicts what the fitted one does."""

from __future__ import annotations

import io
from typing import Any

import joblib
import numpy as np
import pytest

from app.domain.study import SPEC_STUDY
from app.learning.rebuild import estimator_from_parts
from learning.test_model import _fit


def test_from_parts_and_pickle_round_trips_are_exact(tiny: dict[str, Any]) -> None:
    model = _fit(tiny, 25, angle_squares="largest")
    params = model.get_model_params()
    assert "chain" not in params and params["angle_squares"] == "largest" and params["kernel"] == "linear"
    rebuilt = estimator_from_parts(params, model.chain_, model.regressors_, study=SPEC_STUDY)
    buffer = io.BytesIO()
    joblib.dump({"chain": model.chain_, "regressors": model.regressors_}, buffer)
    buffer.seek(0)
    parts = joblib.load(buffer)
    reloaded = estimator_from_parts(params, parts["chain"], parts["regressors"], study=SPEC_STUDY)
    dh = tiny["test"][0]
    mean, std = model.predict(dh, return_std=True)
    for other in (rebuilt, reloaded):
        m2, s2 = other.predict(dh, return_std=True)
        np.testing.assert_array_equal(m2, mean)
        np.testing.assert_array_equal(s2, std)
        np.testing.assert_array_equal(other.out_of_domain(dh), model.out_of_domain(dh))


def test_from_parts_refuses_wrong_regressors(tiny: dict[str, Any]) -> None:
    model = _fit(tiny, 12)
    params = model.get_model_params()
    with pytest.raises(ValueError, match="30"):
        estimator_from_parts(params, model.chain_, model.regressors_[:29], study=SPEC_STUDY)
    with pytest.raises(ValueError, match="GaussianProcessRegressor"):
        estimator_from_parts(params, model.chain_, [*model.regressors_[:29], object()], study=SPEC_STUDY)  # type: ignore[list-item]
