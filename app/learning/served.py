"""The fitted surrogate as plain arrays: what a bundle holds and what scoring runs.

:class:`ServedSurrogate` is everything :class:`app.learning.model.ATGPRegressor` learnt,
as numpy arrays and JSON numbers, with the predicts that read them; it imports neither
scikit-learn nor scipy, so that ``atgp score``, the service and the Dask workers load a
bundle without running code or importing the trainer's libraries. The trainer's
estimator holds one and predicts through it (so the two agree bit for bit by
construction), and :meth:`ServedSurrogate.state` / :meth:`ServedSurrogate.from_state`
are the bundle's ``surrogate.json`` and ``surrogate.npz`` (:mod:`app.learning.state`
names and checks their fields).

With the ``linear`` kernel the predict is the weight-space plan (:class:`LinearPlan`),
feature-major on chunks of :data:`FAST_CHUNK` trajectories (per step one (3, p) @ (p, k)
product for the means and one (3p, p) @ (p, k) product for the three ``Rᵀψ``, whose
squared norms come from one ``einsum`` pass). With the ``rbf`` kernel (the paper's
preset) each regressor is the GP's own predict from its training inputs, weights and
Cholesky factor (:class:`KernelGP`), the way scikit-learn computes it, except that the
triangular solve of the std is a product with the factor's inverse (numpy has no
triangular solve): docs/bundles.md states the difference measured.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from app.domain.study import Study, Target
from app.learning.blas import single_threaded_blas
from app.learning.features import Structure, flatten, study_rows

__all__ = ["FAST_CHUNK", "FittedChain", "KernelGP", "LinearPlan", "ServedSurrogate", "chunks"]

FeatureKind = Literal["pca", "kinematic", "taylor", "linear"]
PriorKind = Literal["none", "dh"]
KernelKind = Literal["rbf", "linear"]

CHUNK = 16384  # rows per kernel-space predict (non-linear kernels)
# Trajectories per chunk of the weight-space path: the (3p, k) projections of one step
# (~1.1 MB at p = 22) and the (T, p, k) design (~3.6 MB at T = 10) stay in a 4 MiB L2.
FAST_CHUNK = 2048
_DESIGN_VALUES = 1 << 20  # numbers of a chunk's designs built at once (8 MiB): all T steps up to T·p·k of that
_OOD_CHUNK = 4096 * 150  # values a chunk of the domain test compares: 4,096 of SPEC's trajectories
_DISTANCE_BLOCK = 1 << 15  # entries of one block of squared distances (256 kB)
# Out of domain: a varying input further than this many IQRs from the training median
# (≈ 8.1 standard deviations of a Gaussian length, 6 half-widths of a uniform angle), or a
# parameter that was constant in training moved by more than _FIXED_ATOL + _FIXED_RTOL
# of its value (deg or mm): float32 inputs round 89.2 mm to 89.19999695, 3e-6 away.
_DOMAIN_IQRS = 6.0
_FIXED_ATOL = 1e-6
_FIXED_RTOL = 1e-7  # above float32's half-ulp (6e-8)


@dataclass(frozen=True, eq=False)
class FittedChain:
    """The preprocessing chain's fitted numbers (Z-score filters, robust scaler, PCA).

    ``transform`` is scikit-learn's ``PCA.transform`` of the robust-scaled inputs, in its
    order of operations: ``X @ Wᵀ − mean @ Wᵀ`` (then whitening, when fitted with it).
    """

    input_median: NDArray[np.float64]  # (T·C,)
    input_mad: NDArray[np.float64]  # (T·C,): zero where the column was constant
    output_median: NDArray[np.float64] | None  # (3T,), when fitted on outputs too
    output_mad: NDArray[np.float64] | None
    center: NDArray[np.float64]  # (T·C,): the scaler's medians
    scale: NDArray[np.float64]  # (T·C,): its IQRs (1 where zero)
    components: NDArray[np.float64]  # (k, T·C)
    mean: NDArray[np.float64]  # (T·C,)
    explained_variance: NDArray[np.float64]  # (k,)
    whiten: bool
    cumulative_variance: NDArray[np.float64]  # (min(n, T·C),)
    pca_min: NDArray[np.float64]  # (k,): the fitted components' range
    pca_max: NDArray[np.float64]
    z_threshold: float
    variance_share: float
    n_fitted: int
    n_removed: int

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    def scaled(self, flat: NDArray[np.float64]) -> NDArray[np.float64]:
        """Robust-scaled flattened inputs (n, T·C)."""
        return np.asarray((np.asarray(flat, dtype=np.float64) - self.center) / self.scale)

    def transform(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Principal components (n, k) of DH matrices (n, T, C)."""
        x = self.scaled(flatten(dh))
        out: NDArray[np.float64] = x @ self.components.T
        out -= np.reshape(self.mean, (1, -1)) @ self.components.T
        if self.whiten:
            scale = np.sqrt(self.explained_variance)
            scale[scale < np.finfo(scale.dtype).eps] = np.finfo(scale.dtype).eps
            out /= scale
        return out


