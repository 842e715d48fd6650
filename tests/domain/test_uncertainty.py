"""SPEC's uncertainty model: pinned data, statistics, determinism, crude-MC Pf; the factor space."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy import stats

from app.domain.failure import failure_probability, step_pass
from app.domain.kinematics import COLUMNS
from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import (
    ANGLE_STD_DEG,
    BLOCK,
    LENGTH_REL_STD,
    UNCERTAIN_ANGLES,
    UNCERTAIN_LENGTHS,
    FactorSpace,
    iter_dh,
    sample_dh,
    sample_dh_range,
    simulate,
)

# Values of seed 0 recorded from the original (pre-optimisation) sampler, commit a39ca58.
# (trajectory, step, column) -> value. Any change to the drawn data breaks these.
PINNED_SEED0 = {
    (0, 0, 0): 89.98488822658769,
    (0, 0, 4): -90.0165281682391,
    (0, 9, 4): 90.01766979707106,
    (0, 3, 10): 425.6135686557467,
    (0, 0, 6): 89.26564724577979,
    (1, 5, 0): 90.02299554363154,
    (4095, 9, 11): 391.5801341220115,
    (4096, 0, 0): 90.02802281599084,
    (4096, 2, 4): -50.02762914093124,
    (4999, 7, 9): 82.50096227507538,
    (4999, 0, 10): 425.4416468044531,
}
# sha256 of sample_dh(5000, 0) as little-endian float64 bytes, same origin.
PINNED_SEED0_SHA256 = "147d6d0172007587dd51d05c15e9bcbd278336f3327db6044d64c66d775c25e7"


def _sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype="<f8").tobytes()).hexdigest()


def test_seed0_values_are_pinned() -> None:
    dh = sample_dh(5000, 0, study=SPEC_STUDY)
    assert dh.shape == (5000, 10, len(COLUMNS))
    for (i, t, c), value in PINNED_SEED0.items():
        assert dh[i, t, c] == value, (i, t, c)
    assert _sha256(dh) == PINNED_SEED0_SHA256
    assert sample_dh(5, 1, study=SPEC_STUDY)[0, 0, 0] == 89.97845853022058
    assert np.array_equal(dh[:, :, 1], np.broadcast_to(SPEC_STUDY.nominal_dh()[:, 1], (5000, 10)))


# --- statistics against SPEC (paper Table 3) -----------------------------------------------

N_STATS = 200_000


@pytest.fixture(scope="module")
def sample() -> np.ndarray:
    return sample_dh(N_STATS, 11, study=SPEC_STUDY)


def test_lengths_normal_per_trajectory(sample: np.ndarray) -> None:
    nominal = SPEC_STUDY.nominal_dh()[0]
    for name in UNCERTAIN_LENGTHS:
        k = COLUMNS.index(name)
        col = sample[:, :, k]
        assert np.all(col == col[:, :1]), name  # one robot: the same length at every step
        values = col[:, 0]
        sigma = LENGTH_REL_STD * nominal[k]
        se_mean = sigma / np.sqrt(N_STATS)
        se_std = sigma / np.sqrt(2 * N_STATS)
        assert abs(values.mean() - nominal[k]) <= 4 * se_mean, name
        assert abs(values.std(ddof=1) - sigma) <= 4 * se_std, name
        assert abs(float(np.mean(np.abs(values - nominal[k]) > 2 * sigma)) - 0.0455) <= 0.003  # normal tails
    # SPEC's figures, spelled out
    assert LENGTH_REL_STD * nominal[COLUMNS.index("a2")] == pytest.approx(0.425)
    assert LENGTH_REL_STD * nominal[COLUMNS.index("d5")] == pytest.approx(0.09475)


def test_lengths_independent(sample: np.ndarray) -> None:
    lengths = sample[:, 0, [COLUMNS.index(n) for n in UNCERTAIN_LENGTHS]]
    corr = np.corrcoef(lengths, rowvar=False)
    assert np.abs(corr - np.eye(len(UNCERTAIN_LENGTHS))).max() <= 4 / np.sqrt(N_STATS)


def test_angles_uniform_per_step(sample: np.ndarray) -> None:
    nominal = SPEC_STUDY.nominal_dh()
    half = ANGLE_STD_DEG * np.sqrt(3.0)
    assert half == pytest.approx(0.0317, abs=1e-4)
    for name in UNCERTAIN_ANGLES:
        k = COLUMNS.index(name)
        offset = sample[:, :, k] - nominal[:, k]  # centred on the commanded angle, per step
        assert np.abs(offset).max() <= half
        assert np.abs(offset).max() >= 0.999 * half  # fills the interval
        flat = offset.ravel()
        n = flat.size
        assert abs(flat.mean()) <= 4 * ANGLE_STD_DEG / np.sqrt(n)
        assert abs(flat.std() - ANGLE_STD_DEG) <= 4 * ANGLE_STD_DEG * np.sqrt(0.8 / 4 / n) + 1e-6
        counts, _ = np.histogram(flat, bins=20, range=(-half, half))
        assert stats.chisquare(counts).pvalue > 1e-4  # flat, not normal
        assert stats.kurtosis(flat) == pytest.approx(-1.2, abs=0.02)  # uniform's excess kurtosis
        # independent across steps (and of the other angle)
        corr = np.corrcoef(offset, rowvar=False)
        assert np.abs(corr - np.eye(SPEC_STUDY.n_steps)).max() <= 4 / np.sqrt(N_STATS)
    t1 = sample[:, :, COLUMNS.index("theta1")].ravel()
    t5 = sample[:, :, COLUMNS.index("theta5")].ravel()
    assert abs(np.corrcoef(t1, t5 - np.tile(SPEC_STUDY.nominal_dh()[:, 4], N_STATS))[0, 1]) <= 4 / np.sqrt(t1.size)


def test_everything_else_exactly_nominal(sample: np.ndarray) -> None:
    nominal = SPEC_STUDY.nominal_dh()
    fixed = [k for k, c in enumerate(COLUMNS) if c not in UNCERTAIN_LENGTHS + UNCERTAIN_ANGLES]
    assert [COLUMNS[k] for k in fixed] == [
        "theta2",
        "theta3",
        "theta4",
        "theta6",
        "alpha1",
        "alpha4",
        "alpha5",
    ]
    assert np.array_equal(
        sample[:, :, fixed], np.broadcast_to(nominal[:, fixed], (N_STATS, SPEC_STUDY.n_steps, len(fixed)))
    )


# --- determinism ---------------------------------------------------------------------------


def test_same_seed_same_data_other_seed_other_data() -> None:
    a, b, c = sample_dh(3000, 5, study=SPEC_STUDY), sample_dh(3000, 5, study=SPEC_STUDY), sample_dh(3000, 6, study=SPEC_STUDY)
    assert np.array_equal(a, b)
    assert not np.array_equal(a[:, :, 0], c[:, :, 0])
    assert np.mean(a == c) < 0.6  # only the fixed columns coincide


def test_prefix_property_and_chunking() -> None:
    n = 2 * BLOCK + 321
    full = sample_dh(n, 9, study=SPEC_STUDY)
    for m in (1, 17, BLOCK, BLOCK + 1, n - 1):
        assert np.array_equal(sample_dh(m, 9, study=SPEC_STUDY), full[:m]), m
    for chunk in (1, 100, BLOCK - 1, BLOCK, 5000, 65536):
        parts = list(iter_dh(n, 9, chunk=chunk, study=SPEC_STUDY))
        assert all(len(p) == chunk for p in parts[:-1]) and 0 < len(parts[-1]) <= chunk
        assert np.array_equal(np.concatenate(parts), full), chunk
    assert sample_dh(0, 9, study=SPEC_STUDY).shape == (0, SPEC_STUDY.n_steps, len(COLUMNS))
    assert list(iter_dh(0, 9, study=SPEC_STUDY)) == []
    with pytest.raises(ValueError):
        sample_dh(-1, 9, study=SPEC_STUDY)
    with pytest.raises(ValueError):
        next(iter_dh(10, 9, chunk=0, study=SPEC_STUDY))


def test_a_range_is_the_same_rows_drawn_alone() -> None:
    n = 2 * BLOCK + 321
    full = sample_dh(n, 9, study=SPEC_STUDY)
    for start, stop in ((0, n), (0, 1), (5, BLOCK + 3), (BLOCK, 2 * BLOCK), (BLOCK - 1, n), (n, n)):
        assert np.array_equal(sample_dh_range(start, stop, 9, study=SPEC_STUDY), full[start:stop]), (start, stop)
    with pytest.raises(ValueError):
        sample_dh_range(3, 2, 9, study=SPEC_STUDY)


def test_simulate_returns_exact_positions() -> None:
    dh, pos = simulate(50, 4, study=SPEC_STUDY)
    assert np.array_equal(dh, sample_dh(50, 4, study=SPEC_STUDY))
    assert pos.shape == (50, SPEC_STUDY.n_steps, 3)
    assert np.abs(pos - SPEC_STUDY.nominal_trajectory_mm()).max() < 5.0  # perturbations of ~0.1 %, a few mm at most


# --- SPEC's crude Monte Carlo figure -------------------------------------------------------


def test_crude_monte_carlo_pf_near_spec() -> None:
    """SPEC: tolerance 1.35 mm gives Pf near 1.4 % (paper MCS: 1.35 %)."""
    n = 200_000
    _, pos = simulate(n, 0, study=SPEC_STUDY)
    est = failure_probability(step_pass(pos, SPEC_STUDY.nominal_trajectory_mm(), 1.35).all(axis=1))
    se = np.sqrt(0.014 * 0.986 / n)
    assert abs(est.pf - 0.014) <= 4 * se + 0.0005, est.pf
    lo, hi = est.pf_ci95
    assert lo < 0.0145 and hi > 0.0135


# --- any study ----------------------------------------------------------------------------------


MIXED = Study.from_dict(
    {
        "name": "mixed",
        "robot": "UR10e",
        "path": {"from": [0, -90, 90, -90, -90, 0], "to": [40, -60, 70, -100, -50, 30], "steps": 8},
        "uncertainty": {
            "theta2": {"dist": "normal", "std": 0.02},
            "theta6": {"dist": "uniform", "std": 0.01},
            "theta3": {"dist": "normal", "std": 0.05, "per": "trajectory"},
            "a2": {"dist": "normal", "rel_std": 0.001},
            "d4": {"dist": "uniform", "std": 0.2},
            "alpha2": {"dist": "uniform", "std": 0.005},
        },
        "tolerance_mm": 1.0,
    }
)


def test_any_study_prefix_and_chunk_invariant() -> None:
    whole = sample_dh(BLOCK + 100, 9, study=MIXED)
    assert whole.shape == (BLOCK + 100, 8, MIXED.n_columns)
    assert np.array_equal(sample_dh(37, 9, study=MIXED), whole[:37])
    assert np.array_equal(np.concatenate(list(iter_dh(BLOCK + 100, 9, chunk=777, study=MIXED))), whole)
    assert not np.array_equal(sample_dh(37, 10, study=MIXED), whole[:37])


def test_any_study_spreads_and_per() -> None:
    dh = sample_dh(100_000, 4, study=MIXED)
    nominal = MIXED.nominal_dh()
    off = dh - nominal
    col = MIXED.columns.index
    # per trajectory: one value in every row, of the given law
    for name, std, uniform in (("a2", 0.6127, False), ("d4", 0.2, True), ("alpha2", 0.005, True), ("theta3", 0.05, False)):
        x = off[:, :, col(name)]
        assert np.allclose(x, x[:, :1], rtol=0, atol=1e-12), name  # (nominal + offset) − nominal rounds
        assert abs(x[:, 0].std() / std - 1) < 0.01, name
        if uniform:
            assert np.abs(x).max() <= std * np.sqrt(3) and np.abs(x).max() > 0.99 * std * np.sqrt(3), name
        else:
            assert abs(stats.kurtosis(x[:, 0])) < 0.05, name
    # per step: independent across steps
    for name, std in (("theta2", 0.02), ("theta6", 0.01)):
        x = off[:, :, col(name)]
        assert abs(x.std() / std - 1) < 0.01, name
        assert abs(np.corrcoef(x[:, 0], x[:, 1])[0, 1]) < 0.01, name
    # everything else is nominal
    fixed = [j for j, c in enumerate(MIXED.columns) if c not in {s.column for s in MIXED.spreads}]
    assert np.array_equal(dh[:, :, fixed], np.broadcast_to(nominal[:, fixed], (len(dh), 8, len(fixed))))


def test_simulate_uses_the_studys_kinematics() -> None:
    dh, pos = simulate(50, 3, study=MIXED)
    assert np.array_equal(pos, MIXED.forward_kinematics(dh))
    assert pos.shape == (50, 8, 3)


# --- the factor space ---------------------------------------------------------------------------


@pytest.mark.parametrize("study", [SPEC_STUDY, MIXED], ids=["spec", "mixed"])
def test_factor_space_layout(study: Study) -> None:
    space = FactorSpace(study)
    assert space.factors == study.uncertain_columns
    per_step = {s.column for s in study.spreads if s.per == "step"}
    assert space.dim == sum(study.n_steps if f in per_step else 1 for f in space.factors)
    for i, name in enumerate(space.factors):
        assert len(space.variates(i)) == (study.n_steps if name in per_step else 1), name
    assert np.array_equal(space.to_dh(np.zeros((1, space.dim)))[0], study.nominal_dh())


@pytest.mark.parametrize("study", [SPEC_STUDY, MIXED], ids=["spec", "mixed"])
def test_factor_space_moves_only_a_factors_column(study: Study) -> None:
    """Changing one factor's variates changes its column (at every step for per-step
    columns, one value for per-trajectory ones) and nothing else."""
    space = FactorSpace(study)
    u = np.random.default_rng(0).standard_normal((5, space.dim))
    base = space.to_dh(u)
    for i, name in enumerate(space.factors):
        moved = u.copy()
        moved[:, space.variates(i)] += 0.5
        diff = space.to_dh(moved) != base
        j = study.columns.index(name)
        assert diff[:, :, j].all(), name
        assert not np.delete(diff, j, axis=2).any(), name


@pytest.mark.parametrize("study", [SPEC_STUDY, MIXED], ids=["spec", "mixed"])
def test_factor_space_maps_standard_normals_to_the_samplers_law(study: Study) -> None:
    """Normal columns are nominal + std · u exactly; uniform ones stay inside ±std·√3; and
    the matrices of N(0, I) draws have the sampler's distribution (two-sample KS per
    uncertain column and step, against sample_dh)."""
    space = FactorSpace(study)
    n = 40_000
    u = np.random.default_rng(1).standard_normal((n, space.dim))
    dh, ref = space.to_dh(u), sample_dh(n, 2, study=study)
    nominal = study.nominal_dh()
    pvalues = []
    for i, name in enumerate(space.factors):
        j = study.columns.index(name)
        spread = next(s for s in study.spreads if s.column == name)
        variates = u[:, space.variates(i)]
        if spread.per == "trajectory":  # one offset in every row ((nominal + offset) − nominal rounds)
            offset = dh[:, :, j] - nominal[:, j]
            assert np.allclose(offset, offset[:, :1], rtol=0, atol=1e-12), name
        if spread.dist == "normal":
            expected = nominal[:, j] + spread.std * (variates if spread.per == "step" else variates[:, :1])
            assert np.array_equal(dh[:, :, j], np.broadcast_to(expected, (n, study.n_steps))), name
        else:
            assert np.abs(dh[:, :, j] - nominal[:, j]).max() <= spread.half_width * (1 + 1e-12), name
        for t in (0, study.n_steps - 1):
            pvalues.append(stats.ks_2samp(dh[:, t, j], ref[:, t, j]).pvalue)
    # independent tests: Bonferroni at 1e-3 overall (seeded, so deterministic)
    assert min(pvalues) > 1e-3 / len(pvalues), pvalues


def test_factor_space_refuses_wrong_shapes() -> None:
    space = FactorSpace(SPEC_STUDY)
    with pytest.raises(ValueError, match=r"\(n, 26\)"):
        space.to_dh(np.zeros((3, 25)))
