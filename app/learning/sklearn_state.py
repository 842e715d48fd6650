"""The trainer's scikit-learn objects to and from the arrays of a served surrogate.

:class:`~app.learning.model.ATGPRegressor` fits scikit-learn regressors and a
preprocessing chain; a bundle holds their numbers (:mod:`app.learning.served`). These turn
one into the other, so that the trainer's estimator predicts through the arrays and
``atgp export --sklearn`` rebuilds the estimator from them without refitting.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.base import clone
from sklearn.decomposition import PCA
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, DotProduct, Kernel, WhiteKernel

from app.domain.study import Study
from app.learning.preprocessing import ModifiedZScoreFilter, PreprocessingChain, RobustScaler
from app.learning.residual_gp import ResidualGPR
from app.learning.served import FittedChain, KernelGP

__all__ = ["fitted_chain", "kernel_gp", "linear_kernel", "rbf_kernel", "sklearn_chain", "sklearn_gpr"]


def rbf_kernel(constant: float, length_scale: Any, noise: float) -> Kernel:
    """The rbf regressors' kernel (``constant · RBF + white``) with its optimiser's bounds."""
    return ConstantKernel(constant, (1e-3, 1e5)) * RBF(length_scale, (1e-2, 1e4)) + WhiteKernel(noise, (1e-10, 1.0))


def linear_kernel(constant: float, sigma0: float, noise: float) -> Kernel:
    return ConstantKernel(constant, "fixed") * DotProduct(sigma0, "fixed") + WhiteKernel(noise, "fixed")


def fitted_chain(chain: PreprocessingChain) -> FittedChain:
    out = chain.output_filter_
    return FittedChain(
        input_median=chain.input_filter_.median_,
        input_mad=chain.input_filter_.mad_,
        output_median=None if out is None else out.median_,
        output_mad=None if out is None else out.mad_,
        center=chain.scaler_.center_,
        scale=chain.scaler_.scale_,
        components=chain.pca_.components_,
        mean=chain.pca_.mean_,
        explained_variance=chain.pca_.explained_variance_,
        whiten=bool(chain.pca_.whiten),
        cumulative_variance=np.asarray(chain.cumulative_variance_, dtype=np.float64),
        pca_min=chain.pca_min_,
        pca_max=chain.pca_max_,
        z_threshold=float(chain.z_threshold),
        variance_share=float(chain.variance_share),
        n_fitted=int(chain.n_fitted_),
        n_removed=int(chain.n_removed_),
    )


def sklearn_chain(fitted: FittedChain, study: Study) -> PreprocessingChain:
    """A fitted :class:`PreprocessingChain` holding ``fitted``'s numbers."""
    chain = PreprocessingChain(fitted.z_threshold, fitted.variance_share)
    chain.input_shape_ = (study.n_steps, study.n_columns)
    chain.input_filter_ = ModifiedZScoreFilter(fitted.z_threshold)
    chain.input_filter_.median_, chain.input_filter_.mad_ = fitted.input_median, fitted.input_mad
    chain.output_filter_ = None
    if fitted.output_median is not None and fitted.output_mad is not None:
        out = ModifiedZScoreFilter(fitted.z_threshold)
        out.median_, out.mad_ = fitted.output_median, fitted.output_mad
        chain.output_filter_ = out
    chain.n_fitted_, chain.n_removed_ = fitted.n_fitted, fitted.n_removed
    chain.scaler_ = RobustScaler()
    chain.scaler_.center_, chain.scaler_.scale_ = fitted.center, fitted.scale
    pca = PCA(n_components=fitted.n_components, svd_solver="full", whiten=fitted.whiten)
    pca.components_, pca.mean_, pca.explained_variance_ = fitted.components, fitted.mean, fitted.explained_variance
    pca.n_components_, pca.n_features_in_ = fitted.n_components, fitted.components.shape[1]
    chain.pca_, chain.n_components_ = pca, fitted.n_components
    chain.cumulative_variance_ = fitted.cumulative_variance
    chain.pca_min_, chain.pca_max_ = fitted.pca_min, fitted.pca_max
    return chain


def kernel_gp(gpr: GaussianProcessRegressor) -> KernelGP:
    params = gpr.kernel_.get_params()
    rbf = "k1__k2__length_scale" in params
    residual = isinstance(gpr, ResidualGPR)
    return KernelGP(
        kernel="rbf" if rbf else "linear",
        x_train=gpr.X_train_,
        alpha=gpr.alpha_,
        chol=gpr.L_,
        y_train=gpr.y_train_,
        noise_alpha=np.asarray(gpr.alpha, dtype=np.float64),
        constant=float(params["k1__k1__constant_value"]),
        length_scale=np.asarray(params["k1__k2__length_scale"] if rbf else 0.0, dtype=np.float64),
        sigma0=0.0 if rbf else float(params["k1__k2__sigma_0"]),
        noise=float(params["k2__noise_level"]),
        y_mean=float(np.ravel(gpr._y_train_mean)[0]),
        y_std=float(np.ravel(gpr._y_train_std)[0]),
        mean_coef=np.asarray(gpr.mean_coef, dtype=np.float64) if residual else None,
        residual_scale=float(gpr.scale) if residual else 1.0,
    )


def sklearn_gpr(gp: KernelGP) -> GaussianProcessRegressor:
    """A fitted regressor holding ``gp``'s numbers, as :meth:`ATGPRegressor.fit` leaves it."""
    if gp.kernel == "rbf":
        kernel, fitted = rbf_kernel(1.0, 1.0, 1e-4), rbf_kernel(gp.constant, gp.length_scale.tolist(), gp.noise)
    else:
        kernel = fitted = linear_kernel(gp.constant, gp.sigma0, gp.noise)
    alpha = gp.noise_alpha if gp.noise_alpha.ndim else float(gp.noise_alpha)
    optimizer = "fmin_l_bfgs_b" if gp.kernel == "rbf" else None
    gpr: GaussianProcessRegressor
    if gp.mean_coef is not None:
        gpr = ResidualGPR(kernel=kernel, mean_coef=gp.mean_coef, scale=gp.residual_scale, alpha=alpha, optimizer=optimizer)
        gpr._y_train_mean, gpr._y_train_std = np.zeros(1), np.ones(1)
    else:
        gpr = GaussianProcessRegressor(kernel=kernel, alpha=alpha, normalize_y=True, optimizer=optimizer)
        gpr._y_train_mean, gpr._y_train_std = np.float64(gp.y_mean), np.float64(gp.y_std)
    gpr.kernel_ = clone(fitted)
    gpr.X_train_, gpr.y_train_, gpr.alpha_, gpr.L_ = gp.x_train, gp.y_train, gp.alpha, gp.chol
    gpr.n_features_in_ = gp.x_train.shape[1]
    return gpr
