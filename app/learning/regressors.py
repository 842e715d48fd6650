"""One output's regressor: its kernel, learnt from the target samples, and the weight-space
form of the fitted linear ones, which the fused predict reads.

With the ``linear`` kernel (``C · DotProduct + White``) each regressor is Bayesian linear
regression on its features; its noise is the restricted-maximum-likelihood estimate
``RSS / (n − p)`` on the target samples, and kernel and noise are scaled together by
``(t_{0.975, n−p} / 1.96)²`` so that ±1.96 std is the Student-t 95 % interval. Scaling
both leaves the mean unchanged. The ``rbf`` kernel (the paper's squared exponential)
learns its hyperparameters by maximum marginal likelihood. A taylor regressor that its
target samples determine is a GP on the residual of a least-squares fit
(:func:`residual_gp`, :mod:`app.learning.residual_gp`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.stats import t as student_t
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, DotProduct, Kernel, WhiteKernel

from app.domain.failure import Z95
from app.learning.residual_gp import ResidualGPR
from app.learning.served import LinearPlan
from app.learning.sklearn_state import rbf_kernel

__all__ = ["linear_plan", "regressor_kernel", "residual_gp"]

# Smallest noise variance (normalised units) a kernel-space Cholesky of ~30 points stays
# positive definite with in float64; it bounds the std below at ~1e-6 of the output
# spread. Also the noise while the target samples cannot estimate it (n ≤ p).
_NOISE_FLOOR = 1e-12
_UNDETERMINED_NOISE = 1e-8
_RESIDUAL_FLOOR_MM = 1e-12  # below FK rounding at arm scale (~1e-13 of ~1e3 mm)
# Residual degrees of freedom before a taylor regressor estimates its residual's scale
# (until then its std is the conservative float64 floor and it counts as undetermined).
# Measured on four studies (docs/benchmarks.md, "Studies"): at 8, 95 % coverage
# 0.904-0.939; at 10, 0.926-0.949, with 23-26 labels.
_RESIDUAL_DOF = 10


def residual_gp(
    features: str, kernel_name: str, X: NDArray[np.float64], y: NDArray[np.float64]
) -> tuple[ResidualGPR, bool] | None:
    """The taylor regressors' GP on the residual of a least-squares fit, once the target
    samples determine it (n > rank): see :mod:`app.learning.residual_gp`."""
    if features != "taylor" or kernel_name != "linear":
        return None
    design = np.column_stack([np.ones(len(X)), X])
    dof = len(X) - int(np.linalg.matrix_rank(design))
    if dof < _RESIDUAL_DOF:  # below, the residual's scale is a guess: keep the conservative floor
        return None
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    residual = y - design @ coef
    scale = max(float(np.sqrt(residual @ residual / dof)), _RESIDUAL_FLOOR_MM)
    kernel, known = regressor_kernel(kernel_name, X, residual / scale)
    gpr = ResidualGPR(kernel=kernel, mean_coef=np.asarray(coef, dtype=np.float64), scale=scale, alpha=0.0, optimizer=None)
    return gpr, known


def regressor_kernel(kernel_name: str, X: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[Kernel, bool]:
    """The kernel of one regressor, and whether the target samples determine it (n > rank)."""
    if kernel_name == "rbf":  # learns its noise by marginal likelihood
        return rbf_kernel(1.0, 1.0, 1e-4), True
    # Restricted maximum likelihood of the noise on the target samples, then the
    # Student-t correction folded into one scale of the whole kernel.
    design = np.column_stack([np.ones(len(X)), X])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    rank = int(np.linalg.matrix_rank(design))
    dof = len(X) - rank
    if dof >= 1:
        residual = y - design @ coef
        estimate = float(residual @ residual) / dof
        noise = max(estimate, _NOISE_FLOOR)
        inflate = (float(student_t.ppf(0.975, dof)) / Z95) ** 2
    else:
        noise, inflate = _UNDETERMINED_NOISE, 1.0
    kernel = ConstantKernel(inflate, "fixed") * DotProduct(1.0, "fixed") + WhiteKernel(noise * inflate, "fixed")
    return kernel, dof >= 1


def linear_plan(regressors: list[GaussianProcessRegressor], prior: str, n_steps: int) -> LinearPlan:
    """Weight-space form of each linear regressor: mean = ψ·w, var = ‖Rᵀψ‖² + noise."""
    w, r, noise, y_mean, y_std = [], [], [], [], []
    for gpr in regressors:
        params = gpr.kernel_.get_params()
        c, sigma0, white = params["k1__k1__constant_value"], params["k1__k2__sigma_0"], params["k2__noise_level"]
        psi = np.column_stack([np.full(len(gpr.X_train_), sigma0), gpr.X_train_])
        weights = c * psi.T @ gpr.alpha_
        mean_at, scale = float(np.ravel(gpr._y_train_mean)[0]), float(np.ravel(gpr._y_train_std)[0])
        if isinstance(gpr, ResidualGPR):  # its linear mean, in the GP's units: ψ = [σ0, x]
            coef = np.asarray(gpr.mean_coef, dtype=np.float64)
            weights = weights + np.concatenate([[coef[0] / sigma0], coef[1:]]) / gpr.scale
            scale *= gpr.scale
        w.append(weights)
        # Posterior covariance of the weights, c I − c² Ψᵀ K⁻¹ Ψ, through the Cholesky
        # factor sklearn fitted: the same arithmetic as its predict, done once.
        v = np.linalg.solve(gpr.L_, psi)  # L⁻¹ Ψ
        cov = c * np.eye(psi.shape[1]) - c * c * (v.T @ v)
        cov = (cov + cov.T) / 2
        vals, vecs = np.linalg.eigh(cov)
        r.append(vecs * np.sqrt(np.clip(vals, 0.0, None)))
        noise.append(0.0 if prior == "dh" else white)  # dh: the std of the true position
        y_mean.append(mean_at)
        y_std.append(scale)
    steps, p = n_steps, len(w[0])
    rr = np.array(r).reshape(steps, 3, p, p)  # Rᵀψ of axis a is row block a of r[t, a]ᵀ
    return LinearPlan(
        p=p,
        sigma0=float(regressors[0].kernel_.get_params()["k1__k2__sigma_0"]),
        w=np.ascontiguousarray(np.array(w).reshape(steps, 3, p)),
        r=np.ascontiguousarray(rr.transpose(0, 1, 3, 2).reshape(steps, 3 * p, p)),
        noise=np.array(noise).reshape(steps, 3, 1),
        y_mean=np.array(y_mean).reshape(steps, 3, 1),
        y_std=np.array(y_std).reshape(steps, 3, 1),
    )
