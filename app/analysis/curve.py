"""Pf against tolerance by crude Monte Carlo: every tolerance from one pass of samples.

One pass over the study's sampler (the population ``atgp evaluate`` uses for the same
seed) computes each trajectory's largest deviation ``Y``
(:class:`app.analysis.response.MaxDeviation`) and counts, per chunk, how many exceed each
tolerance (one sort and a ``searchsorted`` per chunk: :func:`mc_chunk`, which draws its own
chunk, so an :class:`app.runs.cluster.Runner` can run it on a cluster's workers); the counts are
added in chunk order. Nothing of size ``samples`` is kept, so 10^8 samples take the memory
of one chunk.

Each tolerance gets :class:`CurvePoint`: Pf = failures / n, the Wilson 95 % interval
(:class:`app.domain.failure.FailureEstimate`) and the coefficient of variation
``√((1 − Pf) / (n Pf))`` (none when no sample failed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.analysis.response import MaxDeviation
from app.domain.failure import Z95, FailureEstimate
from app.domain.uncertainty import sample_dh_range
from app.runs.cluster import Chunk, InProcess, Runner, chunks
from app.scoring import ServedModel

__all__ = ["CurvePoint", "default_tolerances", "lognormal_interval", "mc_curve", "mc_point"]

GRID_POINTS = 25
GRID_SPAN = (0.5, 2.0)  # the default grid, as multiples of the study's tolerance


@dataclass(frozen=True)
class CurvePoint:
    """Pf at one tolerance, with its 95 % interval, coefficient of variation and cost."""

    tolerance_mm: float
    pf: float
    pf_ci95: tuple[float, float]
    cov: float | None  # None where it is undefined (Pf = 0)
    method: str  # "mc", "subset" or "is"
    evaluations: int  # surrogate evaluations of the run that gave this point

    def as_dict(self) -> dict[str, Any]:
        return {
            "tolerance_mm": self.tolerance_mm,
            "pf": self.pf,
            "pf_ci95": [self.pf_ci95[0], self.pf_ci95[1]],
            "cov": self.cov,
            "method": self.method,
            "evaluations": self.evaluations,
        }


def default_tolerances(study_tolerance_mm: float, points: int = GRID_POINTS) -> list[float]:
    """``points`` tolerances evenly spaced over [0.5, 2] × the study's, the study's among them."""
    grid = np.linspace(*GRID_SPAN, points) * study_tolerance_mm
    return sorted({*(float(f"{t:.6g}") for t in grid), float(study_tolerance_mm)})


def lognormal_interval(pf: float, cov: float) -> tuple[float, float]:
    """The 95 % interval of a positive estimator with coefficient of variation ``cov``,
    taken as log-normal: ``pf · exp(±1.96 σ)``, ``σ² = ln(1 + cov²)``."""
    sigma = math.sqrt(math.log1p(cov * cov))
    return (pf * math.exp(-Z95 * sigma), pf * math.exp(Z95 * sigma))


def mc_point(tolerance_mm: float, n: int, failures: int, evaluations: int | None = None) -> CurvePoint:
    """Crude Monte Carlo: Wilson interval, CoV √((1 − p) / (n p))."""
    est = FailureEstimate(n, failures)
    p = est.pf
    cov = math.sqrt((1.0 - p) / (n * p)) if failures else None
    return CurvePoint(
        float(tolerance_mm), p, est.pf_ci95, cov, "mc", n if evaluations is None else evaluations
    )


@dataclass(frozen=True)
class _Exceedances:
    """What crude Monte Carlo keeps of one chunk: trajectories beyond each tolerance, and the
    chunk's largest deviation with its DH matrix."""

    n: int
    counts: NDArray[np.int64]
    worst_mm: float
    worst_dh: NDArray[np.float64] | None


def mc_chunk(
    model: ServedModel,
    chunk: Chunk,
    seed: int,
    tolerances: NDArray[np.float64],
    exact: bool,
    size: int,
    output: str = "deviation",
    given: float | None = None,
) -> _Exceedances:
    """The per-chunk job of :func:`mc_curve`: trajectories ``chunk`` of ``seed``, their largest
    deviations (or rotations: ``output``, ``given`` as :class:`MaxDeviation`'s) and how many
    exceed each of the sorted ``tolerances``."""
    response = MaxDeviation(model, exact=exact, chunk=size, output=output, given=given)
    y = np.sort(response.of_dh(sample_dh_range(chunk.start, chunk.stop, seed, study=model.study)))
    counts = len(y) - np.searchsorted(y, tolerances, side="right")
    return _Exceedances(len(y), counts, response.worst_mm, response.worst_dh)


def mc_curve(
    response: MaxDeviation, tolerances: list[float], samples: int, seed: int, runner: Runner | None = None
) -> list[CurvePoint]:
    """Crude Monte Carlo Pf at every tolerance from ``samples`` trajectories of ``seed``, in
    chunks of ``response.chunk`` run by ``runner`` (default: this process) and added in order,
    so the counts and the largest deviation are the same on any runner."""
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    tol = np.asarray(tolerances, dtype=np.float64)
    order = np.argsort(tol)
    start = response.evaluations

    def add(failures: NDArray[np.int64], r: _Exceedances) -> NDArray[np.int64]:
        response.check_deadline()
        response.evaluations += r.n
        if r.worst_mm > response.worst_mm:
            response.worst_mm, response.worst_dh = r.worst_mm, r.worst_dh
        if response.progress is not None:
            response.progress(response.evaluations)
        return failures + r.counts

    runner = runner or InProcess(response.model)
    sorted_failures = runner.map_reduce(
        mc_chunk,
        chunks(samples, response.chunk),
        add,
        np.zeros(len(tol), dtype=np.int64),
        seed,
        tol[order],
        response.exact,
        response.chunk,
        response.output,
        response.given,
    )
    failures = np.empty_like(sorted_failures)
    failures[order] = sorted_failures
    used = response.evaluations - start
    return [mc_point(float(t), samples, int(k), used) for t, k in zip(tol, failures, strict=True)]
