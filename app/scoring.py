"""Scoring trajectories with a surrogate: the one path shared by the CLI, evaluator and service.

A :class:`ServedModel` is what every consumer holds: a fitted surrogate (a
:class:`Surrogate`), the bundle's identity and manifest, its study, the nominal trajectory
and the default tolerance. :func:`score` turns a batch of DH matrices into every per-step and per-trajectory figure the
product promises; :data:`OUTPUTS` is the one table of those figures (name, dtype, shape,
meaning), from which the JSON and NPZ encoders, the Open Inference Protocol tensors, the
OpenAPI response schemas and ``atgp score``'s file are all derived. The orientation
outputs (``rotvec_deg``, ``rotvec_std_deg``, ``rotation_deg``) belong to studies with an
orientation tolerance only: :func:`outputs_of` is the table of one study.

With an orientation tolerance a step fails when its position **or** its orientation is out
of tolerance. ``p_fail`` is then ``1 − (1 − p_position)(1 − p_rotation)``: the surrogate's
regressors are independent, so under its predictive distribution the position and the
rotation vector are independent Gaussians, and a step passes only when both stay inside
(``p_rotation`` is the same 3-D Gaussian integral as the position's, about a nominal of 0,
:func:`app.domain.pfail.p_fail`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from app.domain.failure import FailureEstimate, deviation_mm, failure_probability
from app.domain.pfail import p_fail
from app.domain.study import Study

__all__ = ["OUTPUTS", "Output", "Scores", "ServedModel", "Surrogate", "numbers_per_step", "outputs_of", "score"]


class Surrogate(Protocol):
    """What a fitted surrogate offers; :class:`app.learning.model.ATGPRegressor` is one.

    A surrogate may also offer ``predict_one(dh)``: ``predict(dh, return_std=True)`` for a
    single trajectory (dh of shape (1, T, C)), the same numbers at less cost; :func:`score`
    uses it when n = 1.
    """

    def predict(
        self, dh: NDArray[np.floating], return_std: bool = ...
    ) -> Any: ...  # (mean_mm, std_mm), each (n, T, 3), when return_std

    def out_of_domain(self, dh: NDArray[np.floating]) -> NDArray[np.bool_]: ...  # (n,)

    def fallback(
        self, dh: NDArray[np.floating]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...  # physics mean and std where out of domain

    # A study with an orientation tolerance: the rotation vectors' mean and std (deg), (n, T, 3).
    def predict_rotation(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...

    def fallback_rotation(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...


@dataclass(frozen=True)
class Output:
    """One per-trajectory output of :func:`score`.

    ``name`` is the same everywhere: the :class:`Scores` attribute, the JSON field, the NPZ
    member, the OIP tensor and the key in ``atgp score``'s file. ``dims`` is the shape in
    terms of ``"n"`` (trajectories) and ``"T"`` (the study's steps).
    """

    name: str
    dtype: Literal["float64", "bool"]
    dims: tuple[Literal["n", "T", 3], ...]
    meaning: str
    minimum: float | None = None
    maximum: float | None = None
    orientation: bool = False  # only for a study with an orientation tolerance

    def shape(self, n: int, n_steps: int) -> tuple[int, ...]:
        """The shape for n trajectories of T steps."""
        return tuple(n if d == "n" else n_steps if d == "T" else int(d) for d in self.dims)

    @property
    def numpy_dtype(self) -> type[np.float64] | type[np.bool_]:
        return np.float64 if self.dtype == "float64" else np.bool_


OUTPUTS: tuple[Output, ...] = (
    Output("mean_mm", "float64", ("n", "T", 3), "Predicted end-effector position (x, y, z) per step, mm."),
    Output("std_mm", "float64", ("n", "T", 3), "Predictive standard deviation per step and axis, mm.", 0.0),
    Output("deviation_mm", "float64", ("n", "T"), "‖mean − nominal‖ per step, mm.", 0.0),
    Output(
        "rotvec_deg",
        "float64",
        ("n", "T", 3),
        "Predicted rotation vector of R_nominalᵀ · R per step (axis × angle, deg, in the nominal tool frame).",
        orientation=True,
    ),
    Output("rotvec_std_deg", "float64", ("n", "T", 3), "Its predictive standard deviation, deg.", 0.0, orientation=True),
    Output(
        "rotation_deg", "float64", ("n", "T"), "‖rotvec_deg‖: the predicted orientation deviation, deg.", 0.0,
        orientation=True,
    ),
    Output(
        "p_fail",
        "float64",
        ("n", "T"),
        "P(true deviation > tolerance) per step under the predictive distribution (with an orientation "
        "tolerance: P(position or orientation out of tolerance)).",
        0.0,
        1.0,
    ),
    Output(
        "step_pass",
        "bool",
        ("n", "T"),
        "deviation_mm ≤ tolerance_mm at this step (and rotation_deg ≤ orientation_tolerance_deg, when the study has one).",
    ),
    Output("trajectory_pass", "bool", ("n",), "Every step passes."),
    Output(
        "out_of_domain",
        "bool",
        ("n",),
        "An input lies outside the model's training domain: its figures cannot be trusted.",
    ),
)


def numbers_per_step(study: Study) -> int:
    """How many numbers a study's scores hold per trajectory and step (9 for SPEC's; 16
    with an orientation tolerance): what a trajectory's answer grows by with T."""
    return sum(3 if 3 in o.dims else 1 for o in outputs_of(study) if "T" in o.dims)


