"""p_fail against sampling and closed forms."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy import stats
from scipy.special import ndtr

from app.domain.pfail import p_fail

TOL = 1.35
ORIGIN = np.zeros(3)

# p_fail's accuracy. Measured while building it, on 9,800 random unsaturated steps against
# order-32/40 quadrature or a 262,144-direction integral: worst 5.3e-5 (Gauss–Hermite path),
# 9.6e-5 (order-16 path), 3.7e-4 (directional path). Against 10⁶ draws per regime below the
# worst difference found was 8.1e-4 at 1.6 standard errors (sampling noise), and against the
# isotropic closed form 2.6e-4. Asserted here with margin:
P_FAIL_BOUND = 1e-3
# against closed forms (isotropic std, a single uncertain axis), where only the
# Gauss–Hermite / directional error enters:
P_FAIL_EXACT_BOUND = 5e-4


def _sampled(mean: NDArray[np.float64], std: NDArray[np.float64], n: int, seed: int) -> tuple[float, float]:
    """Crude Monte Carlo P(‖p‖ > TOL), p ~ N(mean, diag(std²)); its standard error."""
    rng = np.random.default_rng(seed)
    p = mean + std * rng.standard_normal((n, 3))
    pf = float(np.mean(np.einsum("ij,ij->i", p, p) > TOL * TOL))
    return pf, float(np.sqrt(max(pf * (1 - pf), 1.0 / n) / n))


def _isotropic_exact(d: float, sigma: float, r: float) -> float:
    """P(‖p‖ > r) for p ~ N(μ, σ² I₃), ‖μ‖ = d > 0 (the 3-D non-central chi closed form)."""
    a, b = (r - d) / sigma, (r + d) / sigma
    pdf = stats.norm.pdf
    return float(1.0 - (ndtr(a) - ndtr(-b) - sigma / d * (pdf(a) - pdf(b))))


# --- p_fail against sampling -------------------------------------------------------------------

REGIMES = {
    # name: (mean − nominal, std)
    "std << tol, just inside": ([0.0, 1.33, 0.0], [0.01, 0.01, 0.01]),
    "std << tol, just outside": ([0.7, 0.7, 0.8], [0.02, 0.005, 0.01]),
    "std << tol, on the boundary": ([1.35 / np.sqrt(3)] * 3, [0.03, 0.03, 0.03]),
    "std ~ tol, isotropic": ([0.5, 0.2, 0.1], [0.9, 0.9, 0.9]),
    "std ~ tol, anisotropic": ([0.5, 0.2, 0.1], [0.3, 0.6, 0.9]),
    "needle across the sphere (Pearson: 0.646)": ([1.34, 0.1, 0.0], [0.01, 0.01, 0.3]),
    "slab: one axis nearly exact": ([-0.12, 0.617, -0.687], [0.669, 0.004, 0.415]),
    "one axis exactly known": ([-0.76, -0.611, 0.274], [0.652, 0.0, 0.652]),
    "mean at nominal, isotropic": ([0.0, 0.0, 0.0], [0.5, 0.5, 0.5]),
    "mean at nominal, anisotropic": ([0.0, 0.0, 0.0], [0.56, 0.04, 0.95]),
    "mean at nominal, huge std": ([0.0, 0.0, 0.0], [4.7, 0.17, 4.3]),
    "far outside, broad": ([1.2, 1.3, 0.1], [0.74, 0.74, 0.74]),
}


@pytest.mark.parametrize("name", list(REGIMES))
def test_p_fail_matches_sampling(name: str) -> None:
    mean, std = (np.array(v, dtype=np.float64) for v in REGIMES[name])
    got = float(p_fail(mean[None], std[None], ORIGIN, TOL)[0])
    sampled, se = _sampled(mean, std, 1_000_000, seed=sum(map(ord, name)))
    assert abs(got - sampled) <= P_FAIL_BOUND + 4 * se, (name, got, sampled, se)


def test_the_needle_case_to_its_reference() -> None:
    """The case Pearson's approximation got wrong (0.646): reference 0.709950, from a
    262,144-direction integral and adaptive quadrature agreeing to 5e-7."""
    got = float(p_fail(np.array([[1.34, 0.1, 0.0]]), np.array([[0.01, 0.01, 0.3]]), ORIGIN, TOL)[0])
    assert abs(got - 0.709950) <= 1e-4


def test_p_fail_over_random_regimes_against_sampling() -> None:
    """Random means and stds (each case sampled 200,000 times); the worst error is reported."""
    rng = np.random.default_rng(7)
    n_cases, n_draws = 40, 200_000
    direction = rng.normal(size=(n_cases, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    std = np.exp(rng.uniform(np.log(0.005), np.log(0.8), (n_cases, 1))) * np.exp(
        rng.normal(0, 0.7, (n_cases, 3))
    )
    spread = np.sqrt(np.sum((direction * std) ** 2, axis=1))
    mean = direction * np.maximum(TOL + rng.uniform(-3, 3, n_cases) * spread, 0.0)[:, None]
    got = p_fail(mean, std, ORIGIN, TOL)
    worst = 0.0
    for i in range(n_cases):
        sampled, se = _sampled(mean[i], std[i], n_draws, seed=100 + i)
        assert abs(got[i] - sampled) <= P_FAIL_BOUND + 4 * se, (i, mean[i], std[i], got[i], sampled)
        worst = max(worst, abs(got[i] - sampled) - 4 * se)
    assert worst <= P_FAIL_BOUND


# --- p_fail against closed forms ---------------------------------------------------------------


@pytest.mark.parametrize("sigma", [0.003, 0.03, 0.2, 0.6, 1.5])
def test_p_fail_isotropic_closed_form(sigma: float) -> None:
    d = np.linspace(0.05, 3.0, 60)
    direction = np.array([0.48, -0.6, 0.64])
    mean = d[:, None] * direction / np.linalg.norm(direction)
    got = p_fail(mean, np.full_like(mean, sigma), ORIGIN, TOL)
    exact = np.array([_isotropic_exact(float(di), sigma, TOL) for di in d])
    assert np.abs(got - exact).max() <= P_FAIL_EXACT_BOUND


@pytest.mark.parametrize("sigma", [0.2, 0.7, 2.0])
def test_p_fail_mean_at_nominal_is_chi_square(sigma: float) -> None:
    got = float(p_fail(np.zeros((1, 3)), np.full((1, 3), sigma), ORIGIN, TOL)[0])
    assert abs(got - stats.chi2.sf((TOL / sigma) ** 2, 3)) <= P_FAIL_EXACT_BOUND


def test_p_fail_single_uncertain_axis_is_exact_normal() -> None:
    rng = np.random.default_rng(3)
    mean = rng.uniform(-1.5, 1.5, (200, 3))
    std = np.zeros((200, 3))
    std[:, 1] = rng.uniform(0.01, 1.0, 200)
    h2 = TOL**2 - mean[:, 0] ** 2 - mean[:, 2] ** 2
    h = np.sqrt(np.maximum(h2, 0.0))
    inside = np.where(h2 > 0, ndtr((h - mean[:, 1]) / std[:, 1]) - ndtr((-h - mean[:, 1]) / std[:, 1]), 0.0)
    assert np.abs(p_fail(mean, std, ORIGIN, TOL) - (1.0 - inside)).max() <= 1e-6


# --- exact and saturated cases, shapes ---------------------------------------------------------


def test_zero_std_is_exactly_zero_or_one() -> None:
    mean = np.array([[1.0, 0.0, 0.0], [1.35, 0.0, 0.0], [1.36, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 0.0]])
    got = p_fail(mean, np.zeros_like(mean), ORIGIN, TOL)
    assert got.tolist() == [0.0, 0.0, 1.0, 1.0, 0.0]  # the boundary itself passes, as in step_pass


def test_far_from_the_boundary_is_saturated_exactly() -> None:
    mean = np.array([[0.3, 0.2, 0.1], [2.0, 1.0, 0.5], [0.0, 1.35 - 0.2, 0.0], [0.0, 1.35 + 0.2, 0.0]])
    std = np.full_like(mean, 0.01)
    assert p_fail(mean, std, ORIGIN, TOL).tolist() == [0.0, 1.0, 0.0, 1.0]


def test_exactly_known_axes_fold_into_the_radius() -> None:
    # z fixed at 1.3: the step fails unless x² + y² ≤ 1.35² − 1.3² ≈ 0.1325 (radius 0.364)
    mean = np.array([[0.0, 0.0, 1.3], [0.5, 0.0, 1.3], [0.0, 0.0, 1.36]])
    std = np.array([[0.05, 0.05, 0.0], [0.01, 0.01, 0.0], [1.0, 1.0, 0.0]])
    got = p_fail(mean, std, ORIGIN, TOL)
    r2 = TOL**2 - 1.3**2
    assert abs(got[0] - stats.chi2.sf(r2 / 0.05**2, 2)) <= P_FAIL_EXACT_BOUND  # central, 2-D isotropic
    assert got[1] == 1.0 and got[2] == 1.0


def test_shapes_broadcasting_and_bad_input() -> None:
    rng = np.random.default_rng(5)
    nominal = rng.normal(0.0, 100.0, (10, 3))
    mean = nominal + rng.normal(0.0, 0.8, (4, 10, 3))
    std = rng.uniform(0.01, 0.3, (4, 10, 3))
    got = p_fail(mean, std, nominal, TOL)
    assert got.shape == (4, 10)
    assert np.all((got >= 0.0) & (got <= 1.0))
    assert np.allclose(got[2], p_fail(mean[2], std[2], nominal, TOL), rtol=0, atol=1e-12)  # (10, 3) → (10,)
    assert p_fail(mean, 0.05, nominal, TOL).shape == (4, 10)  # a scalar std broadcasts
    one = p_fail(mean[0, 0], std[0, 0], nominal[0], TOL)
    assert one.shape == () and abs(float(one) - got[0, 0]) <= 1e-12
    assert p_fail(np.empty((0, 10, 3)), np.empty((0, 10, 3)), nominal, TOL).shape == (0, 10)
    bad = mean.copy()
    bad[1, 3, 0] = np.nan
    flagged = p_fail(bad, std, nominal, TOL)
    assert np.isnan(flagged[1, 3]) and np.isfinite(np.delete(flagged.ravel(), 13)).all()
    infinite = np.array([[np.inf, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    infinite_std = np.array([[0.1, 0.1, 0.1], [np.inf, 0.1, 0.1], [-np.inf, 0.0, 0.0]])
    assert np.isnan(p_fail(infinite, infinite_std, ORIGIN, TOL)).all()  # and no warning (pytest: errors)
    with pytest.raises(ValueError, match="last axis of 3"):
        p_fail(np.zeros((10, 2)), np.zeros((10, 2)), np.zeros((10, 2)), TOL)


def test_p_fail_is_monotone_in_the_tolerance() -> None:
    mean, std = np.array([[0.9, 0.5, -0.4]]), np.array([[0.2, 0.05, 0.4]])
    values = [float(p_fail(mean, std, ORIGIN, tol)[0]) for tol in np.linspace(0.5, 2.5, 21)]
    assert all(b <= a + 1e-6 for a, b in itertools.pairwise(values))
    assert values[0] > 0.99 and values[-1] < 0.01


def test_the_quick_exit_gives_what_the_whole_pass_gives(monkeypatch: pytest.MonkeyPatch) -> None:
    """Up to 64 steps p_fail first tries the two cheapest bounds alone (one trajectory costs a
    dozen vector operations then); every value must be what the whole pass computes, bit for
    bit, whether the exit decides the steps or not (zero, tiny, huge, NaN and infinite stds,
    means near and on the boundary)."""
    from app.domain import pfail

    rng = np.random.default_rng(0)
    decided = 0
    for _ in range(3000):
        n = int(rng.integers(1, 13))
        nominal = rng.normal(0, 300, (n, 3))
        mean = nominal + rng.normal(0, rng.choice([0.3, 1.0, 1.34, 1.4, 3.0]), (n, 3))
        std = np.abs(rng.normal(0, 10 ** rng.uniform(-7, 0.5), (n, 3)))
        if rng.random() < 0.05:
            std[rng.integers(n), rng.integers(3)] = 0.0
        if rng.random() < 0.03:
            mean[0, 0] = rng.choice([np.nan, np.inf])
        if rng.random() < 0.03:
            std[0, 1] = rng.choice([np.nan, np.inf])
        tol = float(rng.choice([0.5, 1.0, TOL, 2.0]))
        quick = p_fail(mean, std, nominal, tol)
        with np.errstate(invalid="ignore", over="ignore"):
            decided += pfail._decided((mean - nominal).T, np.abs(std).T, tol * tol) is not None
        with monkeypatch.context() as patch:
            patch.setattr(pfail, "_QUICK_STEPS", 0)
            whole = p_fail(mean, std, nominal, tol)
        np.testing.assert_array_equal(quick, whole)
    assert 1000 < decided < 3000  # both ways were taken


# --- p_fail at extreme tolerances: far below the std, of its order, far above ------------------


@pytest.mark.parametrize("tolerance", [5e-324, 1e-300, 1e-100, 1e-12])
def test_a_tolerance_far_below_the_std_fails_at_once(tolerance: float) -> None:
    """The density bound decides it: exactly 1, as the isotropic closed form (1 − O(ρ³)) says."""
    mean = np.array([[2e-6, -1e-6, 3e-6], [0.0, 0.0, 0.0]])
    std = np.array([[4e-6, 9e-6, 6e-7], [1e-3, 1e-3, 1e-3]])
    np.testing.assert_array_equal(p_fail(mean, std, ORIGIN, tolerance), [1.0, 1.0])


def test_the_density_bound_decides_the_steps_the_others_leave_in_a_mixed_batch() -> None:
    """A batch where the same tolerance is far below some steps' std (only the density's
    bound over the ball decides them: exactly 1), far above others' (inside: exactly 0;
    outside: exactly 1), steps shuffled: each gets its bound's value."""
    rng = np.random.default_rng(3)
    kind = rng.integers(0, 3, 3000)  # 0: std ≫ tolerance, 1: inside, 2: far outside
    std = np.where(kind[:, None] == 0, 1.0, 1e-6) * rng.uniform(1.0, 2.0, (3000, 3))  # ball bound ≤ 2.6e-10
    mean = np.where(kind[:, None] == 2, 1.0, 0.0) * np.array([0.6, -0.48, 0.64]) + rng.normal(0, 1e-7, (3000, 3))
    got = p_fail(mean, std, ORIGIN, 1e-3)
    np.testing.assert_array_equal(got, np.where(kind == 1, 0.0, 1.0))


