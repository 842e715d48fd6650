"""ResidualGPR: a GP on what a fixed least-squares mean leaves, predicting in y's units."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, DotProduct, WhiteKernel

from app.learning.residual_gp import ResidualGPR


def _kernel(noise: float) -> object:
    return ConstantKernel(1.0, "fixed") * DotProduct(1.0, "fixed") + WhiteKernel(noise, "fixed")


def test_equals_a_plain_gp_on_the_normalised_residual() -> None:
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 3))
    y = 700.0 + X @ [0.5, -2.0, 1.0] + 1e-7 * rng.normal(size=40)  # a fit far below 1e-6 of the spread
    design = np.column_stack([np.ones(40), X])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    scale = float(np.std(y - design @ coef))
    model = ResidualGPR(kernel=_kernel(1.0), mean_coef=coef, scale=scale, alpha=0.0, optimizer=None).fit(X, y)
    plain = GaussianProcessRegressor(kernel=_kernel(1.0), alpha=0.0, optimizer=None).fit(X, (y - design @ coef) / scale)
    test = rng.normal(size=(25, 3))
    mean, std = model.predict(test, return_std=True)
    m, s = plain.predict(test, return_std=True)
    np.testing.assert_allclose(mean, coef[0] + test @ coef[1:] + scale * m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(std, scale * s, rtol=1e-12)
    np.testing.assert_array_equal(model.predict(test), mean)
    # the std is the residual's scale (~1e-7), not a 1e-6-of-the-spread floor
    assert 1e-8 < float(np.median(std)) < 1e-6
    with pytest.raises(NotImplementedError):
        model.predict(test, return_cov=True)


def test_is_a_scikit_learn_estimator() -> None:
    model = ResidualGPR(kernel=_kernel(1.0), mean_coef=np.array([1.0, 2.0]), scale=3.0)
    params = model.get_params()
    assert params["scale"] == 3.0 and np.array_equal(params["mean_coef"], [1.0, 2.0])
    assert "normalize_y" not in params and model.normalize_y is False
    again = clone(model)
    assert again.scale == 3.0 and np.array_equal(again.mean_coef, [1.0, 2.0])
