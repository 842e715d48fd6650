"""The ATGP surrogate: one Gaussian-process regressor per output, one fused predict.

For a study of T steps there are 3T outputs; output ``j = 3 t + k`` is coordinate ``k``
(x, y, z) at step ``t``. Input encodings:

``pca`` (the paper's)
    every regressor sees the same principal components of the robust-scaled T·C inputs.
``kinematic``, ``taylor``, ``linear``
    regressor ``(t, k)`` sees only step ``t``'s row of the inputs that can move it, and
    features of them; which inputs and which features is derived from the pool and the
    study's DH model (:mod:`app.learning.features`).

``prior``
    ``none``: the regressors learn the positions themselves (labels from the study's own
    FK: a surrogate of it). ``dh``: the study's DH model, the exact FK of the input
    matrix, is the prior mean and the regressors learn the discrepancy between it and the
    labels (measurements of a real arm); their white noise is then the measurement noise,
    and the predictive std is that of the true position, without it.

Far from the training data (:meth:`ATGPRegressor.out_of_domain`) nothing the regressors
learnt applies; :meth:`ATGPRegressor.fallback` gives the DH model's FK there, with a std
of twice the largest discrepancy the labels showed between the arm and that model
(``fallback_std_mm_``), never below 1e-6 mm.

``target``
    ``position_mm`` (the tool centre point's position, mm) or ``rotvec_deg`` (the rotation
    vector of its orientation from the nominal one, deg): what the 3T outputs are. A study
    with an orientation tolerance has a second estimator of the same kind, on the same
    chain and labelled trajectories, for ``rotvec_deg``: the position model's
    ``rotation_`` (:meth:`ATGPRegressor.fit_rotation`). Its state is that of any
    ``ATGPRegressor`` (the chain, ``structure_``, ``plan_``, ``fallback_std_mm_``, in the
    target's unit); ``predict_rotation`` and ``fallback_rotation`` read it.

With the ``linear`` kernel (``C · DotProduct + White``) each regressor is Bayesian linear
regression on its features; its noise is the restricted-maximum-likelihood estimate
``RSS / (n − p)`` on the target samples, and kernel and noise are scaled together by
``(t_{0.975, n−p} / 1.96)²`` so that ±1.96 std is the Student-t 95 % interval. Scaling
both leaves the mean unchanged. The ``rbf`` kernel (the paper's squared exponential)
learns its hyperparameters by maximum marginal likelihood.

The fused :meth:`ATGPRegressor.predict` computes the same numbers as calling the
regressors one by one (:func:`app.learning.reference.predict_one_by_one`), from the same
fitted state: for the linear kernel in weight space, feature-major on chunks of
:data:`FAST_CHUNK` trajectories (per step one (3, p) @ (p, k) product for the means and
one (3p, p) @ (p, k) product for the three ``Rᵀψ``, whose squared norms come from one
``einsum`` pass), otherwise by reusing one feature matrix across the regressors. Fitting,
compiling and predicting run BLAS single-threaded (:mod:`app.learning.blas`).

Fit, the weight-space plan it compiles and the predicts that read the plan are one
estimator: the plan is fitted state like the regressors (``_compile``), never an object
that a caller must keep consistent with them.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Literal, Self

import numpy as np
from numpy.typing import NDArray
from scipy.stats import t as student_t
from sklearn.base import BaseEstimator, clone
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, DotProduct, Kernel, WhiteKernel
from sklearn.utils.validation import check_is_fitted

from app.domain.failure import Z95
from app.domain.study import Study, Target
from app.learning.blas import single_threaded_blas
from app.learning.features import AngleSquares, derive_structure, flatten, study_rows
from app.learning.preprocessing import PreprocessingChain
from app.learning.residual_gp import ResidualGPR
from app.learning.served import CHUNK, FAST_CHUNK, LinearPlan, ServedSurrogate, chunks
from app.learning.sklearn_state import fitted_chain, kernel_gp, rbf_kernel, sklearn_chain, sklearn_gpr
from app.learning.source_domain import simplified_target
from app.learning.state import from_state, to_state

__all__ = ["ATGPRegressor", "Prepared"]

Features = Literal["pca", "kinematic", "taylor", "linear"]
Prior = Literal["none", "dh"]
KernelName = Literal["rbf", "linear"]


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
_FALLBACK_FACTOR = 2.0  # the fallback std: this times the largest discrepancy seen (mm)
_FALLBACK_FLOOR_MM = 1e-6


class ATGPRegressor(BaseEstimator):  # type: ignore[misc]
    """3T independent GP regressors over (n, T, C) DH matrices → (n, T, 3) positions.

    Parameters
    ----------
    chain : PreprocessingChain
        Usually fitted on the candidate pool before ``fit``; an unfitted one is cloned and
        fitted on the training inputs (the parameter itself is never changed).
    study : Study
        The problem: its DH model gives the structure of the kinematic and taylor features
        and the source domain's misfit.
    features : {"kinematic", "taylor", "linear", "pca"}
    kernel : {"linear", "rbf"}
    angle_squares : {"none", "largest", "all"}
        Second-order angle terms added to the kinematic features.
    n_restarts_optimizer : int
        For the rbf kernel's marginal-likelihood optimiser.
    weight_source : bool
        Give source samples the noise their labels carry (their measured misfit on the
        labelled target samples) instead of treating them as exact.
    random_state : int
    prior : {"none", "dh"}
        ``dh``: learn the discrepancy from the study's DH model (see the module docstring).
    target : {"position_mm", "rotvec_deg"}
        What the outputs are (see the module docstring).
    """

    def __init__(
        self,
        chain: PreprocessingChain | None = None,
        *,
        study: Study,
        features: Features = "kinematic",
        kernel: KernelName = "linear",
        angle_squares: AngleSquares = "none",
        n_restarts_optimizer: int = 0,
        weight_source: bool = True,
        random_state: int = 0,
        prior: Prior = "none",
        target: Target = "position_mm",
    ) -> None:
        self.chain = chain
        self.study = study
        self.features = features
        self.kernel = kernel
        self.angle_squares = angle_squares
        self.n_restarts_optimizer = n_restarts_optimizer
        self.weight_source = weight_source
        self.random_state = random_state
        self.prior = prior
        self.target = target

    @property
    def n_outputs(self) -> int:
        return 3 * self.study.n_steps

    # -- inputs -----------------------------------------------------------------------
    def regressor_inputs(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Regressor inputs, (n, T, p) per step for kinematic and taylor features, (n, 1, k) for PCA."""
        check_is_fitted(self, "chain_")
        if self.features == "pca":
            return np.asarray(self.chain_.transform(dh)[:, None, :])
        return self.structure_.row_features(study_rows(dh, self.study))

    @staticmethod
    def step_inputs(inputs: NDArray[np.float64], output: int) -> NDArray[np.float64]:
        """Output ``output``'s rows of :meth:`regressor_inputs` (PCA inputs are shared)."""
        return inputs[:, min(output // 3, inputs.shape[1] - 1), :]

    # -- fit --------------------------------------------------------------------------
    def fit(
        self,
        dh: NDArray[np.floating],
        position_mm: NDArray[np.floating],
        source_dh: NDArray[np.floating] | None = None,
        source_position_mm: NDArray[np.floating] | None = None,
    ) -> Self:
        """Fit the 3T regressors on target samples and, optionally, source samples.

        Parameters
        ----------
        dh : ndarray of shape (n, T, C)
        position_mm : ndarray of shape (n, T, 3)
        source_dh, source_position_mm : ndarrays of shape (m, T, C), (m, T, 3), optional
        """
        with single_threaded_blas():
            return self._fit(dh, position_mm, source_dh, source_position_mm)

    def _fit(
        self,
        dh: NDArray[np.floating],
        position_mm: NDArray[np.floating],
        source_dh: NDArray[np.floating] | None,
        source_position_mm: NDArray[np.floating] | None,
    ) -> Self:
        if self.features not in ("pca", "kinematic", "taylor", "linear"):
            raise ValueError(f"features must be pca, kinematic, taylor or linear, got {self.features!r}")
        if self.prior not in ("none", "dh"):
            raise ValueError(f"prior must be none or dh, got {self.prior!r}")
        chain = self.chain if self.chain is not None else PreprocessingChain()
        if not hasattr(chain, "scaler_"):
            chain = clone(chain).fit(dh)
        self.chain_ = chain
        if self.features != "pca":
            self.structure_ = derive_structure(self.features, chain, self.study, self.angle_squares, self.target)
        dh = np.asarray(dh, dtype=np.float64)
        self.rotation_: ATGPRegressor | None = None  # fit_rotation's, for these labels
        y_target = flatten(position_mm)
        n_target = len(dh)
        physics = flatten(self._exact(dh))
        discrepancy = np.abs(y_target - physics).reshape(n_target, -1, 3).max(axis=(0, 1), initial=0.0)
        self.fallback_std_mm_ = np.maximum(_FALLBACK_FACTOR * discrepancy, _FALLBACK_FLOOR_MM)
        if source_dh is not None and source_position_mm is not None and len(source_dh):
            all_dh = np.concatenate([dh, source_dh])
            y_all = np.concatenate([y_target, flatten(source_position_mm)])
            misfit = flatten(simplified_target(dh, study=self.study, target=self.target)) - y_target
            source_misfit = np.mean(misfit**2, axis=0)
        else:
            all_dh, y_all, source_misfit = dh, y_target, np.zeros(y_target.shape[1])
        if self.prior == "dh":  # learn what the DH model misses
            y_all = y_all - flatten(self._exact(all_dh))
        inputs = self.regressor_inputs(all_dh)
        self.n_target_labels_, self.n_source_ = n_target, len(all_dh) - n_target
        self.regressors_: list[GaussianProcessRegressor] = []
        self.fit_warnings_ = 0
        estimated: list[bool] = []  # per regressor: do the targets determine it?
        for j in range(y_all.shape[1]):
            X = self.step_inputs(inputs, j)
            y = y_all[:, j]
            residual = self._residual_gp(X[:n_target], y[:n_target])
            if residual is not None:  # determined by the targets: the source adds nothing
                (gpr, known), X, y = residual, X[:n_target], y[:n_target]
            else:
                scale = float(np.std(y)) or 1.0
                alpha = np.zeros(len(y))
                if self.weight_source:
                    alpha[n_target:] = source_misfit[j] / scale**2
                alpha[:n_target] = 1e-10 if self.kernel == "rbf" else 0.0
                kernel, known = self._kernel(X[:n_target], (y[:n_target] - np.mean(y)) / scale)
                # a taylor regressor's std is the float64 floor until its residual is estimable
                known = known and not (self.features == "taylor" and self.kernel == "linear")
                gpr = GaussianProcessRegressor(
                    kernel=kernel,
                    alpha=alpha if self.weight_source or self.kernel == "linear" else 1e-10,
                    normalize_y=True,
                    optimizer="fmin_l_bfgs_b" if self.kernel == "rbf" else None,
                    n_restarts_optimizer=self.n_restarts_optimizer,
                    random_state=self.random_state,
                )
            estimated.append(known)
            with warnings.catch_warnings(record=True) as caught:
                # The optimiser may stop at a hyperparameter bound; that is a fit, not a
                # failure: count it (fit_warnings_) instead of failing a warnings-as-errors run.
                warnings.simplefilter("always", ConvergenceWarning)
                self.regressors_.append(gpr.fit(X, y))
            for caught_warning in caught:  # anything else is not ours to swallow
                if issubclass(caught_warning.category, ConvergenceWarning):
                    self.fit_warnings_ += 1
                else:
                    warnings.warn_explicit(
                        caught_warning.message,
                        caught_warning.category,
                        caught_warning.filename,
                        caught_warning.lineno,
                    )
        self.determined_ = np.array(estimated, dtype=bool)
        self._compile()
        return self

    def _residual_gp(self, X: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[ResidualGPR, bool] | None:
        """The taylor regressors' GP on the residual of a least-squares fit, once the target
        samples determine it (n > rank): see :mod:`app.learning.residual_gp`."""
        if self.features != "taylor" or self.kernel != "linear":
            return None
        design = np.column_stack([np.ones(len(X)), X])
        dof = len(X) - int(np.linalg.matrix_rank(design))
        if dof < _RESIDUAL_DOF:  # below, the residual's scale is a guess: keep the conservative floor
            return None
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
        residual = y - design @ coef
        scale = max(float(np.sqrt(residual @ residual / dof)), _RESIDUAL_FLOOR_MM)
        kernel, known = self._kernel(X, residual / scale)
        gpr = ResidualGPR(kernel=kernel, mean_coef=np.asarray(coef, dtype=np.float64), scale=scale, alpha=0.0, optimizer=None)
        return gpr, known

    def _kernel(self, X: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[Kernel, bool]:
        """The kernel of one regressor, and whether the target samples determine it (n > rank)."""
        if self.kernel == "rbf":  # learns its noise by marginal likelihood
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

    @classmethod
    def from_parts(
        cls,
        params: dict[str, Any],
        chain: PreprocessingChain,
        regressors: list[GaussianProcessRegressor],
        *,
        study: Study,
        fallback_std_mm: Any = None,
        rotation: ATGPRegressor | None = None,
    ) -> ATGPRegressor:
        """Rebuild a fitted estimator from its saved chain and regressors (a bundle's
        artifacts), its fallback std (the manifest's; default the floor) and, for a study with
        an orientation tolerance, its rotation model (rebuilt the same way)."""
        n = 3 * study.n_steps
        if len(regressors) != n or not all(isinstance(g, GaussianProcessRegressor) for g in regressors):
            raise ValueError(f"expected {n} fitted GaussianProcessRegressor objects")
        model = cls(chain=chain, study=study, **params)
        model.chain_ = chain
        if model.features != "pca":
            model.structure_ = derive_structure(model.features, chain, study, model.angle_squares, model.target)
        model.regressors_ = list(regressors)
        fallback = np.full(3, _FALLBACK_FLOOR_MM) if fallback_std_mm is None else np.asarray(fallback_std_mm, float)
        if fallback.shape != (3,) or not np.all(np.isfinite(fallback)) or not np.all(fallback > 0):
            raise ValueError(f"fallback_std_mm must be 3 positive numbers, got {fallback_std_mm!r}")
        model.fallback_std_mm_ = fallback
        model.rotation_ = rotation
        with single_threaded_blas():
            model._compile()
        return model

    def fit_rotation(self, dh: NDArray[np.floating], rotvec_deg: NDArray[np.floating], features: Features) -> ATGPRegressor:
        """Fit :attr:`rotation_`, this model's settings with ``features`` for the study's
        rotation vectors (n, T, 3) of the same trajectories, and return it.

        No synthetic source: the rotation depends on the angles alone, whose few inputs the
        target labels determine sooner than the positions'.
        """
        params: dict[str, Any] = self.get_model_params() | {"features": features, "target": "rotvec_deg"}
        rotation = ATGPRegressor(chain=self.chain_, study=self.study, **params).fit(dh, rotvec_deg)
        self.rotation_ = rotation
        self._serve()
        return rotation

    def _rotation_model(self) -> ATGPRegressor:
        rotation: ATGPRegressor | None = getattr(self, "rotation_", None)
        if rotation is None:
            raise ValueError(f"study {self.study.name} has no orientation tolerance: the model predicts no rotation")
        return rotation

    def predict_rotation(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predictive mean and std of the rotation vectors, deg, each (n, T, 3)."""
        rotation = self._rotation_model()
        if len(dh) == 1:
            return rotation.predict_one(dh)
        mean_std: tuple[NDArray[np.float64], NDArray[np.float64]] = rotation.predict(dh, return_std=True)
        return mean_std

    def fallback_rotation(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The DH model's rotation vectors and the rotation model's fallback std (deg)."""
        return self._rotation_model().fallback(dh)

    def _exact(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """The DH model's value of the target: the study's exact FK (positions or rotation vectors)."""
        return self.study.target(self.target, dh)

    def get_model_params(self) -> dict[str, Any]:
        """The constructor parameters other than the chain and the study (what a manifest records)."""
        return {k: v for k, v in self.get_params(deep=False).items() if k not in ("chain", "study")}

    # -- fused prediction -------------------------------------------------------------
    def _compile(self) -> None:
        """The weight-space plan (linear kernel) and the arrays-only surrogate that predicts."""
        self.plan_: LinearPlan | None = None
        if self.kernel == "linear":
            self.plan_ = self._linear_plan()
        self._serve()

    def _serve(self) -> None:
        """The arrays-only surrogate of the fitted state (and of the rotation model's, when
        there is one): what predicts, and what a bundle holds."""
        rotation: ATGPRegressor | None = getattr(self, "rotation_", None)
        self.served_: ServedSurrogate = ServedSurrogate(
            study=self.study,
            features=self.features,
            kernel=self.kernel,
            prior=self.prior,
            chain=fitted_chain(self.chain_),
            structure=None if self.features == "pca" else self.structure_,
            plan=self.plan_,
            regressors=[kernel_gp(g) for g in self.regressors_],
            fallback_std_mm=self.fallback_std_mm_,
            target=self.target,
            rotation=None if rotation is None else rotation.served_,
        )

    def _linear_plan(self) -> LinearPlan:
        """Weight-space form of each linear regressor: mean = ψ·w, var = ‖Rᵀψ‖² + noise."""
        w, r, noise, y_mean, y_std = [], [], [], [], []
        for gpr in self.regressors_:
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
            noise.append(0.0 if self.prior == "dh" else white)  # dh: the std of the true position
            y_mean.append(mean_at)
            y_std.append(scale)
        steps, p = self.study.n_steps, len(w[0])
        rr = np.array(r).reshape(steps, 3, p, p)  # Rᵀψ of axis a is row block a of r[t, a]ᵀ
        return LinearPlan(
            p=p,
            sigma0=float(self.regressors_[0].kernel_.get_params()["k1__k2__sigma_0"]),
            w=np.ascontiguousarray(np.array(w).reshape(steps, 3, p)),
            r=np.ascontiguousarray(rr.transpose(0, 1, 3, 2).reshape(steps, 3 * p, p)),
            noise=np.array(noise).reshape(steps, 3, 1),
            y_mean=np.array(y_mean).reshape(steps, 3, 1),
            y_std=np.array(y_std).reshape(steps, 3, 1),
        )

    def predict(self, dh: NDArray[np.floating], return_std: bool = False) -> Any:
        """Predictive mean (and std) in mm, each of shape (n, T, 3)."""
        check_is_fitted(self, "regressors_")
        if self.plan_ is not None:
            return self.served_.predict(dh, return_std)
        dh = np.asarray(dh, dtype=np.float64)
        n = len(dh)
        mean = np.empty((n, self.study.n_steps, 3))
        std = np.empty_like(mean) if return_std else None
        with single_threaded_blas():
            for part in chunks(n, CHUNK):
                self._predict_inputs(self.regressor_inputs(dh[part]), mean[part], None if std is None else std[part])
                if self.prior == "dh":
                    mean[part] += self._exact(dh[part])
        return (mean, std) if return_std else mean

    def fallback(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The DH model's positions (n, T, 3) and the fallback std, for trajectories out of domain."""
        check_is_fitted(self, "fallback_std_mm_")
        return self.served_.fallback(dh)

    def predict_one(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``predict(dh, return_std=True)`` for one trajectory (dh of shape (1, T, C)), the
        same numbers at a fraction of the cost (:meth:`ServedSurrogate.predict_one`)."""
        if self.plan_ is None:
            mean_std: tuple[NDArray[np.float64], NDArray[np.float64]] = self.predict(dh, return_std=True)
            return mean_std
        return self.served_.predict_one(dh)

    def _predict_inputs(
        self, inputs: NDArray[np.float64], mean: NDArray[np.float64], std: NDArray[np.float64] | None
    ) -> None:
        """Each regressor's own predict on the shared inputs (the non-linear kernels)."""
        for j, gpr in enumerate(self.regressors_):
            X = self.step_inputs(inputs, j)
            if std is not None:
                mean[:, j // 3, j % 3], std[:, j // 3, j % 3] = gpr.predict(X, return_std=True)
            else:
                mean[:, j // 3, j % 3] = gpr.predict(X)

    def design(self, dh: NDArray[np.floating], steps: slice | None = None) -> NDArray[np.float64]:
        """Feature-major designs Ψᵀ = [σ0; features]: (S, p, k) of the ``steps`` (default all
        T), or (1, p, k) for PCA."""
        return self.served_.design(dh, steps)

    def predict_design(
        self,
        psi: NDArray[np.float64],
        mean: NDArray[np.float64] | None,
        std: NDArray[np.float64] | None,
        first: int = 0,
    ) -> None:
        """Weight-space mean and/or std of k trajectories from their designs (S, p, k) of
        steps ``first`` … ``first + S − 1``, into the (k, T, 3) views ``mean`` and ``std``
        (either may be None: not computed)."""
        self.served_.predict_design(psi, mean, std, first)

    def out_of_domain(self, dh: NDArray[np.floating]) -> NDArray[np.bool_]:
        """True per trajectory where any input lies outside the training domain
        (:meth:`ServedSurrogate.out_of_domain`)."""
        check_is_fitted(self, "regressors_")
        return self.served_.out_of_domain(dh)

    # -- the bundle's state -----------------------------------------------------------
    def to_state(self) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
        """The fitted state as JSON and arrays (:mod:`app.learning.state`): a bundle's
        ``surrogate.json`` and ``surrogate.npz``."""
        check_is_fitted(self, "served_")
        return to_state(self.served_)

    @classmethod
    def from_state(
        cls,
        params: dict[str, Any],
        doc: dict[str, Any],
        arrays: dict[str, NDArray[Any]],
        study: Study,
        fallback_std_mm: Any,
    ) -> ATGPRegressor:
        """The fitted estimator, scikit-learn objects and all, that a state describes: what
        ``atgp export --sklearn`` writes. Its predictions are the state's, bit for bit (it
        predicts through the same :class:`ServedSurrogate`, and the rbf kernel's through
        scikit-learn's regressors rebuilt from the same arrays)."""
        served = from_state(doc, arrays, study, fallback_std_mm)
        return cls._from_served(params, served, sklearn_chain(served.chain, study))

    @classmethod
    def _from_served(cls, params: dict[str, Any], served: ServedSurrogate, chain: PreprocessingChain) -> ATGPRegressor:
        """The estimator of ``served`` with ``params``, and its rotation model on the same chain."""
        model = cls(chain=chain, study=served.study, **params)
        kinds = (model.features, model.kernel, model.prior, model.target)
        if kinds != (served.features, served.kernel, served.prior, served.target):
            raise ValueError("the manifest's model parameters are not those of the state")
        model.chain_ = chain
        if served.structure is not None:
            model.structure_ = served.structure
        assert served.regressors is not None
        model.regressors_ = [sklearn_gpr(gp) for gp in served.regressors]
        model.fallback_std_mm_ = served.fallback_std_mm
        model.rotation_ = None
        if served.rotation is not None:  # as fit_rotation made it: these settings, its features and target
            rotation = params | {"features": served.rotation.features, "target": served.rotation.target}
            model.rotation_ = cls._from_served(rotation, served.rotation, chain)
        model.plan_, model.served_ = served.plan, served
        return model

    # -- reusable inputs (the active loop scores one fixed pool with a model per iteration) ----
    def prepare(self, dh: NDArray[np.floating]) -> Prepared:
        """What :meth:`predict` builds from ``dh`` before its products, chunk by chunk.

        Valid for any model fitted with the same chain, study and feature settings.
        """
        check_is_fitted(self, "regressors_")
        dh = np.asarray(dh, dtype=np.float64)
        linear = self.plan_ is not None
        parts = list(chunks(len(dh), FAST_CHUNK if linear else CHUNK))
        with single_threaded_blas():
            built = [self.design(dh[part]) if linear else self.regressor_inputs(dh[part]) for part in parts]
        prior = [self._exact(dh[part]) for part in parts] if self.prior == "dh" else None
        return Prepared(self._input_key(), len(dh), parts, built, prior)

    def predict_prepared(
        self, prepared: Prepared, mean: bool = True, std: bool = True
    ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
        """Mean and/or std of prepared inputs, as :meth:`predict` would return them."""
        if prepared.key != self._input_key():
            raise ValueError("inputs were prepared for a model with another chain or other features")
        linear = self.plan_ is not None
        shape = (prepared.n, self.study.n_steps, 3)
        out_mean = np.empty(shape) if mean or not linear else None
        out_std = np.empty(shape) if std else None
        with single_threaded_blas():
            for part, chunk in zip(prepared.parts, prepared.chunks, strict=True):
                s = None if out_std is None else out_std[part]
                if linear:
                    self.predict_design(chunk, None if out_mean is None else out_mean[part], s)
                else:
                    assert out_mean is not None
                    self._predict_inputs(chunk, out_mean[part], s)
        if out_mean is not None and prepared.prior_mm is not None:
            for part, prior in zip(prepared.parts, prepared.prior_mm, strict=True):
                out_mean[part] += prior
        return (out_mean if mean else None), out_std

    # -- what one more label would change (the active loop's stop rule for measured labels) ----
    def noise_std_mm(self) -> NDArray[np.float64]:
        """The labels' noise each linear regressor learnt, (T, 3) mm: its restricted-maximum-
        likelihood estimate ``sqrt(RSS / (n − p))``, without the Student-t scale. With
        ``prior="dh"`` this is the measurement noise (the tracker's, and any misfit of the
        features)."""
        plan, label_noise = self._fitted_plan()
        return np.asarray(np.sqrt(label_noise[:, :, 1]) * plan.y_std[:, :, 0])

    def one_more_label(self, prepared: Prepared, at: int) -> NDArray[np.float64]:
        """The std (n, T, 3) mm of the change in each prepared trajectory's mean that labelling
        prepared trajectory ``at`` would bring, known before its label is.

        Each regressor is Bayesian linear regression: a label ``y*`` at ``x*`` moves the mean at
        ``x`` by ``cov(x, x*) / var(y*) · (y* − mean(x*))``, and under the model ``y* − mean(x*)``
        is normal with variance ``var(y*)``, the posterior variance at ``x*`` plus the label's
        noise; so the move is normal with std ``|cov(x, x*)| / sqrt(var(y*))``. A label costs
        little change where its noise dominates ``var(y*)``, much where the weights are unknown.
        """
        plan, label_noise = self._fitted_plan()
        if prepared.key != self._input_key():
            raise ValueError("inputs were prepared for a model with another chain or other features")
        if not 0 <= at < prepared.n:
            raise IndexError(f"trajectory {at} of {prepared.n} prepared")
        part = next(i for i, s in enumerate(prepared.parts) if s.start <= at < s.stop)
        star = prepared.chunks[part][:, :, at - prepared.parts[part].start]  # (S, p)
        out = np.empty((prepared.n, self.study.n_steps, 3))
        with single_threaded_blas():
            for t in range(self.study.n_steps):
                s = min(t, star.shape[0] - 1)  # PCA designs are shared by every step
                proj_star = (plan.r[t] @ star[s]).reshape(3, plan.p)  # Rᵀψ* per axis
                var_label = np.einsum("aj,aj->a", proj_star, proj_star) + label_noise[t, :, 0]
                gain = plan.y_std[t, :, 0] / np.sqrt(var_label)
                for chunk_part, chunk in zip(prepared.parts, prepared.chunks, strict=True):
                    proj = (plan.r[t] @ chunk[s]).reshape(3, plan.p, -1)
                    cross = np.einsum("ajk,aj->ak", proj, proj_star)  # cov(x, x*) per axis, normalised
                    out[chunk_part, t, :] = (np.abs(cross) * gain[:, None]).T
        return out

    def _fitted_plan(self) -> tuple[LinearPlan, NDArray[np.float64]]:
        """The weight-space plan and each regressor's label noise variance (T, 3, 2): the white
        kernel's level, with and without the Student-t scale (the constant kernel's)."""
        check_is_fitted(self, "regressors_")
        if self.plan_ is None:
            raise ValueError(f"the {self.kernel} kernel has no weight-space form; the linear one has")
        params = [gpr.kernel_.get_params() for gpr in self.regressors_]
        white = np.array([p["k2__noise_level"] for p in params])
        scale = np.array([p["k1__k1__constant_value"] for p in params])
        return self.plan_, np.stack([white, white / scale], axis=-1).reshape(self.study.n_steps, 3, 2)

    def _input_key(self) -> tuple[int, int, str, str, str, str, bool]:
        return (id(self.chain_), id(self.study), self.features, self.angle_squares, self.prior, self.target,
                self.plan_ is not None)  # fmt: skip


@dataclass(frozen=True)
class Prepared:
    """Inputs of a fixed set of trajectories, built once (:meth:`ATGPRegressor.prepare`)."""

    key: tuple[int, int, str, str, str, str, bool]
    n: int
    parts: list[slice]
    chunks: list[NDArray[np.float64]]
    prior_mm: list[NDArray[np.float64]] | None = None  # prior dh: the DH model's positions per part
