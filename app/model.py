"""The 30-output ATGP surrogate: one Gaussian-process regressor per output, one fused predict.

Output ``j = 3 t + k`` is coordinate ``k`` (x, y, z) at step ``t``. Two input encodings:

``pca`` (the paper's)
    every regressor sees the same principal components of the robust-scaled 150 inputs.
``kinematic`` (the default)
    regressor ``(t, k)`` sees only what can move step ``t``: the six uncertain lengths and
    that step's theta1 and theta5, robust-scaled, plus their angle × length products. The
    UR5's FK is exactly affine in the lengths at fixed angles, and the angles move by
    ±0.03 deg, so this basis leaves only second-order angle terms unexplained: theta1²
    (a rotation about the base at ~600 mm radius, up to 1e-4 mm), theta1·theta5 (2.5e-5)
    and theta5² (1.2e-5). ``angle_squares="theta1"`` adds the largest; adding all three
    leaves ~1e-9 mm, below what a kernel-space GP resolves in float64 (see _NOISE_FLOOR).

With the ``linear`` kernel (``C · DotProduct + White``) each regressor is Bayesian linear
regression on its features; its noise is the restricted-maximum-likelihood estimate
``RSS / (n − p)`` on the target samples, and kernel and noise are scaled together by
``(t_{0.975, n−p} / 1.96)²`` so that ±1.96 std is the Student-t 95 % interval. Scaling
both leaves the mean unchanged. The ``rbf`` kernel (the paper's squared exponential)
learns its hyperparameters by maximum marginal likelihood.

The fused :meth:`ATGPRegressor.predict` computes the same numbers as calling the 30
regressors one by one, from the same fitted state: for the linear kernel in weight space
(one matrix product per step for all three axes), otherwise by reusing one feature matrix
across the regressors.
"""

from __future__ import annotations

import warnings
from typing import Any, Literal, Self

import numpy as np
from numpy.typing import NDArray
from scipy.stats import t as student_t
from sklearn.base import BaseEstimator
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, DotProduct, Kernel, WhiteKernel
from sklearn.utils.validation import check_is_fitted

from app.kinematics import COLUMNS, N_COLUMNS, N_STEPS
from app.preprocessing import PreprocessingChain, flatten
from app.source_domain import simplified_forward_kinematics

__all__ = ["ATGPRegressor", "kinematic_features"]

Features = Literal["pca", "kinematic"]
KernelName = Literal["rbf", "linear"]
AngleSquares = Literal["none", "theta1", "all"]

_LENGTHS = [COLUMNS.index(c) for c in ("a2", "a3", "d1", "d4", "d5", "d6")]
_ANGLES = [COLUMNS.index(c) for c in ("theta1", "theta5")]
_Z975 = 1.959963984540054
_CHUNK = 16384
# Smallest noise variance (normalised units) a kernel-space Cholesky of ~30 points stays
# positive definite with in float64; it bounds the std below at ~1e-6 of the output spread.
_NOISE_FLOOR = 1e-12
# Out of domain: a varying input further than this many IQRs from the training median
# (≈ 8.9 standard deviations of a Gaussian length, 6 half-widths of a uniform angle), or a
# parameter that was constant in training moved by more than _FIXED_ATOL (deg or mm).
_DOMAIN_IQRS = 6.0
_FIXED_ATOL = 1e-6


def kinematic_features(scaled: NDArray[np.float64], angle_squares: AngleSquares = "none") -> NDArray[np.float64]:
    """Per-step kinematic features from robust-scaled inputs (n, 150) → (n, 10, p).

    p = 8 inputs + 12 angle × length products, plus theta1² ("theta1") or theta1², theta5²
    and theta1·theta5 ("all").
    """
    x = scaled.reshape(len(scaled), N_STEPS, N_COLUMNS)
    lengths, angles = x[..., _LENGTHS], x[..., _ANGLES]
    parts = [lengths, angles, (lengths[..., :, None] * angles[..., None, :]).reshape(*x.shape[:2], -1)]
    a, b = angles[..., 0], angles[..., 1]
    if angle_squares == "theta1":
        parts.append((a * a)[..., None])
    elif angle_squares == "all":
        parts.append(np.stack([a * a, b * b, a * b], axis=-1))
    return np.concatenate(parts, axis=-1)


