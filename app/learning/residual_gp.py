"""A GP regressor on what a fixed linear mean leaves (the taylor features' regressors).

``y = b · [1, x] + s · f(x)``, ``f`` a GP: Rasmussen & Williams §2.7's explicit basis with
the coefficients ``b`` fixed at their least-squares values on the target samples (a
plug-in), and ``s`` the residuals' standard deviation. Why: the taylor features fit the FK
to its third-order Taylor terms, ~1e-7 of the outputs' spread, and a kernel-space GP on
the outputs themselves cannot hold a noise variance below ~1e-12 of their variance in
float64 (its kernel matrix stops being positive definite), so its std would be that floor,
not the fit's. Removing the least-squares fit first leaves residuals of unit scale, whose
noise the GP estimates like any other. With a linear kernel on the same features, the GP's
posterior covariance of the weights is the one of the full Bayesian linear regression (it
does not depend on the targets), so the std keeps the uncertainty of ``b``.
"""

from __future__ import annotations

from typing import Any, Self

import numpy as np
from numpy.typing import NDArray
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import Kernel

__all__ = ["ResidualGPR"]


class ResidualGPR(GaussianProcessRegressor):  # type: ignore[misc]
    """``GaussianProcessRegressor`` of ``(y − mean_coef · [1, x]) / scale``; predicts in y's units.

    Parameters
    ----------
    kernel : Kernel
    mean_coef : ndarray of shape (1 + n_features,)
        The fixed linear mean, intercept first.
    scale : float
        What the residuals are divided by.
    alpha, optimizer, n_restarts_optimizer, copy_X_train, n_targets, random_state
        As for :class:`~sklearn.gaussian_process.GaussianProcessRegressor` (``normalize_y``
        is off: ``mean_coef`` and ``scale`` normalise).
    """

    def __init__(
        self,
        kernel: Kernel | None = None,
        *,
        mean_coef: NDArray[np.float64] | None = None,
        scale: float = 1.0,
        alpha: Any = 1e-10,
        optimizer: Any = "fmin_l_bfgs_b",
        n_restarts_optimizer: int = 0,
        copy_X_train: bool = True,
        n_targets: int | None = None,
        random_state: Any = None,
    ) -> None:
        super().__init__(
            kernel=kernel,
            alpha=alpha,
            optimizer=optimizer,
            n_restarts_optimizer=n_restarts_optimizer,
            normalize_y=False,
            copy_X_train=copy_X_train,
            n_targets=n_targets,
            random_state=random_state,
        )
        self.mean_coef = mean_coef
        self.scale = scale

    def linear_mean(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        coef = np.asarray(self.mean_coef, dtype=np.float64)
        return np.asarray(coef[0] + np.asarray(X) @ coef[1:])

    def fit(self, X: NDArray[np.float64], y: NDArray[np.float64]) -> Self:
        super().fit(X, (np.asarray(y) - self.linear_mean(X)) / self.scale)
        return self

    def predict(
        self, X: NDArray[np.float64], return_std: bool = False, return_cov: bool = False
    ) -> Any:
        if return_cov:
            raise NotImplementedError("ResidualGPR predicts means and standard deviations")
        mean = self.linear_mean(X)
        if return_std:
            m, s = super().predict(X, return_std=True)
            return mean + self.scale * m, self.scale * s
        return mean + self.scale * super().predict(X)