def outputs_of(study: Study) -> tuple[Output, ...]:
    """The outputs of a study's scores: :data:`OUTPUTS`, less the orientation ones without an
    orientation tolerance."""
    return tuple(o for o in OUTPUTS if study.orientation or not o.orientation)


@dataclass(frozen=True)
class ServedModel:
    """A loaded, verified bundle ready to score."""

    name: str
    version: str
    surrogate: Surrogate
    nominal_mm: NDArray[np.float64]  # (T, 3)
    tolerance_mm: float
    manifest: dict[str, Any] = field(default_factory=dict)
    study: Study = field(kw_only=True)  # required: what the model is of, never assumed


@dataclass(frozen=True)
class Scores:
    """Per-step and per-trajectory results for n trajectories: one attribute per :data:`OUTPUTS`
    entry, plus the tolerance they were judged against."""

    tolerance_mm: float
    mean_mm: NDArray[np.float64]  # (n, T, 3)
    std_mm: NDArray[np.float64]  # (n, T, 3)
    deviation_mm: NDArray[np.float64]  # (n, T): ‖mean − nominal‖
    p_fail: NDArray[np.float64]  # (n, T)
    step_pass: NDArray[np.bool_]  # (n, T): deviation ≤ tolerance
    trajectory_pass: NDArray[np.bool_]  # (n,)
    out_of_domain: NDArray[np.bool_]  # (n,)
    # with an orientation tolerance (else None)
    rotvec_deg: NDArray[np.float64] | None = None  # (n, T, 3)
    rotvec_std_deg: NDArray[np.float64] | None = None  # (n, T, 3)
    rotation_deg: NDArray[np.float64] | None = None  # (n, T)
    orientation_tolerance_deg: float | None = None

    @property
    def summary(self) -> FailureEstimate:
        return failure_probability(self.trajectory_pass)


def score(model: ServedModel, dh: NDArray[np.floating], tolerance_mm: float | None = None) -> Scores:
    """Predict and classify DH matrices of shape (n, T, C) of the model's study.

    ``tolerance_mm`` defaults to the model's; it must be > 0. Values are not checked here
    (:meth:`app.domain.study.Study.check_dh` does, at every edge). One trajectory (n = 1)
    takes the surrogate's ``predict_one`` where it has one (the same numbers as ``predict``
    at a fraction of the cost): the service's single-trajectory route lives on it.
    """
    dh = np.asarray(dh, dtype=np.float64)
    shape = (model.study.n_steps, model.study.n_columns)
    if dh.ndim != 3 or dh.shape[1:] != shape:
        raise ValueError(f"dh must have shape (n, {shape[0]}, {shape[1]}), got {dh.shape}")
    tol = model.tolerance_mm if tolerance_mm is None else float(tolerance_mm)
    if not tol > 0:
        raise ValueError("tolerance_mm must be > 0")
    predict_one = getattr(model.surrogate, "predict_one", None) if len(dh) == 1 else None
    if predict_one is not None:
        mean, std = predict_one(dh)
    else:
        mean, std = model.surrogate.predict(dh, return_std=True)
    far = model.surrogate.out_of_domain(dh)
    if far.any():  # nothing learnt applies there: the DH model, with a wide std (app.learning.model)
        mean[far], std[far] = model.surrogate.fallback(dh[far])
    dev = deviation_mm(mean, model.nominal_mm)
    passed = dev <= tol
    fail = p_fail(mean, std, model.nominal_mm, tol)
    rotation: dict[str, Any] = {}
    if model.study.orientation:
        angle_tol = float(model.study.orientation_tolerance_deg or 0.0)
        rot_mean, rot_std = model.surrogate.predict_rotation(dh)
        if far.any():
            rot_mean[far], rot_std[far] = model.surrogate.fallback_rotation(dh[far])
        angle = deviation_mm(rot_mean, np.zeros(3))  # the norm, in deg
        passed &= angle <= angle_tol
        rot_fail = p_fail(rot_mean, rot_std, np.zeros((model.study.n_steps, 3)), angle_tol)
        fail = 1.0 - (1.0 - fail) * (1.0 - rot_fail)
        rotation = {"rotvec_deg": rot_mean, "rotvec_std_deg": rot_std, "rotation_deg": angle,
                    "orientation_tolerance_deg": angle_tol}  # fmt: skip
    return Scores(
        tolerance_mm=tol,
        mean_mm=mean,
        std_mm=std,
        deviation_mm=dev,
        p_fail=fail,
        step_pass=passed,
        trajectory_pass=np.asarray(passed.all(axis=1)),
        out_of_domain=far,
        **rotation,
    )
