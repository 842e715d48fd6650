"""Sobol indices against closed forms: grouped linear models and the Ishigami function."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.special import erf

from app.analysis.sensitivity import sobol_indices
from app.domain.study import Study
from app.domain.uncertainty import FactorSpace

# per-step and per-trajectory columns, normal and uniform: a factor is a column
STUDY = Study.from_dict(
    {
        "name": "groups",
        "robot": "UR5",
        "path": {"from": [0, -90, 90, -90, -90, 0], "to": [30, -60, 60, -60, -60, 30], "steps": 4},
        "uncertainty": {
            "theta1": {"dist": "uniform", "std": 0.02},
            "theta2": {"dist": "normal", "std": 0.01},
            "a2": {"dist": "normal", "rel_std": 0.001},
            "d4": {"dist": "uniform", "std": 0.1},
        },
        "tolerance_mm": 1.0,
    }
)
ISHIGAMI_STUDY = Study.from_dict(
    {
        "name": "ishigami",
        "robot": "UR5",
        "path": [[0, -90, 90, -90, -90, 0]],
        "uncertainty": {c: {"dist": "uniform", "std": 0.1} for c in ("d1", "d4", "d5")},
        "tolerance_mm": 1.0,
    }
)


def within(value: float, interval: NDArray[np.float64], truth: float, sigmas: float = 3.0) -> bool:
    """truth within ``sigmas`` standard errors (the 95 % half-width is 1.96 of them)."""
    half = (interval[1] - interval[0]) / 2
    return abs(value - truth) <= sigmas * half / 1.959963984540054


def test_grouped_linear_model() -> None:
    """Y = c · u over all variates: S_i = S_Ti = Σ_{j ∈ factor i} c_j² / Σ c², a per-step
    column's T variates counting together."""
    space = FactorSpace(STUDY)
    c = np.random.default_rng(3).uniform(0.2, 1.0, space.dim)
    got = sobol_indices(lambda u: u @ c, space, 20_000, seed=0)
    assert got.factors == ("theta1", "theta2", "d4", "a2")
    assert got.evaluations == 20_000 * (len(space.factors) + 2)
    for i in range(len(space.factors)):
        truth = float((c[space.variates(i)] ** 2).sum() / (c**2).sum())
        assert within(got.first_order[i], got.first_order_ci95[i], truth), (i, got.first_order[i], truth)
        assert within(got.total[i], got.total_ci95[i], truth), (i, got.total[i], truth)
        assert got.total_ci95[i][1] - got.total_ci95[i][0] < 0.05


def ishigami(space: FactorSpace, a: float = 7.0, b: float = 0.1):  # type: ignore[no-untyped-def]
    index = [int(space.variates(i)[0]) for i in range(3)]

    def f(u: NDArray[np.float64]) -> NDArray[np.float64]:
        x = math.pi * erf(u[:, index] / math.sqrt(2.0))  # U(−π, π)
        return np.asarray(np.sin(x[:, 0]) + a * np.sin(x[:, 1]) ** 2 + b * x[:, 2] ** 4 * np.sin(x[:, 0]))

    v1 = 0.5 * (1 + b * math.pi**4 / 5) ** 2
    v2 = a**2 / 8
    v13 = b**2 * math.pi**8 * (1 / 18 - 1 / 50)
    v = v1 + v2 + v13
    return f, (v1 / v, v2 / v, 0.0), ((v1 + v13) / v, v2 / v, v13 / v)


def test_ishigami() -> None:
    """Interactions: x1 and x3 act only together (S3 = 0 < S_T3)."""
    space = FactorSpace(ISHIGAMI_STUDY)
    f, first, total = ishigami(space)
    got = sobol_indices(f, space, 50_000, seed=1)
    for i in range(3):
        assert within(got.first_order[i], got.first_order_ci95[i], first[i]), (i, got.first_order[i], first[i])
        assert within(got.total[i], got.total_ci95[i], total[i]), (i, got.total[i], total[i])
    assert got.total[2] > 0.2 and abs(got.first_order[2]) < 0.02


def test_interval_coverage_over_repeated_designs() -> None:
    """30 designs of the Ishigami function: each 95 % interval holds the truth in most of them."""
    space = FactorSpace(ISHIGAMI_STUDY)
    f, first, total = ishigami(space)
    hits, cases = 0, 0
    for seed in range(30):
        got = sobol_indices(f, space, 4_000, seed=seed)
        for i in range(3):
            for _, interval, truth in ((got.first_order[i], got.first_order_ci95[i], first[i]),
                                           (got.total[i], got.total_ci95[i], total[i])):  # fmt: skip
                hits += interval[0] <= truth <= interval[1]
                cases += 1
    assert hits >= 0.88 * cases, (hits, cases)


def test_document_keys() -> None:
    space = FactorSpace(STUDY)
    doc = sobol_indices(lambda u: u.sum(axis=1), space, 100, seed=0).as_dict()
    assert list(doc) == ["output", "first_order", "total", "first_order_ci95", "total_ci95"]
    assert doc["output"] == "max_deviation_mm"
    for key in ("first_order", "total"):
        assert list(doc[key]) == list(space.factors)
        assert all(isinstance(v, float) for v in doc[key].values())
        assert all(len(v) == 2 and v[0] <= v[1] for v in doc[key + "_ci95"].values())


def test_refusals() -> None:
    none = Study.from_dict({**STUDY.to_dict(), "uncertainty": {}})
    with pytest.raises(ValueError, match="no uncertain column"):
        sobol_indices(lambda u: u.sum(axis=1), FactorSpace(none), 100, seed=0)
    with pytest.raises(ValueError, match="base samples"):
        sobol_indices(lambda u: u.sum(axis=1), FactorSpace(STUDY), 1, seed=0)