@pytest.mark.parametrize("ratio", [1e-3, 1e-2, 0.05, 0.2, 0.5, 1.0, 2.0, 4.0, 8.0])
def test_p_fail_from_far_below_to_above_the_std_isotropic_closed_form(ratio: float) -> None:
    """Tolerances from a thousandth of the std to eight times it, the means around the nominal
    in std units (the nominal trajectory of a trained bundle: deviation and std alike)."""
    sigma = 4e-6
    d = np.linspace(0.05, 4.0, 40) * sigma
    direction = np.array([0.48, -0.6, 0.64]) / np.linalg.norm([0.48, -0.6, 0.64])
    mean = d[:, None] * direction
    got = p_fail(mean, np.full_like(mean, sigma), ORIGIN, ratio * sigma)
    exact = np.array([_isotropic_exact(float(di), sigma, ratio * sigma) for di in d])
    assert np.abs(got - exact).max() <= 1e-5


def _sampled_at(mean: NDArray[np.float64], std: NDArray[np.float64], tol: float, n: int, seed: int) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    p = mean + std * rng.standard_normal((n, 3))
    pf = float(np.mean(np.einsum("ij,ij->i", p, p) > tol * tol))
    return pf, float(np.sqrt(max(pf * (1 - pf), 1.0 / n) / n))


