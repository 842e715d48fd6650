"""p_fail where the std is not small against the tolerance: a tolerance of the std's order or
far below it, where :mod:`app.domain.pfail`'s quadrature would need its 4,096-direction
integral (about 150 µs a step) and these methods need a few microseconds.

Notation as there: x = mean − nominal (3, m), s = std (3, m), t = ρ² = tolerance² (m,), zero-std
axes already folded into t; z ~ N(0, I₃) and P(inside) = P(‖x + s∘z‖² ≤ t).

- **A small ball** (ε = ρ (‖x / s²‖ + 1 / s_min) ≤ :data:`_SMALL_BALL`: the density varies
  little over the ball): P(inside) is the density's integral over the ball expanded to second
  order around the nominal, a closed form; the odd terms vanish on the ball, so the first term
  left out is of order ε⁴ relative (:func:`_small_ball`).
- **Broad stds** (every positive s_k ≥ :data:`TALBOT_MIN_STD` · ρ): the Laplace transform of
  the CDF of Q = ‖x + s∘z‖² is L(w) = Π_k (1 + 2 s_k² w)^(-1/2) exp(−Σ_k x_k² w / (1 + 2 s_k² w)) / w,
  and P(Q ≤ t) its inverse at t, by the fixed Talbot rule (Abate & Valkó 2004) with
  :data:`_TALBOT_NODES` nodes in the dimensionless w·t. Its singularities lie on the negative
  real axis at −t / (2 s_k²), well inside the contour when s_k ≥ TALBOT_MIN_STD · ρ
  (:func:`_talbot`). Measured against a 131,072-direction integral on 1,108 such steps (std
  from 0.1 to 30 ρ, isotropic to strongly anisotropic, mean from the nominal to 8 std away):
  worst error 9.5e-6. Below that std the contour no longer holds (errors of order 1 at
  0.05 ρ, measured), hence:
- **Narrow axes beside broad ones** (one or two s_k < TALBOT_MIN_STD · ρ whose part of the
  deviation stays inside the ball to 6 std): Gauss–Hermite over the narrow axes'
  z_k (:data:`_NARROW_ORDER` nodes each), and at each node the broad axes' Talbot inverse at
  t − Σ (x_k + s_k z_k)² (:func:`_narrow_conditioned`). Measured on 1,463 such steps (broad
  std 0.12 to 5 ρ, narrow 1e-4 to 0.12 ρ, means up to 3 std): worst error 2.1e-5, order 3 as
  exact as order 8 (order 2: 1.9e-4).

What none of these covers (narrow axes reaching the boundary, three narrow axes) is left to the
quadrature, where the std is small against the tolerance and it is cheap.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["TALBOT_MIN_STD", "p_fail_wide"]

_TALBOT_NODES = 20
TALBOT_MIN_STD = 0.12  # of ρ: the contour then encloses every singularity with room
_NARROW_ORDER = 3
_SMALL_BALL = 0.05  # ε below which the small-ball expansion's error (~ε⁴/8 relative) is negligible
_BLOCK_NODES = 1 << 16  # steps × nodes per block


def _talbot_rule(n: int) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
    """Nodes w·t and weights of the fixed Talbot rule with ``n`` nodes (the first one real)."""
    theta = np.arange(1, n) * np.pi / n
    cot = 1.0 / np.tan(theta)
    nodes = np.concatenate([[0.4 * n + 0j], 0.4 * n * theta * (cot + 1j)])
    weights = np.concatenate([[0.5 + 0j], (1.0 + 1j * (theta + (theta * cot - 1.0) * cot)) / (theta * (cot + 1j))])
    return nodes, weights / n


_TALBOT = _talbot_rule(_TALBOT_NODES)


def _talbot(x: NDArray[np.float64], s: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
    """p_fail = 1 − P(‖x + s∘z‖² ≤ t) by the inverse Laplace transform (see the notes above);
    x, s of shape (3, m), t > 0 of shape (m,)."""
    nodes, weights = _TALBOT
    out = np.empty(len(t))
    step = max(1, _BLOCK_NODES // len(nodes))
    for start in range(0, len(t), step):
        part = slice(start, start + step)
        exponent = np.broadcast_to(nodes, (len(t[part]), len(nodes))).copy()
        root = np.ones_like(exponent)
        for k in range(3):
            if not s[k, part].any():  # an axis left out (a narrow one, conditioned on): a factor 1
                continue
            a = (s[k, part] * s[k, part] / t[part])[:, None]
            b = (x[k, part] * x[k, part] / t[part])[:, None]
            den = 1.0 + 2.0 * a * nodes  # Im > 0 off the first node: the principal root is the branch
            exponent -= b * nodes / den
            root *= np.sqrt(den)
        out[part] = 1.0 - np.einsum("mn,n->m", np.exp(exponent) / root, weights).real
    return out


def _narrow_conditioned(
    x: NDArray[np.float64], s: NDArray[np.float64], t: NDArray[np.float64], narrow: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """p_fail of steps whose std is broad on some axes and narrow (< TALBOT_MIN_STD · ρ) on
    the others (``narrow``, (3, m), one pattern for all the steps): the narrow axes by a product
    Gauss–Hermite rule, each node's broad remainder by :func:`_talbot` with the radius less the
    narrow axes' part. The caller ensures that part stays inside the ball to 6 std, where the
    integrand is smooth."""
    axes = np.flatnonzero(narrow[:, 0])
    z, w = np.polynomial.hermite_e.hermegauss(_NARROW_ORDER)
    grids = np.meshgrid(*([z] * len(axes)), indexing="ij")
    weights = np.prod(np.meshgrid(*([w / w.sum()] * len(axes)), indexing="ij"), axis=0).ravel()
    k = len(weights)
    t_rest = np.repeat(t, k)
    for axis, grid in zip(axes, grids, strict=True):
        t_rest = t_rest - (np.repeat(x[axis], k) + np.repeat(s[axis], k) * np.tile(grid.ravel(), len(t))) ** 2
    broad = ~narrow[:, 0]
    xb = np.where(broad[:, None], np.repeat(x, k, axis=1), 0.0)
    sb = np.where(broad[:, None], np.repeat(s, k, axis=1), 0.0)
    inside = 1.0 - _talbot(xb, sb, t_rest)
    return np.asarray(1.0 - np.einsum("mn,n->m", inside.reshape(len(t), k), weights), dtype=np.float64)


def _small_ball(x: NDArray[np.float64], s: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
    """p_fail where the ball is small against the std (:data:`_SMALL_BALL`): P(inside) is the
    density's integral over the ball, expanded to second order around the nominal; the odd
    terms vanish on the ball, so the first one left out is of order ε⁴ relative."""
    rho2 = t
    mu2 = (x * x) / (s * s)
    log_density = -0.5 * mu2.sum(axis=0) - np.log(s).sum(axis=0) - 1.5 * math.log(2.0 * math.pi)
    volume = 4.0 / 3.0 * math.pi * rho2 * np.sqrt(rho2)
    second = rho2 / 10.0 * ((mu2 - 1.0) / (s * s)).sum(axis=0)
    return np.asarray(1.0 - np.exp(log_density) * volume * (1.0 + second), dtype=np.float64)


def _dot(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(a[0] * b[0] + a[1] * b[1] + a[2] * b[2], dtype=np.float64)


def p_fail_wide(
    x: NDArray[np.float64], s: NDArray[np.float64], t: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """p_fail of the steps these methods can take, and which those are (the others' values are
    undefined); x, s of shape (3, m), t of shape (m,)."""
    out = np.empty(len(t))
    rho = np.sqrt(np.maximum(t, 0.0))
    s_min = np.where(s > 0.0, s, np.inf).min(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        # how much the density varies over the ball: ρ (‖x / s²‖ + 1 / s_min), inf with a zero std
        epsilon = rho * (np.sqrt(_dot(x / (s * s), x / (s * s))) + 1.0 / s.min(axis=0))
    small = (t > 0.0) & (epsilon <= _SMALL_BALL)
    broad = (t > 0.0) & ~small & (s_min >= TALBOT_MIN_STD * rho)
    narrow = (s < TALBOT_MIN_STD * rho) & (s > 0.0)  # (3, m)
    reach = np.where(narrow, (np.abs(x) + 6.0 * s) ** 2, 0.0).sum(axis=0)
    mixed = (t > 0.0) & ~small & ~broad & (reach < t) & (narrow.sum(axis=0) <= 2)
    mixed &= (s >= TALBOT_MIN_STD * rho).any(axis=0)
    for method, rows in ((_small_ball, np.flatnonzero(small)), (_talbot, np.flatnonzero(broad))):
        if len(rows):
            out[rows] = method(x[:, rows], s[:, rows], t[rows])
    pattern = narrow[0] * 1 + narrow[1] * 2 + narrow[2] * 4
    for code in np.unique(pattern[mixed]):
        rows = np.flatnonzero(mixed & (pattern == code))
        out[rows] = _narrow_conditioned(x[:, rows], s[:, rows], t[rows], narrow[:, rows])
    return out, small | broad | mixed
