"""Rare events: Pf where crude Monte Carlo cannot resolve it, in the study's factor space.

Both estimators work on ``Y(u)``, the largest deviation of the trajectory that the
standard normal factors ``u`` (:class:`app.domain.uncertainty.FactorSpace`) give, and
estimate ``P(Y > τ)`` for every requested τ from **one** run aimed at the largest τ.

**Subset simulation** (Au & Beck 2001) writes ``P(Y > τ) = Π P(Y > b_{j+1} | Y > b_j)``
with intermediate thresholds ``b_j`` chosen so that each factor is ``p0 = 0.1``. Level 0 is
crude Monte Carlo with n samples; level j + 1 grows ``p0 · n`` Markov chains from the
samples beyond ``b_{j+1}`` with adaptive conditional sampling (aCS, Papaioannou et al.
2015: each component ``v = ρ u + √(1 − ρ²) ξ`` leaves N(0, 1) invariant, so a candidate is
accepted iff it stays beyond the threshold; the proposal's spread follows the seeds' and is
adapted between groups of chains to an acceptance rate of 0.44). A tolerance τ is read from
the highest level with ``b_j ≤ τ``: ``P(Y > b_j) · (share of that level beyond τ)``. The
squared coefficient of variation adds the levels': ``(1 − p) / (n p) · (1 + γ)``, γ from the
correlation of the chains' failure indicators (Au & Beck's eq. 29). That sum treats levels
as uncorrelated, the usual approximation; ``bench/bench_reliability.py`` checks the stated
CoV against the spread of repeated runs. The 95 % interval is taken as log-normal.

**Importance sampling** draws from a zero-mean Gaussian ``N(0, Σ)`` adapted by the
multi-level cross-entropy method (Rubinstein): each level keeps the samples beyond the
level's ``1 − ρ`` quantile (ρ = 0.1) and sets Σ to their weighted second moment, until that
quantile passes the largest τ; then a final sample estimates every τ with the weights
``φ(u) / q(u)``, its CoV from their sample variance and a normal 95 % interval. The family is
centred: a deviation is a norm, so to first order ``Y(u) = Y(−u)`` and the failure region
is symmetric about the nominal, which a shifted Gaussian would cover on one side only.
Σ's eigenvalues are kept ≥ 1, which bounds the weights by √det Σ (a finite variance).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from app.analysis.curve import CurvePoint, lognormal_interval
from app.domain.failure import Z95, FailureEstimate
from app.errors import BadInput

__all__ = ["MAX_LEVELS", "P0", "importance_sampling", "subset_simulation"]

Response = Callable[[NDArray[np.float64]], NDArray[np.float64]]

P0 = 0.1  # conditional probability per subset level
MAX_LEVELS = 9  # conditional levels after crude MC: with samples // 10 per level, ≤ samples evaluations
ACCEPT_TARGET = 0.44  # aCS's target acceptance rate
LAMBDA_START = 0.6  # aCS's initial scaling
ADAPT_GROUPS = 10  # aCS adapts λ after each tenth of a level's chains (Papaioannou et al.'s N_a = 0.1 N_c)
CE_RHO = 0.1  # cross-entropy elite share
CE_MIN_LEVEL = 5000  # samples per cross-entropy level: ≥ 500 elites for a 26 × 26 Σ
CE_MAX_LEVELS = 10
CE_LEVEL_MAX = 200_000
FINAL_CHUNK = 65536  # importance samples drawn at a time
LEVEL_MAX = 1_000_000  # subset samples per level at most (the level's states are kept: ~0.2 GB)
_TAG_SUBSET, _TAG_IS = 0x5355, 0x4953  # seed streams of their own, apart from the sampler's


@dataclass
class _Level:
    threshold: float  # b_j: the level's samples are distributed as u | Y(u) > b_j
    y: NDArray[np.float64]  # (chains, length) responses; level 0 is one "chain" per sample
    probability: float  # P(Y > b_j)
    delta2: float  # its squared coefficient of variation
    evaluations: int  # evaluations spent once this level was sampled


def _gamma(indicator: NDArray[np.bool_]) -> float:
    """Au & Beck's correlation factor γ of a level's failure indicators, (chains, length)."""
    length = indicator.shape[1]
    p = float(indicator.mean())
    if length < 2 or p in (0.0, 1.0):
        return 0.0
    x = indicator.astype(np.float64)
    var = p * (1.0 - p)
    gamma = 0.0
    for k in range(1, length):
        r = float((x[:, :-k] * x[:, k:]).mean()) - p * p
        gamma += 2.0 * (1.0 - k / length) * r / var
    return max(gamma, 0.0)


def _read_off(levels: list[_Level], tolerance: float) -> CurvePoint:
    level = max((lv for lv in levels if lv.threshold <= tolerance), key=lambda lv: lv.threshold)
    beyond = level.y > tolerance
    n = beyond.size
    share = float(beyond.mean())
    if share == 0.0:  # beyond every sample of the last level: an upper bound only
        upper = level.probability * FailureEstimate(n, 0).pf_ci95[1]
        return CurvePoint(tolerance, 0.0, (0.0, upper), None, "subset", level.evaluations)
    gamma = _gamma(beyond) if level.threshold > -math.inf else 0.0
    delta2 = level.delta2 + (1.0 - share) / (n * share) * (1.0 + gamma)
    pf = level.probability * share
    cov = math.sqrt(delta2)
    return CurvePoint(tolerance, pf, lognormal_interval(pf, cov), cov, "subset", level.evaluations)


def _acs_level(
    response: Response,
    seeds: NDArray[np.float64],
    seed_y: NDArray[np.float64],
    threshold: float,
    length: int,
    rng: np.random.Generator,
    lam: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Chains of ``length`` states (seeds first) distributed as u | Y(u) > threshold.

    Returns every state (chains, length, dim), its response (chains, length) and the
    adapted λ. Chains run in :data:`ADAPT_GROUPS` groups, all chains of a group in one
    batch per step; λ is adapted after each group (aCS).
    """
    chains, dim = seeds.shape
    sigma_hat = np.std(seeds, axis=0) if chains > 1 else np.ones(dim)
    order = rng.permutation(chains)  # groups must not follow the seeds' order
    us = np.empty((chains, length, dim))
    ys = np.empty((chains, length))
    us[:, 0], ys[:, 0] = seeds[order], seed_y[order]
    groups = min(ADAPT_GROUPS, chains)
    for g, rows in enumerate(np.array_split(np.arange(chains), groups)):
        sigma = np.minimum(lam * sigma_hat, 1.0)
        rho = np.sqrt(1.0 - sigma * sigma)
        u, y = us[rows, 0], ys[rows, 0]
        accepted = 0
        for step in range(1, length):
            cand = rho * u + sigma * rng.standard_normal((len(rows), dim))
            cand_y = response(cand)
            ok = cand_y > threshold
            u = np.where(ok[:, None], cand, u)
            y = np.where(ok, cand_y, y)
            us[rows, step], ys[rows, step] = u, y
            accepted += int(np.count_nonzero(ok))
        rate = accepted / max(1, len(rows) * (length - 1))
        lam = float(np.clip(math.exp(math.log(lam) + (rate - ACCEPT_TARGET) / math.sqrt(g + 1)), 1e-3, 10.0))
    return us, ys, lam


