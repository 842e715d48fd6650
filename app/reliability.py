"""Deviation from the nominal trajectory, pass/fail, p_fail and Pf with its interval.

``p_fail`` is the probability that the *true* deviation at a step exceeds the tolerance
when the true position is distributed as the surrogate's predictive distribution,
``p ~ N(mean, diag(std²))``. Then ``‖p − nominal‖²`` is a quadratic form in independent
normals (a generalised non-central chi-square). Its tail is computed with Pearson's
three-moment approximation: match the first three cumulants of the quadratic form with a
shifted, scaled central chi-square, whose tail is the regularised incomplete gamma
function. It is exact for one axis, accurate to a few 1e-3 in absolute terms elsewhere
(tested against sampling), costs one ``gammaincc`` per step, and stays stable from
``std ≪ tolerance`` (the usual case: p_fail is then 0 or 1 but near the boundary) to
``std`` of the order of the tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import gammaincc

__all__ = ["FailureEstimate", "deviation_mm", "failure_probability", "p_fail", "step_pass"]

_Z95 = 1.959963984540054


def deviation_mm(position_mm: NDArray[np.floating], nominal_mm: NDArray[np.floating]) -> NDArray[np.float64]:
    """Euclidean distance of each step from the nominal one: (..., 10, 3) → (..., 10)."""
    return np.asarray(np.linalg.norm(np.asarray(position_mm) - nominal_mm, axis=-1), dtype=np.float64)


def step_pass(position_mm: NDArray[np.floating], nominal_mm: NDArray[np.floating], tolerance_mm: float) -> NDArray[np.bool_]:
    """True where a step's deviation is within the tolerance: (..., 10, 3) → (..., 10)."""
    return deviation_mm(position_mm, nominal_mm) <= tolerance_mm


def p_fail(
    mean_mm: NDArray[np.floating],
    std_mm: NDArray[np.floating],
    nominal_mm: NDArray[np.floating],
    tolerance_mm: float,
) -> NDArray[np.float64]:
    """P(‖p − nominal‖ > tolerance) for p ~ N(mean, diag(std²)), per step.

    Parameters
    ----------
    mean_mm, std_mm : ndarray of shape (..., 10, 3)
    nominal_mm : ndarray of shape (10, 3)
    tolerance_mm : float

    Returns
    -------
    p_fail : ndarray of shape (..., 10), in [0, 1].
    """
    mu = np.asarray(mean_mm, dtype=np.float64) - nominal_mm
    var = np.square(np.asarray(std_mm, dtype=np.float64))
    mu2 = np.square(mu)
    # Cumulants of Q = sum_k (mu_k + s_k z_k)^2.
    c1 = np.sum(var + mu2, axis=-1)
    c2 = 2.0 * np.sum(var * (var + 2.0 * mu2), axis=-1)
    c3 = 8.0 * np.sum(var * var * (var + 3.0 * mu2), axis=-1)
    r2 = float(tolerance_mm) ** 2
    certain = c3 <= 0.0  # zero variance on every axis: the position is known
    with np.errstate(divide="ignore", invalid="ignore"):
        beta = np.where(certain, 1.0, c3 / (4.0 * c2))
        nu = np.where(certain, 1.0, 8.0 * c2**3 / np.where(certain, 1.0, c3) ** 2)
        x = np.maximum((r2 - c1) / beta + nu, 0.0)
        tail = gammaincc(nu / 2.0, x / 2.0)
    exceeded = (np.sum(mu2, axis=-1) > r2).astype(np.float64)
    return np.asarray(np.clip(np.where(certain, exceeded, tail), 0.0, 1.0), dtype=np.float64)


@dataclass(frozen=True)
class FailureEstimate:
    """Failure count, Pf and R with a 95 % interval (Wilson score; SPEC's SE for large n)."""

    n: int
    failures: int

    @property
    def pf(self) -> float:
        return self.failures / self.n if self.n else 0.0

    @property
    def reliability(self) -> float:
        return 1.0 - self.pf

    @property
    def pf_ci95(self) -> tuple[float, float]:
        if self.n == 0:
            return (0.0, 1.0)
        n, p, z2 = self.n, self.pf, _Z95**2
        centre = (p + z2 / (2 * n)) / (1 + z2 / n)
        half = _Z95 * np.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
        return (max(0.0, float(centre - half)), min(1.0, float(centre + half)))

    def as_dict(self) -> dict[str, object]:
        return {
            "n": self.n,
            "failures": self.failures,
            "pf": self.pf,
            "reliability": self.reliability,
            "pf_ci95": list(self.pf_ci95),
        }


def failure_probability(trajectory_pass: NDArray[np.bool_]) -> FailureEstimate:
    """Crude Monte Carlo estimate from per-trajectory pass flags of shape (n,)."""
    flags = np.asarray(trajectory_pass, dtype=bool)
    return FailureEstimate(n=int(flags.size), failures=int(flags.size - np.count_nonzero(flags)))
