"""p_fail: the probability that a step's true deviation exceeds the tolerance.

The true position at a step is taken as distributed as the surrogate's predictive
distribution, ``p ~ N(mean, diag(std²))``, so ``p_fail`` is the tail of a generalised
non-central chi-square. It is evaluated as a 3-D Gaussian integral, not approximated by
moments; :func:`p_fail` states the method, its measured accuracy and its cost.

Most of that cost is avoided where rigorous bounds already decide a step; only the
undecided steps reach the quadrature here. Where the std is not small against the
tolerance, ``p_fail`` takes the exact, cheaper methods of :mod:`app.domain.pfail_wide`.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
from numpy.typing import NDArray

from app.domain.normal import ndtr
from app.domain.pfail_wide import p_fail_wide

__all__ = ["p_fail"]

# Notation: x = mean − nominal (3,), s = std (3,), t = tolerance², p_fail = P(‖x + s∘z‖² > t),
# z ~ N(0, I₃). Axes with s = 0 are folded into t first (t ← t − Σ x_k² over them).
#
# Exact conditioning. Pick a unit vector w (the gradient direction s∘x/‖s∘x‖) and write
# z = ζ w + η₁ u₁ + η₂ u₂ with (w, u₁, u₂) orthonormal. For fixed η the event is a quadratic
# inequality A ζ² + 2 B(η) ζ + C(η) ≤ 0 with A = ‖s∘w‖², B affine and C quadratic in η, so
# P(outside | η) = Φ(ζ₋) + Φ(−ζ₊) in closed form. The remaining 2-D Gaussian integral over
# η is a product Gauss–Hermite rule. Where the integrand provably has no kink for |η| ≤ 6
# (the discriminant B² − AC stays positive there; checked from the coefficients) the order
# along each principal axis uᵢ of C's quadratic part is chosen from the curvature
# κᵢ = Cᵢᵢ / B₀, the tolerance sphere's curvature seen at the scale of the std. Otherwise:
# order 16 if there is no kink for |η| ≤ 4, else (std comparable to the distance from the
# nominal: kinks in the bulk) a directional integral over 4,096 quasi-uniform directions
# in z-space with the exact radial chi(3) law, which has no such difficulty.
#
# All of that is for a std small against the tolerance: where it is not (the tolerance of the
# std's order or below it), app.domain.pfail_wide has exact, cheaper ways.

_EPS_SATURATED = 1e-9  # a step is 0 or 1 when a rigorous bound puts it within this
# Φ(−x) ≤ eps for x ≥ these: −Φ⁻¹(eps) and −Φ⁻¹(eps / 2), precomputed (scipy.special.ndtri;
# tests/domain/test_normal.py recomputes them).
_X_NORMAL = 5.9978070150076865
_X_NORMAL_HALF = 6.1094102048693975
_LOG_EPS = math.log(_EPS_SATURATED)


def _chi3_sf(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """P(‖z‖ > x) for z ~ N(0, I₃) (chi distribution with 3 degrees of freedom)."""
    x = np.maximum(x, 0.0)
    return np.asarray(2.0 * ndtr(-x) + np.sqrt(2.0 / np.pi) * x * np.exp(-0.5 * x * x), dtype=np.float64)


# P(‖z‖ > x) ≤ eps for x ≥ these: the least such x for eps and eps / 2, by bisection on
# _chi3_sf, precomputed (tests/domain/test_normal.py recomputes them): 45 ms of every start.
_X_CHI3 = 6.696362843407039
_X_CHI3_HALF = 6.801277717321589
_DISC = 6.0  # the smooth case must be kink-free for |η| ≤ this (mass outside: e^{-18})
# Gauss–Hermite order along each orthogonal axis from its curvature κᵢ = Cᵢᵢ / B₀, as
# (largest κ, order); chosen from measured errors (tests/test_reliability.py).
_ORDER_BANDS: tuple[tuple[float, int], ...] = (
    (0.01, 2), (0.06, 3), (0.2, 4), (0.3, 5), (0.65, 8), (1.0, 12), (3.0, 16),
)  # fmt: skip
_BAND_EDGES = np.array([k for k, _ in _ORDER_BANDS])
_BAND_ORDERS = np.array([n for _, n in _ORDER_BANDS] + [0])  # 0: beyond the bands
_DISC_HARD = 4.0  # otherwise, kink-free for |η| ≤ this (mass outside: e^{-8}): order _HARD_ORDER
_HARD_ORDER = 16
_CHEAP_NODES = 64  # Gauss–Hermite nodes up to which a smooth step stays on that rule
_N_DIRECTIONS = 4096  # as 2,048 lines through the mean
_CHUNK = 65536  # steps per block of the saturation pass
_QUICK_STEPS = 64  # up to this many steps, p_fail first tries the cheapest bounds alone (_decided)
_BLOCK_NODES = 1 << 16  # steps × nodes per block of a quadrature
_LOG_BALL = math.log(4.0 / 3.0 * math.pi) - 1.5 * math.log(2.0 * math.pi)  # log of (4/3)π (2π)^(-3/2)



@cache
def _rule(n1: int, n2: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Product Gauss–Hermite rule of orders (n1, n2) for the standard bivariate normal:
    [1, η₁, η₂] (3, K), [1, η₁, η₂, η₁², η₁η₂, η₂²] (6, K) and the weights (K,)."""
    x1, w1 = np.polynomial.hermite_e.hermegauss(n1)
    x2, w2 = np.polynomial.hermite_e.hermegauss(n2)
    e1, e2 = (a.ravel() for a in np.meshgrid(x1, x2, indexing="ij"))
    weights = np.outer(w1 / w1.sum(), w2 / w2.sum()).ravel()
    ones = np.ones_like(e1)
    return np.stack([ones, e1, e2]), np.stack([ones, e1, e2, e1 * e1, e1 * e2, e2 * e2]), weights


