"""numpy's Φ and erf against scipy's: the same bits wherever measured, and the constants
p_fail precomputes."""

from __future__ import annotations

import numpy as np
import scipy.special
import scipy.stats

from app.domain import pfail
from app.domain.normal import erf, ndtr


def _ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance in units in the last place (doubles mapped to ordered integers)."""
    ia, ib = (np.where(v.view(np.int64) < 0, np.int64(-(2**63)) - v.view(np.int64), v.view(np.int64)) for v in (a, b))
    return np.abs(ia - ib)


def _points() -> np.ndarray:
    rng = np.random.default_rng(7)
    edges = [0.0, -0.0, 1.0, -1.0, np.sqrt(2.0), -np.sqrt(2.0), 8.0 * np.sqrt(2.0), 37.5, -37.5, 38.5, -38.5]
    return np.concatenate(
        [
            rng.uniform(-40.0, 40.0, 1_000_000),
            rng.normal(0.0, 3.0, 1_000_000),
            np.linspace(-40.0, 40.0, 400_001),
            np.nextafter(np.array(edges), np.inf),
            np.nextafter(np.array(edges), -np.inf),
            edges,
            [np.inf, -np.inf, 1e-300, -1e-300, 5e-324],
        ]
    )


def test_ndtr_and_erf_equal_scipy_to_the_last_bit() -> None:
    # Measured on 2.4 million points over [-40, 40] and the branch edges: 0 ulp apart.
    x = _points()
    for ours, theirs in ((ndtr, scipy.special.ndtr), (erf, scipy.special.erf)):
        got, want = ours(x), theirs(x)
        assert got.dtype == np.float64 and got.shape == x.shape
        assert int(_ulps(got, want).max()) == 0, ours.__name__


def test_nan_stays_nan_and_shapes_are_kept() -> None:
    assert np.isnan(ndtr(np.array([np.nan, 0.0]))[0]) and ndtr(np.array([np.nan, 0.0]))[1] == 0.5
    assert np.isnan(erf(np.array([np.nan]))).all()
    assert ndtr(np.zeros((2, 3))).shape == (2, 3) and ndtr(np.empty(0)).shape == (0,)
    assert float(ndtr(np.array(0.0))) == 0.5


def test_p_fail_constants_are_scipy_s_quantiles() -> None:
    assert float(-scipy.special.ndtri(pfail._EPS_SATURATED)) == pfail._X_NORMAL
    assert float(-scipy.special.ndtri(pfail._EPS_SATURATED / 2)) == pfail._X_NORMAL_HALF


def _chi3_isf(eps: float) -> float:
    """The least x with P(‖z‖ > x) ≤ eps by p_fail's own chi(3) tail (bisection to the last bit)."""
    lo, hi = 0.0, 40.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if float(pfail._chi3_sf(np.array(mid))) > eps:
            lo = mid
        else:
            hi = mid
    return hi


def test_p_fail_chi3_constants_are_its_tail_s_quantiles() -> None:
    for eps, x in ((pfail._EPS_SATURATED, pfail._X_CHI3), (pfail._EPS_SATURATED / 2, pfail._X_CHI3_HALF)):
        assert _chi3_isf(eps) == x
        assert float(pfail._chi3_sf(np.array(x))) <= eps < float(pfail._chi3_sf(np.array(np.nextafter(x, 0.0))))
        assert abs(float(scipy.stats.chi.isf(eps, 3)) - x) <= 1e-12 * x