def test_p_fail_at_tolerances_of_the_order_of_an_anisotropic_std_against_sampling() -> None:
    """The nominal trajectory's regime, anisotropic (one axis 17× narrower, as a trained
    bundle's first step), at tolerances from 0.1 to 10 times the std: crude Monte Carlo."""
    mean = np.array([1.35e-9, 2.467e-6, 4.015e-7])
    std = np.array([5.7e-7, 9.883e-6, 4.854e-6])
    for i, tol in enumerate((1e-6, 3e-6, 1e-5, 3e-5, 6e-5)):
        got = float(p_fail(mean[None], std[None], ORIGIN, tol)[0])
        sampled, se = _sampled_at(mean, std, tol, 1_000_000, 40 + i)
        assert abs(got - sampled) <= 1e-4 + 4 * se, (tol, got, sampled, se)


def test_random_steps_at_every_scale_of_tolerance_against_sampling() -> None:
    """Random anisotropic steps, tolerance from 1e-3 to 30 times their std."""
    rng = np.random.default_rng(11)
    n_cases = 30
    std = np.exp(rng.normal(0, 1.0, (n_cases, 3))) * 1e-5
    mean = rng.normal(size=(n_cases, 3)) * std * rng.uniform(0, 3, (n_cases, 1))
    ratio = np.exp(rng.uniform(np.log(1e-3), np.log(30), n_cases))
    tol = ratio * np.exp(np.log(std).mean(axis=1))
    for i in range(n_cases):
        got = float(p_fail(mean[i][None], std[i][None], ORIGIN, float(tol[i]))[0])
        sampled, se = _sampled_at(mean[i], std[i], float(tol[i]), 200_000, 200 + i)
        assert abs(got - sampled) <= 1e-4 + 4 * se, (i, ratio[i], got, sampled, se)