def _fibonacci_hemisphere(n: int) -> NDArray[np.float64]:
    """n quasi-uniform unit vectors with z > 0; with their opposites, 2n on the sphere."""
    i = np.arange(n) + 0.5
    z = 1.0 - i / n
    phi = np.pi * (1.0 + 5.0**0.5) * i
    rho = np.sqrt(1.0 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=-1)


_LINES = _fibonacci_hemisphere(_N_DIRECTIONS // 2)


def _dot(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Component-wise dot product of (3, m) arrays → (m,)."""
    return np.asarray(a[0] * b[0] + a[1] * b[1] + a[2] * b[2], dtype=np.float64)


def _unit_axis(index: NDArray[np.intp]) -> NDArray[np.float64]:
    return np.stack([index == k for k in range(3)]).astype(np.float64)


class _Conditioned:
    """Coefficients of the exact conditioning along w for m steps (x, s, of shape (3, m)).

    ``a`` = A (m,), ``b`` = [B₀, B₁, B₂] (m, 3) and ``c`` = [C₀, C₁, C₂, C₁₁, C₁₂, C₂₂] (m, 6)
    with B(η) = B₀ + B₁η₁ + B₂η₂ and C(η) = C₀ + C₁η₁ + C₂η₂ + C₁₁η₁² + C₁₂η₁η₂ + C₂₂η₂²;
    (u₁, u₂) are the principal axes of the quadratic part, so C₁₂ = 0 up to rounding.
    """

    def __init__(self, x: NDArray[np.float64], s: NDArray[np.float64], t: NDArray[np.float64]) -> None:
        v = s * x
        g = np.sqrt(_dot(v, v))
        # w: the gradient direction; where x ⟂ the uncertain axes, the widest axis
        w = np.where(g > 0, v / np.where(g > 0, g, 1.0), _unit_axis(np.argmax(s, axis=0)))
        e = _unit_axis(np.argmin(np.abs(w), axis=0))
        u1 = e - _dot(e, w) * w
        u1 /= np.sqrt(_dot(u1, u1))
        u2 = np.stack([w[1] * u1[2] - w[2] * u1[1], w[2] * u1[0] - w[0] * u1[2], w[0] * u1[1] - w[1] * u1[0]])
        a1, a2 = s * u1, s * u2
        angle = 0.5 * np.arctan2(2.0 * _dot(a1, a2), _dot(a1, a1) - _dot(a2, a2))
        cos, sin = np.cos(angle), np.sin(angle)
        u1, u2 = cos * u1 + sin * u2, cos * u2 - sin * u1
        p, a1, a2 = s * w, s * u1, s * u2
        self.a = _dot(p, p)
        self.b = np.stack([_dot(p, x), _dot(p, a1), _dot(p, a2)], axis=1)
        self.c = np.stack(
            [
                _dot(x, x) - t,
                2.0 * _dot(x, a1),
                2.0 * _dot(x, a2),
                _dot(a1, a1),
                2.0 * _dot(a1, a2),
                _dot(a2, a2),
            ],
            axis=1,
        )

    def orders(self) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.bool_]]:
        """Gauss–Hermite orders along u₁, u₂ (0: not smooth enough), and where the far root
        can be ignored.

        Smooth: on |η| ≤ _DISC the discriminant D = B² − AC stays > 0, so P(outside | η) is
        analytic there. Where moreover B > 0 and the far root −(B + √D)/A stays below −9
        (Φ < 1e-18), only the near root is evaluated.
        """
        b0, bn, c = self.b[:, 0], np.hypot(self.b[:, 1], self.b[:, 2]), self.c
        b_min = b0 - _DISC * bn
        half = 0.5 * c[:, 4]
        q_max = 0.5 * (c[:, 3] + c[:, 5]) + np.sqrt(0.25 * (c[:, 3] - c[:, 5]) ** 2 + half * half)
        c_max = c[:, 0] + _DISC * np.hypot(c[:, 1], c[:, 2]) + _DISC**2 * np.maximum(q_max, 0.0)
        d_min = np.maximum(np.abs(b0) - _DISC * bn, 0.0) ** 2 - self.a * c_max
        smooth = d_min > 0.0
        c_near = c[:, 0] + _DISC_HARD * np.hypot(c[:, 1], c[:, 2]) + _DISC_HARD**2 * np.maximum(q_max, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            kappa = np.maximum(np.abs(c[:, 3] / b0), np.abs(c[:, 5] / b0))
        self.kink_free_near = (np.maximum(np.abs(b0) - _DISC_HARD * bn, 0.0) ** 2 > self.a * c_near) & (
            kappa < _BAND_EDGES[-1]
        )
        far_root = -(b_min + np.sqrt(np.maximum(d_min, 0.0))) / self.a
        near_only = smooth & (b_min > 0.0) & (far_root <= -9.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            k1, k2 = np.abs(c[:, 3] / b0), np.abs(c[:, 5] / b0)
        n1 = _BAND_ORDERS[np.searchsorted(_BAND_EDGES, np.where(smooth, k1, np.inf))]
        n2 = _BAND_ORDERS[np.searchsorted(_BAND_EDGES, np.where(smooth, k2, np.inf))]
        beyond = (n1 == 0) | (n2 == 0)
        return np.where(beyond, 0, n1), np.where(beyond, 0, n2), near_only

    def p_fail(self, n1: int, n2: int, rows: NDArray[np.intp], *, near_only: bool) -> NDArray[np.float64]:
        """Gauss–Hermite orders (n1, n2) over η for the given rows."""
        lin, quad, weights = _rule(n1, n2)
        out = np.empty(len(rows))
        step = max(1, _BLOCK_NODES // len(weights))
        for start in range(0, len(rows), step):
            r = rows[start : start + step]
            a = self.a[r, None]
            b = np.einsum("mk,kn->mn", self.b[r], lin)
            c = np.einsum("mk,kn->mn", self.c[r], quad)
            d = b * b - a * c
            if near_only:  # P(outside | η) = Φ(−ζ₊), ζ₊ = −C / (B + √D)
                root = np.sqrt(np.maximum(d, 0.0), out=d)
                root += b
                p_out = ndtr(np.divide(c, np.maximum(root, 1e-300, out=root), out=c))
            else:  # both roots ζ±; no root: surely outside
                hit = d > 0.0
                root = np.sqrt(np.where(hit, d, 0.0))
                q = np.where(hit, -(b + np.copysign(root, b)), 1.0)
                z1, z2 = q / a, c / q
                p_out = np.where(hit, ndtr(-np.maximum(z1, z2)) + ndtr(np.minimum(z1, z2)), 1.0)
            out[start : start + step] = np.einsum("mn,n->m", p_out, weights)
        return out


def _directional(
    x: NDArray[np.float64], s: NDArray[np.float64], t: NDArray[np.float64]
) -> NDArray[np.float64]:
    """p_fail = 1 − E_u[P(x + s∘(R u) inside)], R ~ chi(3), u uniform on the sphere.

    Each of the 2,048 lines ±u through the mean meets the tolerance ball in an interval
    [r₁, r₂] of signed R (roots of a quadratic), and the two directions together hold
    F(r₂) − F(r₁), F(r) = (1 + sign(r) P(chi(3) ≤ |r|)) / 2. ``x``, ``s`` of shape (m, 3).
    """
    out = np.empty(len(x))
    step = max(1, _BLOCK_NODES // len(_LINES))
    for start in range(0, len(x), step):
        xs, ss, ts = x[start : start + step], s[start : start + step], t[start : start + step]
        su = ss[:, None, :] * _LINES[None]
        a = np.einsum("mnk,mnk->mn", su, su)
        b = np.einsum("mk,mnk->mn", xs, su)
        c = (np.einsum("mk,mk->m", xs, xs) - ts)[:, None]
        d = b * b - a * c
        hit = (d > 0.0) & (a > 0.0)
        root = np.sqrt(np.where(hit, d, 0.0))
        a_safe = np.where(a > 0.0, a, 1.0)
        r1, r2 = (-b - root) / a_safe, (-b + root) / a_safe
        # P(signed R in [r1, r2]) with P(0 ≤ R ≤ r) = (1 − chi3_sf(r)) / 2 on each side
        p_in = 0.5 * (np.sign(r2) * (1.0 - _chi3_sf(np.abs(r2))) - np.sign(r1) * (1.0 - _chi3_sf(np.abs(r1))))
        out[start : start + step] = 1.0 - np.where(hit, p_in, 0.0).mean(axis=1)
    return out



def _p_fail_unsaturated(
    x: NDArray[np.float64], s: NDArray[np.float64], t: NDArray[np.float64]
) -> NDArray[np.float64]:
    """p_fail of steps no bound decides; x, s of shape (3, m), zero-std axes folded into t.

    A smooth Gauss–Hermite rule of at most _CHEAP_NODES nodes is the cheapest exact way; the
    other steps take :func:`app.domain.pfail_wide.p_fail_wide` where it applies (a std not
    small against the tolerance), and what is left the order-16 rule or the directional
    integral."""
    cond = _Conditioned(x, s, t)
    n1, n2, near_only = cond.orders()
    out = np.empty(len(t))
    done = np.zeros(len(t), dtype=bool)
    wide = np.flatnonzero((n1 == 0) | (n1 * n2 > _CHEAP_NODES))
    if len(wide):
        values, taken = p_fail_wide(x[:, wide], s[:, wide], t[wide])
        out[wide[taken]] = values[taken]
        done[wide[taken]] = True
    key = (n1 * 64 + n2) * 2 + near_only
    for k in np.unique(key[(n1 > 0) & ~done]):
        rows = np.flatnonzero((key == k) & ~done)
        orders = int(k) // 2
        out[rows] = cond.p_fail(orders // 64, orders % 64, rows, near_only=bool(k % 2))
    hard = (n1 == 0) & ~done
    near = np.flatnonzero(hard & cond.kink_free_near)
    if len(near):
        out[near] = cond.p_fail(_HARD_ORDER, _HARD_ORDER, near, near_only=False)
    rest = np.flatnonzero(hard & ~cond.kink_free_near)
    if len(rest):
        out[rest] = _directional(x[:, rest].T, s[:, rest].T, t[rest])
    return out


def _saturation(
    x: NDArray[np.float64], s: NDArray[np.float64], r2: float
) -> tuple[
    NDArray[np.float64], NDArray[np.intp], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]
]:
    """Decide what a rigorous bound can for steps x = mean − nominal, s = |std| of shape (3, m).

    Returns p_fail (NaN where not decided or not finite), the undecided steps and their
    x and s with the zero-std axes folded into t (x zeroed there), and t.
    """
    fixed = s == 0.0
    if fixed.any():  # fold the exactly known axes into the radius
        t = r2 - np.where(fixed, x * x, 0.0).sum(axis=0)
        x = np.where(fixed, 0.0, x)
    else:
        t = np.full(x.shape[1], r2)
    d2 = _dot(x, x)
    v = s * x
    g = np.sqrt(_dot(v, v))  # ‖s∘x‖
    s_max = np.maximum(np.maximum(s[0], s[1]), s[2])
    finite = np.isfinite(d2 + g + s_max + t)  # NaN or inf anywhere in x or s reaches one of these
    d, rho = np.sqrt(d2), np.sqrt(np.maximum(t, 0.0))
    # Each bound ≤ eps. Outside (d > ρ): P(in) ≤ P(x̂·(s∘z) ≤ ρ − d) = Φ((ρ − d) d / g).
    # Inside: P(out) ≤ P(‖z‖ ≥ (ρ − d) / s_max), and, splitting ‖x + s∘z‖² = d² + 2x·(s∘z) + ‖s∘z‖²,
    # P(out) ≤ Φ(−α(ρ² − d²) / 2g) + P(‖z‖² ≥ (1 − α)(ρ² − d²) / s_max²) for any α in [0, 1].
    # Far below the std: P(in) ≤ (4/3)πρ³ (2π)^(-3/2) / Π s, the density's maximum over the
    # ball; where that is ≤ eps the step fails (a tolerance of 5e-324 mm is decided at once).
    surely_out = (t < 0.0) | ((d > rho) & ((d - rho) * d >= _X_NORMAL * g))
    surely_in = (d <= rho) & (
        ((rho - d) >= _X_CHI3 * s_max) | ((t - d2) >= 2.0 * _X_NORMAL_HALF * g + (_X_CHI3_HALF * s_max) ** 2)
    )
    # The ball's bound only where the others decide nothing: P(in) ≤ eps and P(out) ≤ eps
    # cannot both hold, and its four logarithms were a fifth of this pass.
    rest = np.flatnonzero(~(surely_out | surely_in))
    if len(rest):
        t_r, s_r = t[rest], s[:, rest]
        with np.errstate(divide="ignore"):
            log_ball = _LOG_BALL + 1.5 * np.log(np.maximum(t_r, 0.0)) - (np.log(s_r[0]) + np.log(s_r[1]) + np.log(s_r[2]))
        surely_out[rest[log_ball <= _LOG_EPS]] = True
    out = np.where(surely_out, 1.0, np.where(surely_in, 0.0, np.nan))
    out[~finite] = np.nan
    todo = np.flatnonzero(finite & ~surely_out & ~surely_in)
    return out, todo, x[:, todo], s[:, todo], t[todo]


def _decided(x: NDArray[np.float64], s: NDArray[np.float64], r2: float) -> NDArray[np.float64] | None:
    """p_fail of steps x = mean − nominal, s = |std| of shape (3, m) when the two cheapest
    bounds of :func:`_saturation` decide every one of them, else None.

    Each quantity is computed exactly as :func:`_saturation` computes it, so a step decided
    here gets the value it would get there. A single trajectory then costs about fifteen
    vector operations instead of the whole pass with its bookkeeping.
    """
    if not (s > 0.0).all():  # a zero std folds its axis into the radius (and NaN fails too)
        return None
    d2 = _dot(x, x)
    v = s * x
    g = np.sqrt(_dot(v, v))
    s_max = np.maximum(np.maximum(s[0], s[1]), s[2])
    if not np.isfinite(d2 + g + s_max + r2).all():
        return None
    d, rho = np.sqrt(d2), math.sqrt(r2)
    surely_out = (d > rho) & ((d - rho) * d >= _X_NORMAL * g)
    surely_in = (d <= rho) & ((rho - d) >= _X_CHI3 * s_max)
    if not (surely_out | surely_in).all():
        return None
    return surely_out.astype(np.float64)


def p_fail(
    mean_mm: NDArray[np.floating],
    std_mm: NDArray[np.floating],
    nominal_mm: NDArray[np.floating],
    tolerance_mm: float,
) -> NDArray[np.float64]:
    """P(‖p − nominal‖ > tolerance) for p ~ N(mean, diag(std²)), per step.

    Method: the 3-D Gaussian integral itself, not a moment approximation. A step that a
    rigorous bound puts within 1e-9 of 0 or 1 gets 0 or 1 (with std ≪ tolerance, most
    steps; with tolerance ≪ std, the density's bound over the ball). Where the std is not
    small against the tolerance, :mod:`app.domain.pfail_wide`: a closed form for a small
    ball, the inverse Laplace transform of the CDF (fixed Talbot rule), or Gauss–Hermite on
    the narrow axes with that inverse on the others. For the rest the deviation along the
    gradient direction is integrated exactly (a quadratic inequality: two normal CDFs) and
    the two orthogonal directions by Gauss–Hermite quadrature whose order follows the
    curvature of the tolerance sphere at the scale of the std; where that integrand can
    have a kink in the bulk a directional integral over 4,096 quasi-uniform directions
    with the exact radial chi(3) law is used instead. Axes with zero std are
    folded into the radius exactly; zero std on every axis gives exactly 0 or 1 (the
    boundary passes, as in :func:`step_pass`); a non-finite input gives NaN.

    Accuracy, measured on 9,800 random unsaturated steps (std 1e-3…1 mm, isotropic to
    strongly anisotropic, some zero, mean near and far from the boundary and at the
    nominal; tolerance 1.35) against order-32/40 quadrature or a 262,144-direction
    integral: worst absolute error 5.3e-5 on the Gauss–Hermite path, 9.6e-5 on the
    order-16 path, 3.7e-4 on the directional path; ≤ 1e-9 from saturation; 9.5e-6 and
    2.1e-5 on pfail_wide's two integrals (its docstring).
    ``tests/domain/test_pfail.py`` checks it against sampling and closed forms. (A
    three-moment approximation is off by up to 0.068 on such steps: why the integral.)

    Cost: a few vector operations per saturated step (up to 64 steps that the cheapest
    bounds all decide, one trajectory's worth, skip the rest of the pass), 20–180 complex
    nodes per step of pfail_wide, 4–256 quadrature nodes (one normal CDF each) per other
    unsaturated one, 2,048 lines per directional one (now rare: what pfail_wide leaves).
    ``bench/bench_tolerance.py`` times a batch at tolerances from 5e-324 to 1e3 mm.

    Parameters
    ----------
    mean_mm, std_mm : ndarray of shape (..., T, 3)
    nominal_mm : ndarray of shape (T, 3)
    tolerance_mm : float

    Returns
    -------
    p_fail : ndarray of shape (..., 10), in [0, 1].
    """
    mean = np.asarray(mean_mm, dtype=np.float64)
    std = np.asarray(std_mm, dtype=np.float64)
    nominal = np.asarray(nominal_mm, dtype=np.float64)
    r2 = float(tolerance_mm) ** 2
    few = mean.size <= 3 * _QUICK_STEPS and mean.shape[-1:] == (3,)
    if few and std.shape == mean.shape and nominal.shape in (mean.shape, mean.shape[-2:]):
        with np.errstate(invalid="ignore", over="ignore"):
            decided = _decided((mean - nominal).reshape(-1, 3).T, np.abs(std).reshape(-1, 3).T, r2)
        if decided is not None:
            return decided.reshape(mean.shape[:-1])
    shape = np.broadcast_shapes(mean.shape, std.shape, nominal.shape)
    if shape[-1:] != (3,):
        raise ValueError(f"positions must have a last axis of 3, got shape {shape}")
    full = (1, 3) if len(shape) == 1 else shape
    mean, std, nominal = (np.broadcast_to(a, full) for a in (mean, std, nominal))
    per_row = int(np.prod(full[1:-1]))  # steps per index of the first axis
    rows_per_chunk = max(1, _CHUNK // max(per_row, 1))
    out = np.empty(full[:-1])
    flat_out = out.reshape(-1)
    todo, xs, ss, ts = [], [], [], []
    for start in range(0, full[0], rows_per_chunk):
        part = slice(start, start + rows_per_chunk)
        x = (mean[part] - nominal[part]).reshape(-1, 3).T.copy()  # (3, m): component-wise arithmetic
        sd = np.abs(std[part]).reshape(-1, 3).T.copy()
        first = start * per_row
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite input: NaN, no warning
            flat_out[first : first + x.shape[1]], rows, x_u, s_u, t_u = _saturation(x, sd, r2)
        todo.append(rows + first)
        xs.append(x_u)
        ss.append(s_u)
        ts.append(t_u)
    rows = np.concatenate(todo) if todo else np.empty(0, dtype=np.intp)
    if len(rows):
        flat_out[rows] = _p_fail_unsaturated(
            np.concatenate(xs, axis=1), np.concatenate(ss, axis=1), np.concatenate(ts)
        )
    return np.clip(out, 0.0, 1.0).reshape(shape[:-1])
