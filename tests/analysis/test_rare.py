"""Subset simulation and importance sampling against closed-form failure probabilities."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy import stats
from scipy.special import ndtr

from app.analysis.curve import CurvePoint
from app.analysis.rare import importance_sampling, subset_simulation

DIM = 10
Method = Callable[..., list[CurvePoint]]
METHODS = [subset_simulation, importance_sampling]


class Counted:
    """A response of standard normal factors that counts its evaluations."""

    def __init__(self, f: Callable[[NDArray[np.float64]], NDArray[np.float64]]) -> None:
        self.f, self.n = f, 0

    def __call__(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        self.n += len(u)
        return self.f(u)


def norm3(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """‖u[:3]‖: a connected failure region (outside a cylinder), P(Y > t) = chi(3).sf(t)."""
    return np.asarray(np.sqrt((u[:, :3] ** 2).sum(axis=1)))


def slabs(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """max |u_k|, k < 3: six disjoint failure regions, P(Y > t) = 1 − (1 − 2Φ(−t))³."""
    return np.asarray(np.abs(u[:, :3]).max(axis=1))


def slabs_pf(t: float) -> float:
    return float(1.0 - (1.0 - 2.0 * ndtr(-t)) ** 3)


def run(method: Method, f: Callable[[NDArray[np.float64]], NDArray[np.float64]], t: list[float], samples: int, seed: int) -> tuple[list[CurvePoint], int]:
    response = Counted(f)
    points = method(response, DIM, t, samples, seed, lambda: response.n)
    return points, response.n


@pytest.mark.parametrize("method", METHODS, ids=["subset", "is"])
def test_down_to_1e7_within_the_stated_error(method: Method) -> None:
    """One run for three tolerances, the rarest at Pf ≈ 1e-7, within the evaluation budget:
    each true Pf within 3 stated standard errors (a single run's 95 % interval misses one
    time in 20 or so; the repeated-runs test checks the interval itself)."""
    tolerances = [3.0, 4.5, 6.0]
    points, used = run(method, norm3, tolerances, 100_000, 1)
    assert used <= 100_000
    for t, p in zip(tolerances, points, strict=True):
        truth = float(stats.chi(3).sf(t))
        assert p.tolerance_mm == t and p.evaluations <= used
        assert p.cov is not None and p.cov < 0.5
        assert abs(p.pf - truth) <= 3 * p.cov * p.pf, (p, truth)
    assert 5e-8 < stats.chi(3).sf(6.0) < 2e-7


@pytest.mark.parametrize("method", METHODS, ids=["subset", "is"])
@pytest.mark.parametrize("case", ["connected", "disjoint"])
def test_stated_interval_and_cov_over_repeated_runs(method: Method, case: str) -> None:
    """40 independent runs at Pf ≈ 1e-4–1e-6: the interval holds the truth in most runs and
    the stated CoV is near the spread of the estimates. Subset simulation's (Au & Beck's,
    levels taken as independent) is known to be optimistic: measured 1.2–1.4× here."""
    f, t = (norm3, 5.0) if case == "connected" else (slabs, 4.5)
    truth = float(stats.chi(3).sf(t)) if case == "connected" else slabs_pf(t)
    estimates, covs, covered = [], [], 0
    for seed in range(40):
        (p,), _ = run(method, f, [t], 30_000, seed)
        estimates.append(p.pf)
        covs.append(p.cov)
        covered += p.pf_ci95[0] <= truth <= p.pf_ci95[1]
    empirical = float(np.std(estimates) / truth)
    stated = float(np.mean(covs))
    assert covered >= 32, (covered, empirical, stated)  # ≥ 80 % of 40 for a 95 % interval
    assert abs(np.mean(estimates) / truth - 1) < 3 * empirical / np.sqrt(40)  # no visible bias
    assert 0.6 < empirical / stated < (1.6 if method is subset_simulation else 1.3), (empirical, stated)


@pytest.mark.parametrize("method", METHODS, ids=["subset", "is"])
def test_unreachable_tolerance_gives_zero_with_an_upper_bound(method: Method) -> None:
    """Y ≤ 1 everywhere: at 2 nothing fails; Pf is 0, CoV undefined, the bound positive."""
    points, used = run(method, lambda u: np.tanh(np.abs(u[:, 0])), [0.5, 2.0], 20_000, 0)
    assert used <= 20_000
    reachable, beyond = points
    assert reachable.pf > 0 and reachable.cov is not None
    assert beyond.pf == 0.0 and beyond.cov is None and beyond.pf_ci95[0] == 0.0 < beyond.pf_ci95[1] < 1.0


@pytest.mark.parametrize("method", METHODS, ids=["subset", "is"])
def test_deterministic_per_seed(method: Method) -> None:
    a, _ = run(method, norm3, [4.0], 20_000, 5)
    b, _ = run(method, norm3, [4.0], 20_000, 5)
    c, _ = run(method, norm3, [4.0], 20_000, 6)
    assert a == b and a != c


@pytest.mark.parametrize("method", METHODS, ids=["subset", "is"])
def test_no_factor_is_refused(method: Method) -> None:
    with pytest.raises(ValueError, match="no uncertain column"):
        method(Counted(norm3), 0, [1.0], 1000, 0, lambda: 0)