def subset_simulation(
    response: Response,
    dim: int,
    tolerances: list[float],
    samples: int,
    seed: int,
    evaluations: Callable[[], int],
) -> list[CurvePoint]:
    """P(Y > τ) for every τ by subset simulation with ``samples // 10`` samples a level
    (at most :data:`LEVEL_MAX`).

    ``evaluations()`` reports the response's running count (the points' ``evaluations``).
    At most :data:`MAX_LEVELS` conditional levels, so at most ``samples`` evaluations: a τ
    beyond the last level's samples gets Pf 0 with an upper bound.
    """
    if dim == 0:
        raise BadInput("the study has no uncertain column: there is nothing to sample")
    n = max(10, min(LEVEL_MAX, samples // 10) // 10 * 10)  # a multiple of 1 / P0
    start = evaluations()
    rng = np.random.default_rng(np.random.SeedSequence([seed, _TAG_SUBSET]))
    u = rng.standard_normal((n, dim))
    levels = [_Level(-math.inf, response(u)[:, None], 1.0, 0.0, evaluations() - start)]
    top, lam = max(tolerances), LAMBDA_START
    while len(levels) <= MAX_LEVELS:
        last = levels[-1]
        flat_y = last.y.ravel()
        keep = max(1, round(P0 * len(flat_y)))
        ranked = np.sort(flat_y)
        b = 0.5 * (ranked[-keep - 1] + ranked[-keep]) if keep < len(ranked) else ranked[0]
        if b >= top:
            break
        beyond = flat_y > b
        if not beyond.any():  # every sample at the level's largest value: no progress possible
            break
        share = float(beyond.mean())
        gamma = _gamma(beyond.reshape(last.y.shape)) if len(levels) > 1 else 0.0
        delta2 = last.delta2 + (1.0 - share) / (len(flat_y) * share) * (1.0 + gamma)
        seeds = np.flatnonzero(beyond)
        length = math.ceil(n / len(seeds))
        us, ys, lam = _acs_level(response, u[seeds], flat_y[seeds], float(b), length, rng, lam)
        u = us.reshape(-1, dim)
        levels.append(_Level(float(b), ys, last.probability * share, delta2, evaluations() - start))
    return [_read_off(levels, t) for t in tolerances]


# -- importance sampling -----------------------------------------------------------------------


def _log_weights(
    u: NDArray[np.float64], precision: NDArray[np.float64], logdet: float
) -> NDArray[np.float64]:
    """log φ(u) − log q(u) for q = N(0, Σ): ½ (uᵀ Σ⁻¹ u − uᵀu + log det Σ)."""
    quad = np.einsum("ni,ij,nj->n", u, precision, u)
    return np.asarray(0.5 * (quad - np.einsum("ni,ni->n", u, u) + logdet))


def importance_sampling(
    response: Response,
    dim: int,
    tolerances: list[float],
    samples: int,
    seed: int,
    evaluations: Callable[[], int],
) -> list[CurvePoint]:
    """P(Y > τ) for every τ by cross-entropy importance sampling, ``samples`` evaluations.

    Adaptation levels take ``samples // 20`` samples each, within [5,000, 200,000] (at most
    :data:`CE_MAX_LEVELS` levels, at most half the budget); the final estimate takes the
    rest, drawn in chunks.
    """
    if dim == 0:
        raise BadInput("the study has no uncertain column: there is nothing to sample")
    start = evaluations()
    rng = np.random.default_rng(np.random.SeedSequence([seed, _TAG_IS]))
    n_level = min(max(CE_MIN_LEVEL, samples // 20), CE_LEVEL_MAX, max(1, samples // 4))
    top = max(tolerances)
    chol = np.eye(dim)
    precision, logdet = np.eye(dim), 0.0
    used, last_b = 0, -math.inf
    for _ in range(CE_MAX_LEVELS):
        if used + n_level > samples // 2:
            break
        u = rng.standard_normal((n_level, dim)) @ chol.T
        y = response(u)
        used += n_level
        b = float(np.quantile(y, 1.0 - CE_RHO))
        if b >= top or b <= last_b:
            break
        last_b = b
        elite = y > b
        w = np.exp(_log_weights(u[elite], precision, logdet))
        moment = np.einsum("n,ni,nj->ij", w, u[elite], u[elite]) / w.sum()
        values, vectors = np.linalg.eigh(0.5 * (moment + moment.T))
        values = np.maximum(values, 1.0)  # weights stay ≤ √det Σ
        chol = vectors * np.sqrt(values)
        precision = (vectors / values) @ vectors.T
        logdet = float(np.log(values).sum())
    n_final = samples - used
    tol = np.asarray(tolerances, dtype=np.float64)
    sums, squares = np.zeros(len(tol)), np.zeros(len(tol))
    for first in range(0, n_final, FINAL_CHUNK):  # streamed: memory of one chunk
        u = rng.standard_normal((min(FINAL_CHUNK, n_final - first), dim)) @ chol.T
        y = response(u)
        w = np.exp(_log_weights(u, precision, logdet))
        wi = np.where(y[:, None] > tol[None, :], w[:, None], 0.0)
        sums += wi.sum(axis=0)
        squares += (wi * wi).sum(axis=0)
    total = evaluations() - start
    points = []
    for t, s, q in zip(tolerances, sums, squares, strict=True):
        pf = float(s / n_final)
        if pf == 0.0:  # no weighted hit: P_q(fail) ≤ the Wilson bound, and weights ≤ √det Σ
            upper = math.exp(0.5 * logdet) * FailureEstimate(n_final, 0).pf_ci95[1]
            points.append(CurvePoint(t, 0.0, (0.0, upper), None, "is", total))
            continue
        var = max(float(q / n_final) - pf * pf, 0.0) * n_final / max(n_final - 1, 1)
        se = math.sqrt(var / n_final)
        points.append(CurvePoint(t, pf, (max(0.0, pf - Z95 * se), pf + Z95 * se), se / pf, "is", total))
    return points
