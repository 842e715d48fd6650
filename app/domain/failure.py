"""Deviation from the nominal trajectory, pass/fail, and Pf with its interval.

The pass rule (:func:`step_pass`), ``p_fail`` (:mod:`app.domain.pfail`) and the Pf estimate
with its Wilson interval (:class:`FailureEstimate`) are one definition of failure, used
alike by the service, the evaluator, the reliability analysis and campaigns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["Z95", "FailureEstimate", "deviation_mm", "failure_probability", "step_pass"]

Z95 = 1.959963984540054  # the two-sided 95 % normal quantile, Φ⁻¹(0.975) ("1.96")


def deviation_mm(position_mm: NDArray[np.floating], nominal_mm: NDArray[np.floating]) -> NDArray[np.float64]:
    """Euclidean distance of each step from the nominal one: (..., T, 3) → (..., T).

    The sums of ``np.linalg.norm(delta, axis=-1)`` in its order, (x² + y²) + z², so the same
    bits, without its (..., T, 3) temporaries: a tenth of its time on a batch.
    """
    delta = np.asarray(position_mm, dtype=np.float64) - nominal_mm
    x, y, z = delta[..., 0], delta[..., 1], delta[..., 2]
    return np.asarray(np.sqrt(x * x + y * y + z * z), dtype=np.float64)


def step_pass(
    position_mm: NDArray[np.floating], nominal_mm: NDArray[np.floating], tolerance_mm: float
) -> NDArray[np.bool_]:
    """True where a step's deviation is within the tolerance: (..., T, 3) → (..., T)."""
    return deviation_mm(position_mm, nominal_mm) <= tolerance_mm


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
        n, p, z2 = self.n, self.pf, Z95**2
        centre = (p + z2 / (2 * n)) / (1 + z2 / n)
        half = Z95 * np.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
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
