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
regressors one by one, from the same fitted state: for the linear kernel in weight space,
otherwise by reusing one feature matrix across the regressors. The weight-space path works
feature-major on chunks of :data:`_FAST_CHUNK` trajectories (each step's design ``Ψᵀ`` is a
(p, k) block, so every feature is one contiguous vector): it scales only the 80 inputs the
kinematic features use, builds the products as whole-vector multiplies, and per step does
one (3, p) @ (p, k) product for the means and one (3p, p) @ (p, k) product for the three
``Rᵀψ``, whose squared norms come from one ``einsum`` pass. It equals the row-major form it
replaced to ~1e-16 relative (``tests/learning/test_model_speedpaths.py`` pins 1e-12).

Fitting, compiling and predicting run BLAS single-threaded (:func:`single_threaded_blas`):
every matrix here is small (p ≤ ~25, n ≤ ~130 training points, k-row chunks), where a
multi-threaded OpenBLAS only adds synchronisation, and on a loaded machine its spinning
threads cost 10-100× (a 126 × 126 solve took 57 ms instead of 0.2 ms). It also makes a fit
independent of the core count: OpenBLAS's threaded LAPACK rounds differently with each
thread count, and the ill-conditioned kernel matrices (noise ~1e-12 of the signal) turn
that into ~1e-9 mm in the predictions.
"""

from __future__ import annotations

import ctypes
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal, Self

import numpy as np
from numpy.typing import NDArray
from scipy.stats import t as student_t
from sklearn.base import BaseEstimator
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, DotProduct, Kernel, WhiteKernel
from sklearn.utils.validation import check_is_fitted
from threadpoolctl import ThreadpoolController

from app.domain.kinematics import COLUMNS, N_COLUMNS, N_STEPS
from app.learning.preprocessing import PreprocessingChain, flatten
from app.learning.source_domain import simplified_forward_kinematics

__all__ = ["ATGPRegressor", "kinematic_features", "single_threaded_blas"]

Features = Literal["pca", "kinematic"]
KernelName = Literal["rbf", "linear"]
AngleSquares = Literal["none", "theta1", "all"]

_LENGTHS = [COLUMNS.index(c) for c in ("a2", "a3", "d1", "d4", "d5", "d6")]
_ANGLES = [COLUMNS.index(c) for c in ("theta1", "theta5")]
# Per step t, the flat (150-column) indices of the inputs the kinematic features use: the
# six lengths, then theta1 and theta5 (the order of kinematic_features).
_STEP_COLUMNS = np.array([[t * N_COLUMNS + c for c in (*_LENGTHS, *_ANGLES)] for t in range(N_STEPS)], dtype=np.intp)
_Z975 = 1.959963984540054
_CHUNK = 16384  # rows per scikit-learn predict call (non-linear kernels)
# Trajectories per chunk of the weight-space path: the (3p, k) projections of one step
# (~1.1 MB at p = 22) and the (10, p, k) design (~3.6 MB) stay in a 4 MiB L2.
_FAST_CHUNK = 2048
_OOD_CHUNK = 4096
# Smallest noise variance (normalised units) a kernel-space Cholesky of ~30 points stays
# positive definite with in float64; it bounds the std below at ~1e-6 of the output spread.
_NOISE_FLOOR = 1e-12
# Out of domain: a varying input further than this many IQRs from the training median
# (≈ 8.1 standard deviations of a Gaussian length, 6 half-widths of a uniform angle), or a
# parameter that was constant in training moved by more than _FIXED_ATOL (deg or mm).
_DOMAIN_IQRS = 6.0
_FIXED_ATOL = 1e-6


_blas_lock = threading.Lock()
_blas_state: dict[str, Any] = {"setters": None, "saved": None, "limiter": None, "depth": 0}


def _openblas_thread_setters() -> list[tuple[Any, Any]] | None:
    """(get, set) of every loaded pthreads OpenBLAS, or None to fall back on threadpoolctl.

    OpenBLAS's thread count is process-wide. threadpoolctl lets only the first Python
    thread that set it change it again (others are ignored), so a limit taken in a worker
    thread would silently do nothing; calling OpenBLAS's own setter, serialised by the
    lock and depth count of :func:`single_threaded_blas`, works from any thread.
    """
    setters = []
    for lib in ThreadpoolController().lib_controllers:
        if lib.user_api != "blas":
            continue
        if lib.internal_api != "openblas" or getattr(lib, "threading_layer", "") != "pthreads":
            return None
        dll = ctypes.CDLL(lib.filepath)
        for prefix, suffix in (("", ""), ("scipy_", "64_"), ("scipy_", "")):
            get = getattr(dll, f"{prefix}openblas_get_num_threads{suffix}", None)
            put = getattr(dll, f"{prefix}openblas_set_num_threads{suffix}", None)
            if get is not None and put is not None:
                get.restype, put.restype = ctypes.c_int, None
                put.argtypes = [ctypes.c_int]
                setters.append((get, put))
                break
        else:
            return None
    return setters


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run BLAS and LAPACK on one thread inside the block.

    Process-wide (OpenBLAS has one thread setting), re-entrant and thread-safe: the first
    block to enter, from any thread, sets the limit; the last to leave restores the
    previous setting.
    """
    with _blas_lock:
        if _blas_state["depth"] == 0:
            if _blas_state["setters"] is None:
                _blas_state["setters"] = _openblas_thread_setters() or []
            if _blas_state["setters"]:
                _blas_state["saved"] = [get() for get, _ in _blas_state["setters"]]
                for _, put in _blas_state["setters"]:
                    put(1)
            else:
                _blas_state["limiter"] = ThreadpoolController().limit(limits=1, user_api="blas")
        _blas_state["depth"] += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_state["depth"] -= 1
            if _blas_state["depth"] == 0:
                if _blas_state["limiter"] is not None:
                    _blas_state["limiter"].restore_original_limits()
                    _blas_state["limiter"] = None
                else:
                    for (_, put), n in zip(_blas_state["setters"], _blas_state["saved"], strict=True):
                        put(n)


