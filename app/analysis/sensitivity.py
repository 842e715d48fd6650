"""Sobol indices of a trajectory's largest deviation, one factor per uncertain column.

A factor is an uncertain column of the study; a column drawn at every step is one factor
whose T variates move together (:meth:`app.domain.uncertainty.FactorSpace.variates`). The
indices are computed in the standard normal factor space: each variate is a bijective
function of its physical value, so the indices are those of the physical inputs.

Design (Saltelli 2010): two independent base samples A and B of n rows, and for each
factor i the matrix A_B^(i), A with factor i's variates taken from B: ``n (k + 2)``
evaluations for k factors. Estimators, with V the variance of the pooled A and B outputs:

- first order, Saltelli et al. (2010): ``S_i = mean(f_B (f_ABi − f_A)) / V``;
- total, Jansen (1999): ``S_Ti = mean((f_A − f_ABi)²) / (2 V)``.

Each is a ratio of sample means, so its 95 % interval comes from the delta method on the
joint sample covariance of the per-row terms (numerator, and the first two moments
making V): asymptotically exact, and no resampling. Outputs are centred on their pooled
mean first, which leaves the indices' expectations unchanged and shrinks the first-order
estimator's variance.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from app.domain.failure import Z95
from app.domain.uncertainty import FactorSpace
from app.errors import BadInput

__all__ = ["SobolIndices", "sobol_indices"]

CHUNK = 32768  # base rows drawn at a time
MAX_BASE = 1_000_000  # base rows at most: the outputs kept are (k + 2) floats a row

Response = Callable[[NDArray[np.float64]], NDArray[np.float64]]


@dataclass(frozen=True)
class SobolIndices:
    """First-order and total indices per factor, each with its 95 % interval."""

    factors: tuple[str, ...]
    first_order: NDArray[np.float64]
    total: NDArray[np.float64]
    first_order_ci95: NDArray[np.float64]  # (k, 2)
    total_ci95: NDArray[np.float64]  # (k, 2)
    base_samples: int
    evaluations: int
    variance: float  # of the output, mm²

    def as_dict(self) -> dict[str, object]:
        """The ``sensitivity`` section of reliability.json (the issue's fixed keys)."""

        def per(values: NDArray[np.float64]) -> dict[str, object]:
            return {
                f: (v.tolist() if np.ndim(v) else float(v)) for f, v in zip(self.factors, values, strict=True)
            }

        return {
            "output": "max_deviation_mm",
            "first_order": per(self.first_order),
            "total": per(self.total),
            "first_order_ci95": per(self.first_order_ci95),
            "total_ci95": per(self.total_ci95),
        }


def _ratio(
    numerator: NDArray[np.float64], m1: NDArray[np.float64], m2: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``mean(a_i) / (mean(m2) − mean(m1)²)`` per column i of ``numerator`` (n, k), and its
    delta-method standard error."""
    n = len(m1)
    a_bar, m1_bar, m2_bar = numerator.mean(axis=0), m1.mean(), m2.mean()
    v = m2_bar - m1_bar**2
    ratio = a_bar / v
    # gradient of a / (m2 − m1²) with respect to (a, m2, m1)
    g_a, g_m2, g_m1 = 1.0 / v, -ratio / v, 2.0 * ratio * m1_bar / v
    da, dm1, dm2 = numerator - a_bar, m1 - m1_bar, m2 - m2_bar
    lin = g_a * da + g_m2[None, :] * dm2[:, None] + g_m1[None, :] * dm1[:, None]
    se = np.sqrt((lin * lin).sum(axis=0) / (n - 1) / n)
    return ratio, se


def sobol_indices(response: Response, space: FactorSpace, base_samples: int, seed: int) -> SobolIndices:
    """First-order and total Sobol indices of ``response`` over the study's factors."""
    k = len(space.factors)
    if k == 0:
        raise BadInput(f"study {space.study.name} has no uncertain column: sensitivity needs at least one")
    if not 2 <= base_samples <= MAX_BASE:
        raise BadInput(f"sensitivity needs 2 to {MAX_BASE:,} base samples, got {base_samples}")
    n = base_samples
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x534F]))
    f_a, f_b, f_ab = np.empty(n), np.empty(n), np.empty((n, k))
    step = space.study.chunk(CHUNK)  # fewer rows for a long path
    for start in range(0, n, step):  # rows in chunks: only the outputs are kept
        rows = slice(start, min(start + step, n))
        a = rng.standard_normal((rows.stop - start, space.dim))
        b = rng.standard_normal(a.shape)
        f_a[rows], f_b[rows] = response(a), response(b)
        for i in range(k):
            cols = space.variates(i)
            mixed = a.copy()
            mixed[:, cols] = b[:, cols]
            f_ab[rows, i] = response(mixed)
    centre = 0.5 * (f_a.mean() + f_b.mean())
    f_a, f_b, f_ab = f_a - centre, f_b - centre, f_ab - centre
    m1 = 0.5 * (f_a + f_b)
    m2 = 0.5 * (f_a * f_a + f_b * f_b)
    first, first_se = _ratio(f_b[:, None] * (f_ab - f_a[:, None]), m1, m2)
    total, total_se = _ratio(0.5 * (f_a[:, None] - f_ab) ** 2, m1, m2)
    return SobolIndices(
        factors=space.factors,
        first_order=first,
        total=total,
        first_order_ci95=np.stack([first - Z95 * first_se, first + Z95 * first_se], axis=1),
        total_ci95=np.stack([total - Z95 * total_se, total + Z95 * total_se], axis=1),
        base_samples=n,
        evaluations=n * (k + 2),
        variance=float(m2.mean() - m1.mean() ** 2),
    )
