"""A fixed set of trajectories' inputs built once and predicted by model after model (the
active loop scores one pool with a new model each iteration), and what one more label would
change, known before its label is (the loop's stop rule for measured labels).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from sklearn.utils.validation import check_is_fitted

from app.learning.blas import single_threaded_blas
from app.learning.model import ATGPRegressor
from app.learning.served import CHUNK, FAST_CHUNK, LinearPlan, chunks

__all__ = ["Prepared", "noise_std_mm", "one_more_label", "predict_prepared", "prepare"]


@dataclass(frozen=True)
class Prepared:
    """Inputs of a fixed set of trajectories, built once (:func:`prepare`)."""

    key: tuple[int, int, str, str, str, str, bool]
    n: int
    parts: list[slice]
    chunks: list[NDArray[np.float64]]
    prior_mm: list[NDArray[np.float64]] | None = None  # prior dh: the DH model's positions per part


def prepare(model: ATGPRegressor, dh: NDArray[np.floating]) -> Prepared:
    """What :meth:`ATGPRegressor.predict` builds from ``dh`` before its products, chunk by chunk.

    Valid for any model fitted with the same chain, study and feature settings.
    """
    check_is_fitted(model, "regressors_")
    dh = np.asarray(dh, dtype=np.float64)
    linear = model.plan_ is not None
    parts = list(chunks(len(dh), FAST_CHUNK if linear else CHUNK))
    with single_threaded_blas():
        built = [model.design(dh[part]) if linear else model.regressor_inputs(dh[part]) for part in parts]
    prior = [model.exact(dh[part]) for part in parts] if model.prior == "dh" else None
    return Prepared(_input_key(model), len(dh), parts, built, prior)


def predict_prepared(
    model: ATGPRegressor, prepared: Prepared, mean: bool = True, std: bool = True
) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
    """Mean and/or std of prepared inputs, as :meth:`ATGPRegressor.predict` would return them."""
    if prepared.key != _input_key(model):
        raise ValueError("inputs were prepared for a model with another chain or other features")
    linear = model.plan_ is not None
    shape = (prepared.n, model.study.n_steps, 3)
    out_mean = np.empty(shape) if mean or not linear else None
    out_std = np.empty(shape) if std else None
    with single_threaded_blas():
        for part, chunk in zip(prepared.parts, prepared.chunks, strict=True):
            s = None if out_std is None else out_std[part]
            if linear:
                model.predict_design(chunk, None if out_mean is None else out_mean[part], s)
            else:
                assert out_mean is not None
                model.predict_inputs(chunk, out_mean[part], s)
    if out_mean is not None and prepared.prior_mm is not None:
        for part, prior in zip(prepared.parts, prepared.prior_mm, strict=True):
            out_mean[part] += prior
    return (out_mean if mean else None), out_std


def noise_std_mm(model: ATGPRegressor) -> NDArray[np.float64]:
    """The labels' noise each linear regressor learnt, (T, 3) mm: its restricted-maximum-
    likelihood estimate ``sqrt(RSS / (n − p))``, without the Student-t scale. With
    ``prior="dh"`` this is the measurement noise (the tracker's, and any misfit of the
    features)."""
    plan, label_noise = _fitted_plan(model)
    return np.asarray(np.sqrt(label_noise[:, :, 1]) * plan.y_std[:, :, 0])


def one_more_label(model: ATGPRegressor, prepared: Prepared, at: int) -> NDArray[np.float64]:
    """The std (n, T, 3) mm of the change in each prepared trajectory's mean that labelling
    prepared trajectory ``at`` would bring, known before its label is.

    Each regressor is Bayesian linear regression: a label ``y*`` at ``x*`` moves the mean at
    ``x`` by ``cov(x, x*) / var(y*) · (y* − mean(x*))``, and under the model ``y* − mean(x*)``
    is normal with variance ``var(y*)``, the posterior variance at ``x*`` plus the label's
    noise; so the move is normal with std ``|cov(x, x*)| / sqrt(var(y*))``. A label costs
    little change where its noise dominates ``var(y*)``, much where the weights are unknown.
    """
    plan, label_noise = _fitted_plan(model)
    if prepared.key != _input_key(model):
        raise ValueError("inputs were prepared for a model with another chain or other features")
    if not 0 <= at < prepared.n:
        raise IndexError(f"trajectory {at} of {prepared.n} prepared")
    part = next(i for i, s in enumerate(prepared.parts) if s.start <= at < s.stop)
    star = prepared.chunks[part][:, :, at - prepared.parts[part].start]  # (S, p)
    out = np.empty((prepared.n, model.study.n_steps, 3))
    with single_threaded_blas():
        for t in range(model.study.n_steps):
            s = min(t, star.shape[0] - 1)  # PCA designs are shared by every step
            proj_star = (plan.r[t] @ star[s]).reshape(3, plan.p)  # Rᵀψ* per axis
            var_label = np.einsum("aj,aj->a", proj_star, proj_star) + label_noise[t, :, 0]
            gain = plan.y_std[t, :, 0] / np.sqrt(var_label)
            for chunk_part, chunk in zip(prepared.parts, prepared.chunks, strict=True):
                proj = (plan.r[t] @ chunk[s]).reshape(3, plan.p, -1)
                cross = np.einsum("ajk,aj->ak", proj, proj_star)  # cov(x, x*) per axis, normalised
                out[chunk_part, t, :] = (np.abs(cross) * gain[:, None]).T
    return out


def _fitted_plan(model: ATGPRegressor) -> tuple[LinearPlan, NDArray[np.float64]]:
    """The weight-space plan and each regressor's label noise variance (T, 3, 2): the white
    kernel's level, with and without the Student-t scale (the constant kernel's)."""
    check_is_fitted(model, "regressors_")
    if model.plan_ is None:
        raise ValueError(f"the {model.kernel} kernel has no weight-space form; the linear one has")
    params = [gpr.kernel_.get_params() for gpr in model.regressors_]
    white = np.array([p["k2__noise_level"] for p in params])
    scale = np.array([p["k1__k1__constant_value"] for p in params])
    return model.plan_, np.stack([white, white / scale], axis=-1).reshape(model.study.n_steps, 3, 2)


def _input_key(model: ATGPRegressor) -> tuple[int, int, str, str, str, str, bool]:
    return (id(model.chain_), id(model.study), model.features, model.angle_squares, model.prior, model.target,
            model.plan_ is not None)  # fmt: skip
