"""What one more label would change, and the labels' noise the linear regressors learnt, on
inputs prepared once."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY
from app.learning.model import ATGPRegressor
from app.learning.prepared import noise_std_mm, one_more_label, prepare
from learning.test_model import _arm, _fit


def test_one_more_label_is_the_posterior_covariance_over_the_labels_variance(tiny: dict[str, Any]) -> None:
    """The std of a mean's move from one more label, |cov(x, x*)| / sqrt(var(y*)), against
    scikit-learn's own posterior covariance of the same regressors (white noise on y* only)."""
    dh = tiny["dh"][:14]
    model = ATGPRegressor(chain=tiny["chain"], study=SPEC_STUDY, features="linear", prior="dh").fit(dh, _arm(dh, np.random.default_rng(3)))
    pool = tiny["test"][0]
    prepared = prepare(model, pool)
    at = 17
    move = one_more_label(model, prepared, at)
    assert move.shape == (len(pool), 10, 3)
    inputs = model.regressor_inputs(pool)
    for j in (0, 7, 29):
        X = model.step_inputs(inputs, j)
        for i in (0, 5, 200, at):
            _, cov = model.regressors_[j].predict(X[[i, at]], return_cov=True)
            assert move[i, j // 3, j % 3] == pytest.approx(abs(cov[0, 1]) / np.sqrt(cov[1, 1]), rel=1e-9)
    with pytest.raises(IndexError):
        one_more_label(model, prepared, len(pool))
    with pytest.raises(ValueError, match="prepared for a model with another chain"):
        one_more_label(_fit(tiny, 25), prepared, 0)
    rbf = ATGPRegressor(chain=tiny["chain"], study=SPEC_STUDY, features="linear", kernel="rbf", prior="dh").fit(dh, _arm(dh))
    with pytest.raises(ValueError, match="no weight-space form"):
        noise_std_mm(rbf)


def test_the_learnt_noise_is_the_residuals_reml_estimate(tiny: dict[str, Any]) -> None:
    dh = tiny["dh"][:40]
    measured = _arm(dh, np.random.default_rng(11))  # 0.005 mm of noise on a discrepancy linear in the inputs
    model = ATGPRegressor(chain=tiny["chain"], study=SPEC_STUDY, features="linear", prior="dh").fit(dh, measured)
    noise = noise_std_mm(model)
    inputs = model.regressor_inputs(dh)
    discrepancy = (measured - SPEC_STUDY.forward_kinematics(dh)).reshape(len(dh), -1)
    for j in range(30):
        design = np.column_stack([np.ones(len(dh)), model.step_inputs(inputs, j)])
        _, rss, rank, _ = np.linalg.lstsq(design, discrepancy[:, j], rcond=None)
        assert noise[j // 3, j % 3] == pytest.approx(np.sqrt(rss[0] / (len(dh) - rank)), rel=1e-6)
    assert 0.003 < float(np.median(noise)) < 0.007  # the tracker's 0.005 mm
