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

Each regressor's kernel (the ``linear`` one: Bayesian linear regression with a Student-t
scale; the ``rbf`` one, the paper's) and the weight-space form of the linear ones are
:mod:`app.learning.regressors`'.

The fused :meth:`ATGPRegressor.predict` computes the same numbers as calling the
regressors one by one (:func:`app.learning.reference.predict_one_by_one`), from the same
fitted state: for the linear kernel in weight space, feature-major on chunks of
:data:`app.learning.served.FAST_CHUNK` trajectories (per step one (3, p) @ (p, k) product
for the means and one (3p, p) @ (p, k) product for the three ``Rᵀψ``, whose squared norms
come from one ``einsum`` pass), otherwise by reusing one feature matrix across the
regressors. Fitting, compiling and predicting run BLAS single-threaded (:mod:`app.learning.blas`).

Fit, the weight-space plan it compiles and the predicts that read the plan are one
estimator: the plan is fitted state like the regressors (:meth:`ATGPRegressor.compile_plan`),
never an object that a caller must keep consistent with them. An estimator rebuilt from a
bundle is :mod:`app.learning.rebuild`'s; the active loop's inputs, built once for a pool,
are :mod:`app.learning.prepared`'s.
"""

from __future__ import annotations

import warnings
from typing import Any, Literal, Self

import numpy as np
from numpy.typing import NDArray
from sklearn.base import BaseEstimator, clone
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.utils.validation import check_is_fitted

from app.domain.study import Study, Target
from app.learning.blas import single_threaded_blas
from app.learning.features import AngleSquares, derive_structure, flatten, study_rows
from app.learning.preprocessing import PreprocessingChain
from app.learning.regressors import linear_plan, regressor_kernel, residual_gp
from app.learning.served import CHUNK, LinearPlan, ServedSurrogate, chunks
from app.learning.sklearn_state import fitted_chain, kernel_gp
from app.learning.source_domain import simplified_target
from app.learning.state import to_state

__all__ = ["FALLBACK_FLOOR_MM", "ATGPRegressor"]

Features = Literal["pca", "kinematic", "taylor", "linear"]
Prior = Literal["none", "dh"]
KernelName = Literal["rbf", "linear"]

_FALLBACK_FACTOR = 2.0  # the fallback std: this times the largest discrepancy seen (mm)
FALLBACK_FLOOR_MM = 1e-6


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
        physics = flatten(self.exact(dh))
        discrepancy = np.abs(y_target - physics).reshape(n_target, -1, 3).max(axis=(0, 1), initial=0.0)
        self.fallback_std_mm_ = np.maximum(_FALLBACK_FACTOR * discrepancy, FALLBACK_FLOOR_MM)
        if source_dh is not None and source_position_mm is not None and len(source_dh):
            all_dh = np.concatenate([dh, source_dh])
            y_all = np.concatenate([y_target, flatten(source_position_mm)])
            misfit = flatten(simplified_target(dh, study=self.study, target=self.target)) - y_target
            source_misfit = np.mean(misfit**2, axis=0)
        else:
            all_dh, y_all, source_misfit = dh, y_target, np.zeros(y_target.shape[1])
        if self.prior == "dh":  # learn what the DH model misses
            y_all = y_all - flatten(self.exact(all_dh))
        inputs = self.regressor_inputs(all_dh)
        self.n_target_labels_, self.n_source_ = n_target, len(all_dh) - n_target
        self.regressors_: list[GaussianProcessRegressor] = []
        self.fit_warnings_ = 0
        estimated: list[bool] = []  # per regressor: do the targets determine it?
        for j in range(y_all.shape[1]):
            X = self.step_inputs(inputs, j)
            y = y_all[:, j]
            residual = residual_gp(self.features, self.kernel, X[:n_target], y[:n_target])
            if residual is not None:  # determined by the targets: the source adds nothing
                (gpr, known), X, y = residual, X[:n_target], y[:n_target]
            else:
                scale = float(np.std(y)) or 1.0
                alpha = np.zeros(len(y))
                if self.weight_source:
                    alpha[n_target:] = source_misfit[j] / scale**2
                alpha[:n_target] = 1e-10 if self.kernel == "rbf" else 0.0
                kernel, known = regressor_kernel(self.kernel, X[:n_target], (y[:n_target] - np.mean(y)) / scale)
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
        self.compile_plan()
        return self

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

    def exact(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """The DH model's value of the target: the study's exact FK (positions or rotation vectors)."""
        return self.study.target(self.target, dh)

    def get_model_params(self) -> dict[str, Any]:
        """The constructor parameters other than the chain and the study (what a manifest records)."""
        return {k: v for k, v in self.get_params(deep=False).items() if k not in ("chain", "study")}

    # -- fused prediction -------------------------------------------------------------
    def compile_plan(self) -> None:
        """The weight-space plan (linear kernel) and the arrays-only surrogate that predicts."""
        self.plan_: LinearPlan | None = None
        if self.kernel == "linear":
            self.plan_ = linear_plan(self.regressors_, self.prior, self.study.n_steps)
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
                self.predict_inputs(self.regressor_inputs(dh[part]), mean[part], None if std is None else std[part])
                if self.prior == "dh":
                    mean[part] += self.exact(dh[part])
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

    def predict_inputs(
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
