"""Reference paths that the fused predict replaced, kept to pin it (tests, benchmarks).

Each computes what :meth:`app.learning.model.ATGPRegressor.predict` must equal, the slow
and obvious way.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from sklearn.utils.validation import check_is_fitted

from app.learning.blas import single_threaded_blas
from app.learning.model import ATGPRegressor

__all__ = ["predict_one_by_one", "predict_row_major"]


def predict_one_by_one(
    model: ATGPRegressor, dh: NDArray[np.floating]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each scikit-learn regressor's own ``predict(return_std=True)``, one output at a time.

    With ``prior="dh"`` the DH model's positions are added to the means and the white
    noise (the measurements') taken out of the variances, as the model defines them.
    """
    check_is_fitted(model, "regressors_")
    dh = np.asarray(dh, dtype=np.float64)
    inputs = model.regressor_inputs(dh)
    mean = np.empty((len(inputs), model.study.n_steps, 3))
    std = np.empty_like(mean)
    for j, gpr in enumerate(model.regressors_):
        m, s = gpr.predict(model.step_inputs(inputs, j), return_std=True)
        if model.prior == "dh":
            noise = gpr.kernel_.get_params()["k2__noise_level"] * gpr._y_train_std**2
            s = np.sqrt(np.maximum(s * s - noise, 0.0))
        mean[:, j // 3, j % 3], std[:, j // 3, j % 3] = m, s
    if model.prior == "dh":
        mean += model.study.forward_kinematics(dh)
    return mean, std


def predict_row_major(
    model: ATGPRegressor, inputs: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weight-space mean and std from row-major inputs (n, S, p − 1), as
    :meth:`~app.learning.model.ATGPRegressor.regressor_inputs` gives them."""
    plan = model.plan_
    assert plan is not None
    psi = np.empty((inputs.shape[1], plan.p, len(inputs)))
    psi[:, 0] = plan.sigma0
    psi[:, 1:] = inputs.transpose(1, 2, 0)
    mean = np.empty((len(inputs), model.study.n_steps, 3))
    std = np.empty_like(mean)
    with single_threaded_blas():
        model.predict_design(psi, mean, std)
    return mean, std