class ATGPRegressor(BaseEstimator):  # type: ignore[misc]
    """Thirty independent GP regressors over (n, 10, 15) DH matrices → (n, 10, 3) positions.

    Parameters
    ----------
    chain : PreprocessingChain
        Fitted on the candidate pool before ``fit`` (it is refitted on the training inputs
        when it is not fitted yet).
    features : {"kinematic", "pca"}
    kernel : {"linear", "rbf"}
    angle_squares : {"none", "theta1", "all"}
        Second-order angle terms added to the kinematic features.
    n_restarts_optimizer : int
        For the rbf kernel's marginal-likelihood optimiser.
    weight_source : bool
        Give source samples the noise their labels carry (their measured misfit on the
        labelled target samples) instead of treating them as exact.
    noise_floor : float
        Noise variance (normalised units) used while the target samples cannot estimate it.
    """

    def __init__(
        self,
        chain: PreprocessingChain | None = None,
        features: Features = "kinematic",
        kernel: KernelName = "linear",
        angle_squares: AngleSquares = "none",
        n_restarts_optimizer: int = 0,
        weight_source: bool = True,
        noise_floor: float = 1e-8,
        random_state: int = 0,
    ) -> None:
        self.chain = chain
        self.features = features
        self.kernel = kernel
        self.angle_squares = angle_squares
        self.n_restarts_optimizer = n_restarts_optimizer
        self.weight_source = weight_source
        self.noise_floor = noise_floor
        self.random_state = random_state

    # -- inputs -----------------------------------------------------------------------
    def _inputs(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Regressor inputs, (n, 10, p) for kinematic features, (n, 1, k) for PCA."""
        assert self.chain_ is not None
        if self.features == "pca":
            return self.chain_.transform(dh)[:, None, :]
        return kinematic_features(self.chain_.scale(dh), self.angle_squares)

    def _step_inputs(self, inputs: NDArray[np.float64], output: int) -> NDArray[np.float64]:
        return inputs[:, min(output // 3, inputs.shape[1] - 1), :]

    # -- fit --------------------------------------------------------------------------
    def fit(
        self,
        dh: NDArray[np.floating],
        position_mm: NDArray[np.floating],
        source_dh: NDArray[np.floating] | None = None,
        source_position_mm: NDArray[np.floating] | None = None,
    ) -> Self:
        """Fit the 30 regressors on target samples and, optionally, source samples.

        Parameters
        ----------
        dh : ndarray of shape (n, 10, 15)
        position_mm : ndarray of shape (n, 10, 3)
        source_dh, source_position_mm : ndarrays of shape (m, 10, 15), (m, 10, 3), optional
        """
        chain = self.chain if self.chain is not None else PreprocessingChain()
        if not hasattr(chain, "scaler_"):
            chain.fit(dh)
        self.chain_ = chain
        dh = np.asarray(dh, dtype=np.float64)
        y_target = flatten(position_mm)
        n_target = len(dh)
        if source_dh is not None and source_position_mm is not None and len(source_dh):
            all_dh = np.concatenate([dh, source_dh])
            y_all = np.concatenate([y_target, flatten(source_position_mm)])
            source_misfit = np.mean((flatten(simplified_forward_kinematics(dh)) - y_target) ** 2, axis=0)
        else:
            all_dh, y_all, source_misfit = dh, y_target, np.zeros(y_target.shape[1])
        inputs = self._inputs(all_dh)
        self.n_target_, self.n_source_ = n_target, len(all_dh) - n_target
        self.regressors_: list[GaussianProcessRegressor] = []
        self.fit_warnings_ = 0
        for j in range(y_all.shape[1]):
            X = self._step_inputs(inputs, j)
            y = y_all[:, j]
            scale = float(np.std(y)) or 1.0
            alpha = np.zeros(len(y))
            if self.weight_source:
                alpha[n_target:] = source_misfit[j] / scale**2
            alpha[:n_target] = 1e-10 if self.kernel == "rbf" else 0.0
            gpr = GaussianProcessRegressor(
                kernel=self._kernel(X[:n_target], (y[:n_target] - np.mean(y)) / scale),
                alpha=alpha if self.weight_source or self.kernel == "linear" else 1e-10,
                normalize_y=True,
                optimizer="fmin_l_bfgs_b" if self.kernel == "rbf" else None,
                n_restarts_optimizer=self.n_restarts_optimizer,
                random_state=self.random_state,
            )
            with warnings.catch_warnings(record=True) as caught:
                # The optimiser may stop at a hyperparameter bound; that is a fit, not a
                # failure: count it (fit_warnings_) instead of failing a warnings-as-errors run.
                warnings.simplefilter("always", ConvergenceWarning)
                self.regressors_.append(gpr.fit(X, y))
            self.fit_warnings_ += sum(issubclass(w.category, ConvergenceWarning) for w in caught)
        self._compile()
        return self

    def _kernel(self, X: NDArray[np.float64], y: NDArray[np.float64]) -> Kernel:
        if self.kernel == "rbf":
            return ConstantKernel(1.0, (1e-3, 1e5)) * RBF(1.0, (1e-2, 1e4)) + WhiteKernel(1e-4, (1e-10, 1.0))
        # Restricted maximum likelihood of the noise on the target samples, then the
        # Student-t correction folded into one scale of the whole kernel.
        design = np.column_stack([np.ones(len(X)), X])
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
        rank = int(np.linalg.matrix_rank(design))
        dof = len(X) - rank
        if dof >= 1:
            residual = y - design @ coef
            noise = max(float(residual @ residual) / dof, _NOISE_FLOOR)
            inflate = (float(student_t.ppf(0.975, dof)) / _Z975) ** 2
        else:
            noise, inflate = self.noise_floor, 1.0
        return ConstantKernel(inflate, "fixed") * DotProduct(1.0, "fixed") + WhiteKernel(noise * inflate, "fixed")

    @classmethod
    def from_parts(
        cls, params: dict[str, Any], chain: PreprocessingChain, regressors: list[GaussianProcessRegressor]
    ) -> ATGPRegressor:
        """Rebuild a fitted estimator from its saved chain and regressors (a bundle's artifacts)."""
        if len(regressors) != N_STEPS * 3 or not all(isinstance(g, GaussianProcessRegressor) for g in regressors):
            raise ValueError(f"expected {N_STEPS * 3} fitted GaussianProcessRegressor objects")
        model = cls(chain=chain, **params)
        model.chain_ = chain
        model.regressors_ = list(regressors)
        model._compile()
        return model

    def get_model_params(self) -> dict[str, Any]:
        """The constructor parameters other than the chain (what a manifest records)."""
        return {k: v for k, v in self.get_params(deep=False).items() if k != "chain"}

    # -- fused prediction -------------------------------------------------------------
    def _compile(self) -> None:
        """Weight-space form of each linear regressor: mean = ψ·w, var = ‖Rᵀψ‖² + noise."""
        if self.kernel != "linear":
            self.weights_ = None
            return
        w, r, noise, y_mean, y_std = [], [], [], [], []
        for gpr in self.regressors_:
            params = gpr.kernel_.get_params()
            c, sigma0, white = params["k1__k1__constant_value"], params["k1__k2__sigma_0"], params["k2__noise_level"]
            psi = np.column_stack([np.full(len(gpr.X_train_), sigma0), gpr.X_train_])
            w.append(c * psi.T @ gpr.alpha_)
            # Posterior covariance of the weights, c I − c² Ψᵀ K⁻¹ Ψ, through the Cholesky
            # factor sklearn fitted: the same arithmetic as its predict, done once.
            v = np.linalg.solve(gpr.L_, psi)  # L⁻¹ Ψ
            cov = c * np.eye(psi.shape[1]) - c * c * (v.T @ v)
            cov = (cov + cov.T) / 2
            vals, vecs = np.linalg.eigh(cov)
            r.append(vecs * np.sqrt(np.clip(vals, 0.0, None)))
            noise.append(white)
            y_mean.append(float(gpr._y_train_mean))
            y_std.append(float(gpr._y_train_std))
        self.weights_ = {
            "sigma0": float(self.regressors_[0].kernel_.get_params()["k1__k2__sigma_0"]),
            "w": np.array(w).reshape(N_STEPS, 3, -1),
            "r": np.array(r).reshape(N_STEPS, 3, *r[0].shape),
            "noise": np.array(noise).reshape(N_STEPS, 3),
            "y_mean": np.array(y_mean).reshape(N_STEPS, 3),
            "y_std": np.array(y_std).reshape(N_STEPS, 3),
        }

    def predict(self, dh: NDArray[np.floating], return_std: bool = False) -> Any:
        """Predictive mean (and std) in mm, each of shape (n, 10, 3)."""
        check_is_fitted(self, "regressors_")
        dh = np.asarray(dh, dtype=np.float64)
        n = len(dh)
        mean = np.empty((n, N_STEPS, 3))
        std = np.empty((n, N_STEPS, 3))
        for start in range(0, n, _CHUNK):
            part = slice(start, min(start + _CHUNK, n))
            inputs = self._inputs(dh[part])
            if self.weights_ is not None:
                self._predict_linear(inputs, mean[part], std[part])
            else:
                for j, gpr in enumerate(self.regressors_):
                    X = self._step_inputs(inputs, j)
                    if return_std:
                        mean[part, j // 3, j % 3], std[part, j // 3, j % 3] = gpr.predict(X, return_std=True)
                    else:
                        mean[part, j // 3, j % 3] = gpr.predict(X)
        return (mean, std) if return_std else mean

    def _predict_linear(self, inputs: NDArray[np.float64], mean: NDArray[np.float64], std: NDArray[np.float64]) -> None:
        wt = self.weights_
        assert wt is not None
        psi = np.concatenate([np.full((*inputs.shape[:2], 1), wt["sigma0"]), inputs], axis=-1)
        for t in range(N_STEPS):
            step = psi[:, min(t, psi.shape[1] - 1)]  # PCA inputs are shared by every step
            mean[:, t] = step @ wt["w"][t].T * wt["y_std"][t] + wt["y_mean"][t]
            proj = step @ wt["r"][t].transpose(1, 0, 2).reshape(psi.shape[-1], -1)
            var = np.square(proj).reshape(len(psi), 3, -1).sum(axis=-1) + wt["noise"][t]
            std[:, t] = np.sqrt(var) * wt["y_std"][t]

    def predict_one_by_one(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The reference: each scikit-learn regressor's own ``predict(return_std=True)``."""
        check_is_fitted(self, "regressors_")
        inputs = self._inputs(np.asarray(dh, dtype=np.float64))
        mean = np.empty((len(inputs), N_STEPS, 3))
        std = np.empty_like(mean)
        for j, gpr in enumerate(self.regressors_):
            mean[:, j // 3, j % 3], std[:, j // 3, j % 3] = gpr.predict(self._step_inputs(inputs, j), return_std=True)
        return mean, std

    # -- domain -----------------------------------------------------------------------
    def out_of_domain(self, dh: NDArray[np.floating]) -> NDArray[np.bool_]:
        """True per trajectory where any input lies outside the training domain.

        A parameter that varied in the candidate pool is out of domain beyond 6 IQRs from
        its median; one that was constant (the fixed joints and twists) beyond 1e-6 of it.
        """
        check_is_fitted(self, "regressors_")
        assert self.chain_ is not None
        scaler = self.chain_.scaler_
        X = flatten(dh)
        varying = self.chain_.input_filter_.mad_ > 0
        far = np.where(varying, np.abs(X - scaler.center_) > _DOMAIN_IQRS * scaler.scale_, np.abs(X - scaler.center_) > _FIXED_ATOL)
        return np.asarray(far.any(axis=1))