def _product_features(
    lengths: NDArray[np.float64], angles: NDArray[np.float64], angle_squares: AngleSquares
) -> NDArray[np.float64]:
    parts = [lengths, angles, (lengths[..., :, None] * angles[..., None, :]).reshape(*lengths.shape[:-1], -1)]
    a, b = angles[..., 0], angles[..., 1]
    if angle_squares == "theta1":
        parts.append((a * a)[..., None])
    elif angle_squares == "all":
        parts.append(np.stack([a * a, b * b, a * b], axis=-1))
    return np.concatenate(parts, axis=-1)


def kinematic_features(scaled: NDArray[np.float64], angle_squares: AngleSquares = "none") -> NDArray[np.float64]:
    """Per-step kinematic features from robust-scaled inputs (n, 150) → (n, 10, p).

    p = 8 inputs + 12 angle × length products, plus theta1² ("theta1") or theta1², theta5²
    and theta1·theta5 ("all").
    """
    x = scaled.reshape(len(scaled), N_STEPS, N_COLUMNS)
    return _product_features(x[..., _LENGTHS], x[..., _ANGLES], angle_squares)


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
        # kinematic_features(chain.scale(dh)) restricted to the 80 columns it reads: the
        # same element-wise arithmetic, so the same bits, without scaling the other 70.
        scaled = self._scaled_step_inputs(flatten(dh))
        return _product_features(scaled[..., :6], scaled[..., 6:], self.angle_squares)

    def _scaled_step_inputs(self, flat: NDArray[np.float64]) -> NDArray[np.float64]:
        """Robust-scaled lengths and angles per step, (n, 10, 8), from flat (n, 150) inputs."""
        assert self.chain_ is not None
        check_is_fitted(self.chain_, "scaler_")
        if flat.shape[1:] != (N_STEPS * N_COLUMNS,):
            raise ValueError(f"expected {N_STEPS} x {N_COLUMNS} DH matrices, got {flat.shape[1]} values each")
        scaler = self.chain_.scaler_
        scaled: NDArray[np.float64] = (flat[:, _STEP_COLUMNS] - scaler.center_[_STEP_COLUMNS]) / scaler.scale_[
            _STEP_COLUMNS
        ]
        return scaled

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
        with single_threaded_blas():
            return self._fit(dh, position_mm, source_dh, source_position_mm)

    def _fit(
        self,
        dh: NDArray[np.floating],
        position_mm: NDArray[np.floating],
        source_dh: NDArray[np.floating] | None,
        source_position_mm: NDArray[np.floating] | None,
    ) -> Self:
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
        with single_threaded_blas():
            model._compile()
        return model

    def get_model_params(self) -> dict[str, Any]:
        """The constructor parameters other than the chain (what a manifest records)."""
        return {k: v for k, v in self.get_params(deep=False).items() if k != "chain"}

    # -- fused prediction -------------------------------------------------------------
    def _compile(self) -> None:
        """Weight-space form of each linear regressor: mean = ψ·w, var = ‖Rᵀψ‖² + noise."""
        self._plan: _LinearPlan | None = None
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
        self._plan = self._linear_plan()

    def _linear_plan(self) -> _LinearPlan:
        """``weights_`` laid out for the feature-major products of :meth:`_predict_design`."""
        wt: dict[str, Any] | None = self.weights_
        assert wt is not None and self.chain_ is not None
        p = wt["w"].shape[-1]
        r = wt["r"]  # (10, 3, p, p): Rᵀψ of axis a is row block a of r[t, a]ᵀ
        center = scale = np.empty((N_STEPS, 8, 1))
        if self.features == "kinematic":
            center = self.chain_.scaler_.center_[_STEP_COLUMNS][..., None]
            scale = self.chain_.scaler_.scale_[_STEP_COLUMNS][..., None]
        return _LinearPlan(
            p=p,
            sigma0=wt["sigma0"],
            w=np.ascontiguousarray(wt["w"]),
            r=np.ascontiguousarray(r.transpose(0, 1, 3, 2).reshape(N_STEPS, 3 * p, p)),
            noise=wt["noise"][..., None].copy(),
            y_mean=wt["y_mean"][..., None].copy(),
            y_std=wt["y_std"][..., None].copy(),
            center=np.ascontiguousarray(center),
            scale=np.ascontiguousarray(scale),
        )

    def _get_plan(self) -> _LinearPlan | None:
        if getattr(self, "weights_", None) is None:
            return None
        if getattr(self, "_plan", None) is None:  # e.g. unpickled from an older version
            self._plan = self._linear_plan()
        return self._plan

    def predict(self, dh: NDArray[np.floating], return_std: bool = False) -> Any:
        """Predictive mean (and std) in mm, each of shape (n, 10, 3)."""
        check_is_fitted(self, "regressors_")
        dh = np.asarray(dh, dtype=np.float64)
        n = len(dh)
        mean = np.empty((n, N_STEPS, 3))
        std = np.empty((n, N_STEPS, 3)) if return_std else None
        with single_threaded_blas():
            if self._get_plan() is not None:
                for part in _chunks(n, _FAST_CHUNK):
                    self._predict_design(self._design(dh[part]), mean[part], None if std is None else std[part])
            else:
                for part in _chunks(n, _CHUNK):
                    self._predict_inputs(self._inputs(dh[part]), mean[part], None if std is None else std[part])
        return (mean, std) if return_std else mean

    def _predict_inputs(
        self, inputs: NDArray[np.float64], mean: NDArray[np.float64], std: NDArray[np.float64] | None
    ) -> None:
        """Each regressor's own predict on the shared inputs (the non-linear kernels)."""
        for j, gpr in enumerate(self.regressors_):
            X = self._step_inputs(inputs, j)
            if std is not None:
                mean[:, j // 3, j % 3], std[:, j // 3, j % 3] = gpr.predict(X, return_std=True)
            else:
                mean[:, j // 3, j % 3] = gpr.predict(X)

    def _design(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Feature-major designs Ψᵀ = [σ0; features], (10, p, k) kinematic or (1, p, k) PCA."""
        plan = self._get_plan()
        assert plan is not None and self.chain_ is not None
        k = len(dh)
        if self.features == "pca":
            psi = np.empty((1, plan.p, k))
            psi[0, 0] = plan.sigma0
            psi[0, 1:] = self.chain_.transform(dh).T
            return psi
        flat = flatten(dh)
        if flat.shape[1:] != (N_STEPS * N_COLUMNS,):
            raise ValueError(f"expected {N_STEPS} x {N_COLUMNS} DH matrices, got {flat.shape[1]} values each")
        psi, x = np.empty((N_STEPS, plan.p, k)), flat[:, _STEP_COLUMNS.ravel()]
        psi[:, 0] = plan.sigma0
        # Rows 1-8: (x − median) / IQR of the six lengths and two angles, as RobustScaler.
        base = psi[:, 1:9]
        np.subtract(x.T.reshape(N_STEPS, 8, k), plan.center, out=base)
        np.divide(base, plan.scale, out=base)
        lengths, angles = base[:, :6], base[:, 6:]
        # Rows 9-20: length i × angle j at 9 + 2i + j, as kinematic_features orders them.
        np.multiply(lengths[:, :, None], angles[:, None], out=psi[:, 9:21].reshape(N_STEPS, 6, 2, k))
        a, b = angles[:, 0], angles[:, 1]
        if self.angle_squares == "theta1":
            np.multiply(a, a, out=psi[:, 21])
        elif self.angle_squares == "all":
            np.multiply(a, a, out=psi[:, 21])
            np.multiply(b, b, out=psi[:, 22])
            np.multiply(a, b, out=psi[:, 23])
        return psi

    def _predict_design(
        self,
        psi: NDArray[np.float64],
        mean: NDArray[np.float64] | None,
        std: NDArray[np.float64] | None,
    ) -> None:
        """Weight-space mean and/or std of k trajectories from their designs (S, p, k).

        ``mean`` and ``std`` are (k, 10, 3) views to fill; either may be None (not computed).
        """
        plan = self._get_plan()
        assert plan is not None
        k = psi.shape[-1]
        if psi.shape[1] != plan.p:
            raise ValueError(f"designs have {psi.shape[1]} features, the model {plan.p}")
        if k and psi[0, 0, 0] != plan.sigma0:
            raise ValueError("designs were built for a different bias term")
        v, proj = np.empty((3, k)), np.empty((3 * plan.p, k))
        blocks = proj.reshape(3, plan.p, k)
        for t in range(N_STEPS):
            step = psi[min(t, psi.shape[0] - 1)]  # PCA designs are shared by every step
            if mean is not None:
                np.matmul(plan.w[t], step, out=v)
                np.multiply(v, plan.y_std[t], out=v)
                np.add(v, plan.y_mean[t], out=mean[:, t].T)
            if std is not None:
                np.matmul(plan.r[t], step, out=proj)
                np.einsum("ajk,ajk->ak", blocks, blocks, out=v)  # ‖Rᵀψ‖² per axis
                np.add(v, plan.noise[t], out=v)
                np.sqrt(v, out=v)
                np.multiply(v, plan.y_std[t], out=std[:, t].T)

    def _predict_linear(
        self, inputs: NDArray[np.float64], mean: NDArray[np.float64], std: NDArray[np.float64]
    ) -> None:
        """Weight-space mean and std from row-major inputs (n, S, p − 1) as :meth:`_inputs` gives."""
        plan = self._get_plan()
        assert plan is not None
        psi = np.empty((inputs.shape[1], plan.p, len(inputs)))
        psi[:, 0] = plan.sigma0
        psi[:, 1:] = inputs.transpose(1, 2, 0)
        with single_threaded_blas():
            self._predict_design(psi, mean, std)

    # -- reusable inputs (the active loop scores one fixed pool with a model per iteration) ----
    def _prepare(self, dh: NDArray[np.floating]) -> Prepared:
        """What :meth:`predict` builds from ``dh`` before its products, chunk by chunk.

        Valid for any model fitted with the same chain and feature settings.
        """
        check_is_fitted(self, "regressors_")
        dh = np.asarray(dh, dtype=np.float64)
        n = len(dh)
        linear = self._get_plan() is not None
        parts = list(_chunks(n, _FAST_CHUNK if linear else _CHUNK))
        with single_threaded_blas():
            chunks = [self._design(dh[part]) if linear else self._inputs(dh[part]) for part in parts]
        return Prepared(self._input_key(), n, parts, chunks)

    def _predict_prepared(
        self, prepared: Prepared, mean: bool = True, std: bool = True
    ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
        """Mean and/or std of prepared inputs, as :meth:`predict` would return them."""
        if prepared.key != self._input_key():
            raise ValueError("inputs were prepared for a model with another chain or other features")
        linear = self._get_plan() is not None
        out_mean = np.empty((prepared.n, N_STEPS, 3)) if mean or not linear else None
        out_std = np.empty((prepared.n, N_STEPS, 3)) if std else None
        with single_threaded_blas():
            for part, chunk in zip(prepared.parts, prepared.chunks, strict=True):
                s = None if out_std is None else out_std[part]
                if linear:
                    self._predict_design(chunk, None if out_mean is None else out_mean[part], s)
                else:
                    assert out_mean is not None
                    self._predict_inputs(chunk, out_mean[part], s)
        return (out_mean if mean else None), out_std

    def _input_key(self) -> tuple[int, str, str, bool]:
        return (id(self.chain_), self.features, self.angle_squares, self._get_plan() is not None)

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
        # |x − median| > limit per column, limit = 6 IQR (varying) or 1e-6 (fixed): the same
        # comparisons as np.where(varying, |Δ| > 6 IQR, |Δ| > 1e-6), in cache-sized chunks.
        limit = np.where(varying, _DOMAIN_IQRS * scaler.scale_, _FIXED_ATOL)
        n = len(X)
        far = np.empty(n, dtype=bool)
        buf = np.empty((min(n, _OOD_CHUNK), *X.shape[1:]))
        flags = np.empty(buf.shape, dtype=bool)
        for part in _chunks(n, _OOD_CHUNK):
            k = part.stop - part.start
            delta = np.subtract(X[part], scaler.center_, out=buf[:k])
            np.abs(delta, out=delta)
            np.greater(delta, limit, out=flags[:k])
            far[part] = flags[:k].any(axis=1)
        return far


@dataclass(frozen=True)
class _LinearPlan:
    """Weight-space arrays per step: means ``w[t] @ Ψᵀ``, projections ``r[t] @ Ψᵀ``."""

    p: int
    sigma0: float
    w: NDArray[np.float64]  # (10, 3, p)
    r: NDArray[np.float64]  # (10, 3p, p); rows a p … a p + p − 1: axis a's Rᵀ
    noise: NDArray[np.float64]  # (10, 3, 1), normalised units
    y_mean: NDArray[np.float64]  # (10, 3, 1), mm
    y_std: NDArray[np.float64]  # (10, 3, 1), mm
    center: NDArray[np.float64]  # (10, 8, 1): medians of each step's lengths and angles
    scale: NDArray[np.float64]  # (10, 8, 1): their IQRs


@dataclass(frozen=True)
class Prepared:
    """Inputs of a fixed set of trajectories, built once (``ATGPRegressor._prepare``)."""

    key: tuple[int, str, str, bool]
    n: int
    parts: list[slice]
    chunks: list[NDArray[np.float64]]


def _chunks(n: int, size: int) -> Iterator[slice]:
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))