@dataclass(frozen=True)
class LinearPlan:
    """Weight-space arrays per step: means ``w[t] @ Ψᵀ``, projections ``r[t] @ Ψᵀ``."""

    p: int
    sigma0: float
    w: NDArray[np.float64]  # (T, 3, p)
    r: NDArray[np.float64]  # (T, 3p, p); rows a p … a p + p − 1: axis a's Rᵀ
    noise: NDArray[np.float64]  # (T, 3, 1), normalised units
    y_mean: NDArray[np.float64]  # (T, 3, 1), mm
    y_std: NDArray[np.float64]  # (T, 3, 1), mm


@dataclass(frozen=True, eq=False)
class KernelGP:
    """One regressor's fitted Gaussian process in kernel space (what scikit-learn keeps).

    Kernel ``constant · k(x, x') + noise · δ``, ``k`` the RBF of ``length_scale`` or the dot
    product ``σ0² + x·x'``; targets normalised by ``y_mean`` and ``y_std``; ``residual``
    regressors (:mod:`app.learning.residual_gp`) add the fixed linear mean ``mean_coef``
    and scale by ``residual_scale`` instead.
    """

    kernel: KernelKind
    x_train: NDArray[np.float64]  # (n, d)
    alpha: NDArray[np.float64]  # (n,): K⁻¹ y
    chol: NDArray[np.float64]  # (n, n): lower Cholesky factor of K
    y_train: NDArray[np.float64]  # (n,): the normalised targets
    noise_alpha: NDArray[np.float64]  # (n,) or (): the jitter added to K's diagonal in fit
    constant: float
    length_scale: NDArray[np.float64]  # () or (d,); rbf only
    sigma0: float  # linear only
    noise: float  # the white kernel's level
    y_mean: float
    y_std: float
    mean_coef: NDArray[np.float64] | None = None  # residual regressors: (1 + d,)
    residual_scale: float = 1.0

    @cached_property
    def chol_inverse(self) -> NDArray[np.float64]:
        """L⁻¹, once: numpy has no triangular solve, and one product per chunk is fastest."""
        return np.asarray(np.linalg.solve(self.chol, np.eye(len(self.chol))))

    def predict(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Mean and std at inputs x (k, d), as scikit-learn's ``predict(return_std=True)``
        (rbf kernels: the linear ones are served by their :class:`LinearPlan`)."""
        if self.kernel != "rbf":
            raise ValueError("a linear-kernel regressor is served by its weight-space plan")
        scaled = self.x_train / self.length_scale
        k_trans = self.constant * np.exp(-0.5 * _squared_distances(x / self.length_scale, scaled))
        diag = self.constant + self.noise
        mean = self.y_std * (k_trans @ self.alpha) + self.y_mean
        v = self.chol_inverse @ k_trans.T  # L⁻¹ K*ᵀ: scikit-learn solves the triangle instead
        var = diag - np.einsum("ij,ji->i", v.T, v)
        var[var < 0] = 0.0
        std = np.sqrt(var * self.y_std**2)
        if self.mean_coef is not None:
            mean = self.mean_coef[0] + x @ self.mean_coef[1:] + self.residual_scale * mean
            std = self.residual_scale * std
        return np.asarray(mean), np.asarray(std)


def _squared_distances(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """‖aᵢ − bⱼ‖² (n, m), summed feature by feature in order, as scipy's cdist does; in
    blocks of rows whose (rows, m) temporaries stay in cache."""
    out = np.zeros((len(a), len(b)))
    step = max(1, _DISTANCE_BLOCK // max(len(b), 1))
    diff = np.empty((min(step, len(a)), len(b)))
    columns = np.ascontiguousarray(a.T)
    for start in range(0, len(a), step):
        rows = slice(start, start + step)
        block, d = out[rows], diff[: len(out[rows])]
        for f in range(a.shape[1]):
            np.subtract(columns[f, rows, None], b[None, :, f], out=d)
            np.multiply(d, d, out=d)
            block += d
    return out


class ServedSurrogate:
    """3T regressors over (n, T, C) DH matrices → (n, T, 3) values of ``target``, from arrays alone.

    Satisfies :class:`app.scoring.Surrogate` (``predict``, ``predict_one``,
    ``out_of_domain``, ``fallback``, and for a study with an orientation tolerance
    ``predict_rotation`` and ``fallback_rotation``). ``target`` is ``position_mm`` (the
    positions, mm) or ``rotvec_deg`` (the rotation vectors, deg: ``fallback_std_mm`` is then
    in deg); a position surrogate of a study with an orientation tolerance holds its
    ``rotation`` surrogate, on the same chain. Build it with
    :func:`app.learning.state.from_state` (a bundle) or from a fitted
    :class:`~app.learning.model.ATGPRegressor`.
    """

    def __init__(
        self,
        *,
        study: Study,
        features: FeatureKind,
        kernel: KernelKind,
        prior: PriorKind,
        chain: FittedChain,
        structure: Structure | None,
        plan: LinearPlan | None,
        regressors: list[KernelGP] | None,
        fallback_std_mm: NDArray[np.float64],
        target: Target = "position_mm",
        rotation: ServedSurrogate | None = None,
    ) -> None:
        self.study, self.features, self.kernel, self.prior = study, features, kernel, prior
        self.chain, self.structure, self.plan, self.regressors = chain, structure, plan, regressors
        self.fallback_std_mm, self.target, self.rotation = fallback_std_mm, target, rotation
        varying = chain.input_mad > 0
        # |x − median| > limit per column, limit = 6 IQR (varying) or the fixed tolerance
        self._domain_limit = np.where(varying, _DOMAIN_IQRS * chain.scale, _FIXED_ATOL + _FIXED_RTOL * np.abs(chain.center))

    # -- inputs -----------------------------------------------------------------------
    def flat(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        return study_rows(dh, self.study)

    def regressor_inputs(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Regressor inputs, (n, T, p) per step for kinematic and taylor features, (n, 1, k) for PCA."""
        if self.structure is None:
            return np.asarray(self.chain.transform(dh)[:, None, :])
        return self.structure.row_features(self.flat(dh))

    def design(self, dh: NDArray[np.floating], steps: slice | None = None) -> NDArray[np.float64]:
        """Feature-major designs Ψᵀ = [σ0; features]: (S, p, k) of the ``steps`` (default all
        T), or (1, p, k) for PCA."""
        plan = self.plan
        assert plan is not None
        if self.structure is None:
            psi = np.empty((1, plan.p, len(dh)))
            psi[0, 0] = plan.sigma0
            psi[0, 1:] = self.chain.transform(dh).T
            return psi
        return self.structure.design(self.flat(dh), plan.sigma0, steps)

    def step_blocks(self, k: int) -> list[slice]:
        """The steps a chunk of k trajectories' designs are built for at a time: all of them,
        or for a long path blocks of at least 16 steps holding about :data:`_DESIGN_VALUES`
        numbers, so that each block's design is still in cache when it is multiplied."""
        steps = self.study.n_steps
        assert self.plan is not None
        if self.structure is None or steps * self.plan.p * k <= _DESIGN_VALUES:
            return [slice(0, steps)]
        size = max(16, _DESIGN_VALUES // (self.plan.p * max(k, 1)))
        return [slice(start, min(start + size, steps)) for start in range(0, steps, size)]

    def exact(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """The DH model's value of the target (the study's exact FK, or its rotation vectors):
        the prior mean of ``prior="dh"`` and the fallback out of domain."""
        return self.study.target(self.target, dh)

    # -- predictions ------------------------------------------------------------------
    def predict(self, dh: NDArray[np.floating], return_std: bool = False) -> Any:
        """Predictive mean (and std) in the target's unit, each of shape (n, T, 3)."""
        dh = np.asarray(dh, dtype=np.float64)
        n = len(dh)
        mean = np.empty((n, self.study.n_steps, 3))
        std = np.empty_like(mean) if return_std else None
        with single_threaded_blas():
            for part in chunks(n, FAST_CHUNK if self.plan is not None else CHUNK):
                s = None if std is None else std[part]
                if self.plan is not None:
                    for steps in self.step_blocks(part.stop - part.start):
                        self.predict_design(self.design(dh[part], steps), mean[part], s, steps.start)
                else:
                    self.predict_inputs(self.regressor_inputs(dh[part]), mean[part], s)
                if self.prior == "dh":
                    mean[part] += self.exact(dh[part])
        return (mean, std) if return_std else mean

    def predict_one(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``predict(dh, return_std=True)`` for one trajectory, dh of shape (1, T, C): the same
        numbers bit for bit, at a fraction of the cost.

        :meth:`predict_design` loops over the T steps with one small product each, which for
        a single trajectory costs more in Python and numpy calls than in arithmetic; here
        every step's product is one stacked ``matmul`` (numpy runs the same per-step BLAS
        call inside it) and the elementwise steps act on all steps at once.
        """
        plan = self.plan
        dh = np.asarray(dh, dtype=np.float64)
        if plan is None or self.structure is None or dh.shape[0] != 1:
            mean_std: tuple[NDArray[np.float64], NDArray[np.float64]] = self.predict(dh, return_std=True)
            return mean_std
        steps = self.study.n_steps
        with single_threaded_blas():
            psi = self.design(dh)  # (T, p, 1)
            v = np.matmul(plan.w, psi)  # (T, 3, 1)
            proj = np.matmul(plan.r, psi).reshape(steps, 3, plan.p, 1)
        np.multiply(v, plan.y_std, out=v)
        np.add(v, plan.y_mean, out=v)
        var = np.einsum("tajk,tajk->tak", proj, proj)  # ‖Rᵀψ‖² per step and axis
        np.add(var, plan.noise, out=var)
        np.sqrt(var, out=var)
        np.multiply(var, plan.y_std, out=var)
        mean = v.reshape(1, steps, 3)
        if self.prior == "dh":
            mean += self.exact(dh)
        return mean, var.reshape(1, steps, 3)

    def predict_design(
        self,
        psi: NDArray[np.float64],
        mean: NDArray[np.float64] | None,
        std: NDArray[np.float64] | None,
        first: int = 0,
    ) -> None:
        """Weight-space mean and/or std of k trajectories from their designs (S, p, k).

        ``mean`` and ``std`` are (k, T, 3) views to fill; either may be None (not computed).
        The designs are those of steps ``first`` … ``first + S − 1`` (PCA's: of every step).
        """
        plan = self.plan
        assert plan is not None
        k = psi.shape[-1]
        if psi.shape[1] != plan.p:
            raise ValueError(f"designs have {psi.shape[1]} features, the model {plan.p}")
        if k and psi[0, 0, 0] != plan.sigma0:
            raise ValueError("designs were built for a different bias term")
        v, proj = np.empty((3, k)), np.empty((3 * plan.p, k))
        blocks = proj.reshape(3, plan.p, k)
        pca = self.structure is None
        for t in range(0, self.study.n_steps) if pca else range(first, first + psi.shape[0]):
            step = psi[0 if pca else t - first]  # PCA designs are shared by every step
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

    def predict_inputs(
        self, inputs: NDArray[np.float64], mean: NDArray[np.float64], std: NDArray[np.float64] | None
    ) -> None:
        """Each kernel-space regressor on the shared inputs (the rbf kernel)."""
        assert self.regressors is not None
        for j, gp in enumerate(self.regressors):
            m, s = gp.predict(inputs[:, min(j // 3, inputs.shape[1] - 1), :])
            mean[:, j // 3, j % 3] = m
            if std is not None:
                std[:, j // 3, j % 3] = s

    # -- domain -----------------------------------------------------------------------
    def out_of_domain(self, dh: NDArray[np.floating]) -> NDArray[np.bool_]:
        """True per trajectory where any input lies outside the training domain.

        A parameter that varied in the candidate pool is out of domain beyond 6 IQRs from
        its median; one that was constant (fixed joints and twists) beyond 1e-6 + 1e-7 of
        its value from it (float32 inputs stay in).
        """
        center, limit = self.chain.center, self._domain_limit
        X = self.flat(dh)
        n = len(X)
        if n == 1:  # one trajectory (the service's single request): the same test, no buffers
            return np.array([bool((np.abs(X[0] - center) > limit).any())])
        # None is far when each column's greatest and least value are not: x − center rounds
        # monotonically in x, so no entry's |x − center| exceeds theirs (a NaN fails this).
        if (X.max(axis=0) - center <= limit).all() and (center - X.min(axis=0) <= limit).all():
            return np.zeros(n, dtype=bool)
        far = np.empty(n, dtype=bool)
        rows = max(16, _OOD_CHUNK // X.shape[1])
        buf = np.empty((min(n, rows), *X.shape[1:]))
        flags = np.empty(buf.shape, dtype=bool)
        for part in chunks(n, rows):
            k = part.stop - part.start
            delta = np.subtract(X[part], center, out=buf[:k])
            np.abs(delta, out=delta)
            np.greater(delta, limit, out=flags[:k])
            far[part] = flags[:k].any(axis=1)
        return far

    def fallback(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The DH model's values (n, T, 3) and the fallback std, for trajectories out of domain."""
        mean = self.exact(dh)
        return mean, np.broadcast_to(self.fallback_std_mm, mean.shape).copy()

    # -- the orientation ----------------------------------------------------------------
    def _rotation(self) -> ServedSurrogate:
        if self.rotation is None:
            raise ValueError(f"study {self.study.name} has no orientation tolerance: the model predicts no rotation")
        return self.rotation

    def predict_rotation(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predictive mean and std of the rotation vectors, deg, each (n, T, 3)."""
        rotation = self._rotation()
        if len(dh) == 1:
            return rotation.predict_one(dh)
        mean_std: tuple[NDArray[np.float64], NDArray[np.float64]] = rotation.predict(dh, return_std=True)
        return mean_std

    def fallback_rotation(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The DH model's rotation vectors and the rotation model's fallback std (deg)."""
        return self._rotation().fallback(dh)


def chunks(n: int, size: int) -> Iterator[slice]:
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))