def test_a_tolerance_far_above_everything_passes_at_once() -> None:
    mean = np.array([[1.0, -2.0, 0.5]])
    np.testing.assert_array_equal(p_fail(mean, np.full((1, 3), 0.01), ORIGIN, 1e3), [0.0])


def test_a_steps_p_fail_does_not_depend_on_the_steps_beside_it() -> None:
    """Steps of every path (saturated, Gauss–Hermite of each order, directional, pfail_wide's
    two integrals) scored all at once and in slices of odd sizes: the same bits. The
    quadratures group their steps into blocks; a block's rows must not round apart."""
    rng = np.random.default_rng(23)
    n = 6000
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    std = np.exp(rng.uniform(np.log(0.002), np.log(3.0), (n, 1))) * np.exp(rng.normal(0, 0.8, (n, 3)))
    std[rng.random((n, 3)) < 0.05] = 0.0  # some axes exactly known
    spread = np.sqrt(np.sum((direction * std) ** 2, axis=1))
    mean = direction * np.maximum(TOL + rng.uniform(-3, 3, n) * spread, 0.0)[:, None]
    whole = p_fail(mean, std, ORIGIN, TOL)
    assert np.mean((whole > 1e-9) & (whole < 1 - 1e-9)) > 0.5  # most steps reach a quadrature
    for size in (1, 7, 333, 2049):
        parts = [p_fail(mean[i : i + size], std[i : i + size], ORIGIN, TOL) for i in range(0, n, size)]
        np.testing.assert_array_equal(np.concatenate(parts), whole, strict=True)
