"""Crude Monte Carlo Pf against tolerance: one pass, direct counts, intervals, the default grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.analysis.curve import default_tolerances, lognormal_interval, mc_curve, mc_point
from app.analysis.response import MaxDeviation, WorkLimitExceeded
from app.domain.failure import FailureEstimate
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import FactorSpace, sample_dh

from .helpers import exact_model


def test_counts_equal_direct_counts_and_do_not_depend_on_the_chunk() -> None:
    model = exact_model(SPEC_STUDY)
    n, seed = 9_000, 4
    dh = sample_dh(n, seed, study=SPEC_STUDY)
    y = np.linalg.norm(SPEC_STUDY.forward_kinematics(dh) - model.nominal_mm, axis=-1).max(axis=1)
    tolerances = [1.6, 0.5, 1.35, 1.0, 10.0]  # any order; the points follow it
    points = mc_curve(MaxDeviation(model, chunk=2_500), tolerances, n, seed)
    assert [p.tolerance_mm for p in points] == tolerances
    for p in points:
        failures = int(np.count_nonzero(y > p.tolerance_mm))
        assert p.pf == failures / n and p.method == "mc" and p.evaluations == n
        assert p.pf_ci95 == FailureEstimate(n, failures).pf_ci95
        if failures:
            assert p.cov == pytest.approx(math.sqrt((1 - p.pf) / (n * p.pf)), rel=1e-12)
        else:
            assert p.cov is None and p.pf_ci95[0] == 0.0 < p.pf_ci95[1]
    assert points == mc_curve(MaxDeviation(model, chunk=65_536), tolerances, n, seed)


def test_a_step_at_the_tolerance_passes() -> None:
    """Failure is strictly beyond: Y == τ passes, as step_pass does."""
    model = exact_model(SPEC_STUDY)
    response = MaxDeviation(model)
    y = float(response.of_dh(sample_dh(1, 0, study=SPEC_STUDY))[0])
    assert mc_curve(response, [y], 1, 0)[0].pf == 0.0
    assert mc_curve(response, [np.nextafter(y, 0.0)], 1, 0)[0].pf == 1.0


def test_response_of_factor_draws_matches_the_exact_kinematics() -> None:
    model = exact_model(SPEC_STUDY)
    space = FactorSpace(SPEC_STUDY)
    u = np.random.default_rng(0).standard_normal((100, space.dim))
    response = MaxDeviation(model, chunk=30)
    y = response(u)
    dev = np.linalg.norm(SPEC_STUDY.forward_kinematics(space.to_dh(u)) - model.nominal_mm, axis=-1)
    np.testing.assert_allclose(y, dev.max(axis=1), rtol=1e-14)
    assert response.evaluations == 100
    response.watch_mm = float(np.median(y))
    response(u)
    failed = y > response.watch_mm
    assert response.design_radius == pytest.approx(np.sqrt((u[failed] ** 2).sum(axis=1)).min())


def test_deadline() -> None:
    response = MaxDeviation(exact_model(SPEC_STUDY), deadline=0.0)  # long past
    with pytest.raises(WorkLimitExceeded):
        mc_curve(response, [1.0], 10, 0)


def test_default_grid_and_intervals() -> None:
    grid = default_tolerances(1.35)
    assert len(grid) == 25 and 1.35 in grid and grid == sorted(grid)
    assert grid[0] == pytest.approx(0.675) and grid[-1] == pytest.approx(2.7)
    lo, hi = lognormal_interval(1e-6, 0.1)
    assert lo < 1e-6 < hi and math.isclose(lo * hi, 1e-12, rel_tol=1e-12)
    assert mc_point(1.0, 100, 0).cov is None
