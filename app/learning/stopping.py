"""When the active loop may stop: its rules, their figures and thresholds.

Labels from the study's own FK (``prior: none``) cost microseconds and carry no noise: the
loop stops on its selection's own target, as it always has (``max_std``: every remaining
candidate's std below ``stop_std_mm``; ``u``: every U above ``stop_u``; ``max_error``: no
target, the budget).

Measured labels (``prior: dh``, the linear kernel) cost a tracker's time, and their noise
is learnt. There the rule is ``settled``: the loop stops when one more measurement is not
expected to change what the user is told (docs/design.md, "When the loop stops"):

``std_to_noise``
    the model's std of the true position, rms over the pool's candidates and outputs, in
    units of the measurement noise each regressor learnt, at most ``stop_std_to_noise``:
    what the model does not know has come down to what the tracker cannot resolve.
``flips``
    the expected share of the pool's pass/fail verdicts that measuring the trajectory the
    loop would pick next changes, at most ``stop_flips``. The next label moves every mean by
    a normal amount whose std is known before measuring
    (:func:`app.learning.prepared.one_more_label`); a trajectory's verdict
    changes when its largest deviation crosses the tolerance (steps taken as independent).
``pf_shift``
    the most that label is expected to move Pf on the pool (every flip the same way:
    ``flips`` again), at most ``stop_pf_shift`` times the half-width of Pf's 95 % interval.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from app.domain.failure import FailureEstimate, deviation_mm
from app.domain.study import Study
from app.learning.config import TrainConfig
from app.learning.model import ATGPRegressor
from app.learning.prepared import Prepared, noise_std_mm, one_more_label, predict_prepared

__all__ = ["Rule", "StopCheck", "check_selection_target", "check_settled", "stop_rule"]

Rule = Literal["max_std", "u", "max_error", "settled"]


@dataclass(frozen=True)
class StopCheck:
    """A rule's figures on one fit, the thresholds they are held to, and the verdict."""

    rule: Rule
    figures: dict[str, float]
    thresholds: dict[str, float]  # empty: the rule has no target (only the budget stops)
    met: bool

    @property
    def at_least(self) -> bool:
        """True where a figure must reach its threshold from below (U), else stay under it."""
        return self.rule == "u"

    @property
    def criterion(self) -> float:
        """One number for progress lines: the figure itself for a one-figure rule, and for
        ``settled`` the largest figure-to-threshold ratio (it stops at 1 or below)."""
        if self.rule != "settled":
            return next(iter(self.figures.values()))
        return float(np.max([self.figures[k] / self.thresholds[k] for k in self.thresholds]))  # NaN stays


def stop_rule(config: TrainConfig, model: ATGPRegressor) -> Rule:
    """``settled`` for measured labels on a model with a weight-space form, else the selection's."""
    if model.prior == "dh" and model.plan_ is not None:
        return "settled"
    return config.selection


def check_selection_target(config: TrainConfig, criterion: float, determined: bool) -> StopCheck:
    """The selection's own target on its criterion (the largest std, or the smallest U)."""
    if config.selection == "max_std":
        thresholds = {} if config.stop_std_mm is None else {"max_std_mm": config.stop_std_mm}
        met = config.stop_std_mm is not None and criterion < config.stop_std_mm
        return StopCheck("max_std", {"max_std_mm": criterion}, thresholds, determined and met)
    if config.selection == "u":
        thresholds = {} if config.stop_u is None else {"min_u": config.stop_u}
        met = config.stop_u is not None and criterion > config.stop_u
        return StopCheck("u", {"min_u": criterion}, thresholds, determined and met)
    return StopCheck("max_error", {"max_error_mm": criterion}, {}, False)


def check_settled(
    config: TrainConfig,
    model: ATGPRegressor,
    prepared: Prepared,
    study: Study,
    next_pick: int | None,
    determined: bool,
) -> StopCheck:
    """The ``settled`` rule on the prepared pool; ``next_pick`` indexes it (None: nothing left)."""
    mean, std = predict_prepared(model, prepared, mean=True, std=True)
    assert mean is not None and std is not None
    ratio = std / noise_std_mm(model)
    std_to_noise = float(np.sqrt(np.mean(np.square(ratio))))
    nominal, tolerance = study.nominal_trajectory_mm(), study.tolerance_mm
    deviation = deviation_mm(mean, nominal)
    passing = np.all(deviation <= tolerance, axis=1)
    estimate = FailureEstimate(len(passing), int(np.count_nonzero(~passing)))
    low, high = estimate.pf_ci95
    if next_pick is None:
        flips = float("nan")  # nothing left to measure: the pool decides, not the rule
    else:
        move = one_more_label(model, prepared, next_pick)
        flips = float(np.mean(_flip_probability(mean - nominal, deviation, move, tolerance, passing)))
    figures = {"std_to_noise": std_to_noise, "flips": flips, "pf_shift": flips}
    thresholds = {
        "std_to_noise": config.stop_std_to_noise,
        "flips": config.stop_flips,
        "pf_shift": config.stop_pf_shift * (high - low) / 2,
    }
    met = determined and all(figures[k] <= thresholds[k] for k in thresholds)  # NaN never meets
    return StopCheck("settled", figures, thresholds, met)


def _flip_probability(
    offset_mm: NDArray[np.float64],
    deviation: NDArray[np.float64],
    move_mm: NDArray[np.float64],
    tolerance_mm: float,
    passing: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """Per trajectory, the probability that its verdict changes when its mean moves by
    independent normals of std ``move_mm`` (n, T, 3): each step's deviation then moves, to
    first order, by a normal of std ‖(offset / deviation) ∘ move‖."""
    direction = np.divide(offset_mm, deviation[..., None], out=np.zeros_like(offset_mm), where=deviation[..., None] > 0)
    spread = np.sqrt(np.sum(np.square(direction * move_mm), axis=-1))
    margin = deviation - tolerance_mm
    z = np.divide(margin, spread, out=np.where(margin > 0, np.inf, -np.inf), where=spread > 0)
    pass_after = np.prod(1.0 - ndtr(z), axis=1)  # every step within the tolerance after the label
    return np.asarray(np.where(passing, 1.0 - pass_after, pass_after))
