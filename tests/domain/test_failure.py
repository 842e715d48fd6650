"""Deviation, pass/fail and FailureEstimate."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from app.domain.failure import FailureEstimate, deviation_mm, failure_probability, step_pass

# --- deviation and pass/fail -------------------------------------------------------------------


def test_deviation_and_step_pass_on_known_inputs() -> None:
    nominal = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    position = np.array([[[3.0, 4.0, 0.0], [1.0, 1.0, 2.35]], [[0.0, 0.0, 0.0], [1.0, 2.0, 1.0]]])
    dev = deviation_mm(position, nominal)
    assert dev.shape == (2, 2)
    assert np.allclose(dev, [[5.0, 1.35], [0.0, 1.0]])
    assert step_pass(position, nominal, 1.35).tolist() == [[False, True], [True, True]]  # ≤ passes
    assert step_pass(position, nominal, 1.0).tolist() == [[False, False], [True, True]]


def test_deviation_is_numpy_s_norm_bit_for_bit() -> None:
    rng = np.random.default_rng(4)
    position = rng.normal(0.0, 300.0, (2000, 10, 3))
    position[0, :4] = [[np.inf, 0, 0], [np.nan, 1, 1], [1e200, 1e200, 0], [1e-200, 0, 0]]
    nominal = rng.normal(0.0, 300.0, (10, 3))
    with np.errstate(over="ignore", invalid="ignore"):
        expected = np.linalg.norm(position - nominal, axis=-1)
        got = deviation_mm(position, nominal)
    np.testing.assert_array_equal(got, expected, strict=True)


# --- FailureEstimate ---------------------------------------------------------------------------


def test_failure_estimate_basics() -> None:
    est = failure_probability(np.array([True] * 986 + [False] * 14))
    assert (est.n, est.failures) == (1000, 14)
    assert est.pf == pytest.approx(0.014)
    assert est.reliability == pytest.approx(0.986)
    lo, hi = est.pf_ci95
    assert 0.0 <= lo < est.pf < hi <= 1.0
    assert (lo, hi) == pytest.approx((0.00836, 0.02337), abs=1e-4)  # Wilson 95 % for 14 / 1000
    d = est.as_dict()
    assert d["failures"] == 14 and d["pf_ci95"] == [lo, hi]


def test_wilson_interval_narrows_and_stays_in_bounds() -> None:
    widths = []
    for n in (10, 100, 1_000, 10_000, 100_000):
        est = FailureEstimate(n=n, failures=round(0.014 * n))
        lo, hi = est.pf_ci95
        assert 0.0 <= lo <= est.pf <= hi <= 1.0
        widths.append(hi - lo)
    assert all(b < a for a, b in itertools.pairwise(widths))
    for failures in (0, 5):  # all pass, all fail
        lo, hi = FailureEstimate(n=5, failures=failures).pf_ci95
        assert 0.0 <= lo <= hi <= 1.0
    assert FailureEstimate(n=5, failures=0).pf_ci95[0] == 0.0
    assert FailureEstimate(n=5, failures=5).pf_ci95[1] == 1.0


def test_failure_estimate_of_nothing() -> None:
    est = failure_probability(np.array([], dtype=bool))
    assert (est.n, est.failures, est.pf, est.reliability) == (0, 0, 0.0, 1.0)
    assert est.pf_ci95 == (0.0, 1.0)
