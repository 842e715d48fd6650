"""Forward kinematics against the toolbox fixture, an independent 4×4 product, SPEC, and
roboticstoolbox-python for every robot preset and random tables."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from app.domain.kinematics import CHUNK_POSES, COLUMNS, DHLayout, forward_kinematics
from app.domain.robots import ROBOTS
from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import sample_dh as _sample

FIXTURE_NAME = "ur5_fk_reference.json"
# The fixture's DH inputs are written rounded to 10 decimals, so each is within this of the
# (unrounded) input the toolbox's positions were computed from.
INPUT_ROUNDING = 5e-11
FK_TOL_MM = 1e-9


def _fixture_path() -> Path | None:
    candidates = []
    if env := os.environ.get("ATGP_SHARED_DIR"):
        candidates += [Path(env) / "fixtures" / FIXTURE_NAME, Path(env) / FIXTURE_NAME]
    here = Path(__file__).resolve()
    # a copy kept with the tests, so that CI never skips them; the shared original beside the repo
    candidates += [here.parents[1] / "fixtures" / FIXTURE_NAME, here.parents[3] / "shared" / "fixtures" / FIXTURE_NAME]
    return next((p for p in candidates if p.is_file()), None)


@pytest.fixture(scope="module")
def fixture() -> dict[str, Any]:
    path = _fixture_path()
    if path is None:
        pytest.fail(f"{FIXTURE_NAME} not found in tests/fixtures, $ATGP_SHARED_DIR or ../shared/fixtures")
    data: dict[str, Any] = json.loads(path.read_text())
    assert tuple(data["columns"]) == COLUMNS
    assert len(data["cases"]) >= 1
    return data


def _cases(data: dict[str, Any]) -> list[tuple[str, NDArray[np.float64], NDArray[np.float64]]]:
    return [
        (c["name"], np.array(c["dh"], dtype=np.float64), np.array(c["position_mm"])) for c in data["cases"]
    ]


# --- an independent reference: the textbook product of 4×4 homogeneous matrices -------------


def _elementary(kind: str, value: NDArray[np.float64]) -> NDArray[np.float64]:
    """(..., 4, 4) matrices of one elementary motion: Rz/Rx (degrees) or Tz/Tx (mm)."""
    m = np.zeros((*value.shape, 4, 4))
    m[..., range(4), range(4)] = 1.0
    if kind in ("Rz", "Rx"):
        c, s = np.cos(np.radians(value)), np.sin(np.radians(value))
        i, j = (0, 1) if kind == "Rz" else (1, 2)
        m[..., i, i], m[..., i, j], m[..., j, i], m[..., j, j] = c, -s, s, c
    else:
        m[..., 2 if kind == "Tz" else 0, 3] = value
    return m


def reference_fk(dh: NDArray[np.float64]) -> NDArray[np.float64]:
    """T = Π_i Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i) with numpy matmul; the translation of T."""
    dh = np.asarray(dh, dtype=np.float64)
    col = {name: dh[..., k] for k, name in enumerate(COLUMNS)}
    zero = np.zeros(dh.shape[:-1])
    table = [  # (theta, d, a, alpha) per joint, standard DH
        (col["theta1"], col["d1"], zero, col["alpha1"]),
        (col["theta2"], zero, col["a2"], zero),
        (col["theta3"], zero, col["a3"], zero),
        (col["theta4"], col["d4"], zero, col["alpha4"]),
        (col["theta5"], col["d5"], zero, col["alpha5"]),
        (col["theta6"], col["d6"], zero, zero),
    ]
    t = _elementary("Tz", zero)  # identity
    for theta, d, a, alpha in table:
        for kind, value in (("Rz", theta), ("Tz", d), ("Tx", a), ("Rx", alpha)):
            t = t @ _elementary(kind, value)
    return t[..., :3, 3]


def _rounding_bound(dh: NDArray[np.float64], h: float = 1e-4) -> NDArray[np.float64]:
    """Σ_i |∂p/∂x_i| · 5e-11 per pose and axis, the Jacobian by central differences."""
    bound = np.zeros((*dh.shape[:-1], 3))
    for i in range(SPEC_STUDY.n_columns):
        step = np.zeros(SPEC_STUDY.n_columns)
        step[i] = h
        jac = (forward_kinematics(dh + step) - forward_kinematics(dh - step)) / (2 * h)
        bound += np.abs(jac) * INPUT_ROUNDING
    return bound


# --- the fixture ---------------------------------------------------------------------------


def test_nominal_case_matches_fixture(fixture: dict[str, Any]) -> None:
    (name, dh, expected), *_ = _cases(fixture)
    assert name == "nominal"
    assert np.array_equal(dh, SPEC_STUDY.nominal_dh())  # exact inputs: no rounding to explain
    assert np.abs(forward_kinematics(dh) - expected).max() <= FK_TOL_MM


def test_every_fixture_case_within_tolerance_plus_input_rounding(fixture: dict[str, Any]) -> None:
    cases = _cases(fixture)
    assert len(cases) == 25
    for name, dh, expected in cases:
        err = np.abs(forward_kinematics(dh) - expected)
        bound = FK_TOL_MM + _rounding_bound(dh)
        assert bound.max() < 1e-7, name  # the allowance stays tiny: a wrong FK cannot hide in it
        assert np.all(err <= bound), (name, float(err.max()), float(bound.min()))


def test_independent_matrix_product_agrees_on_fixture_inputs(fixture: dict[str, Any]) -> None:
    for name, dh, expected in _cases(fixture):
        ref = reference_fk(dh)
        assert np.abs(forward_kinematics(dh) - ref).max() <= FK_TOL_MM, name
        # and the reference itself reproduces the toolbox (same rounding allowance)
        assert np.all(np.abs(ref - expected) <= FK_TOL_MM + _rounding_bound(dh)), name


def test_independent_matrix_product_agrees_far_from_nominal() -> None:
    rng = np.random.default_rng(20240611)
    dh = np.empty((500, SPEC_STUDY.n_steps, SPEC_STUDY.n_columns))
    for k, name in enumerate(COLUMNS):
        if name.startswith(("theta", "alpha")):
            dh[..., k] = rng.uniform(-720.0, 720.0, dh.shape[:-1])
        else:
            dh[..., k] = rng.uniform(-1000.0, 1000.0, dh.shape[:-1])
    assert np.abs(forward_kinematics(dh) - reference_fk(dh)).max() <= FK_TOL_MM


def test_pinned_values_of_the_first_implementation() -> None:
    """Seed-0 samples 0, 4096, 4999, steps 1 and 10, from the pre-optimisation FK (a39ca58)."""
    from app.domain.uncertainty import sample_dh

    pinned = np.array(
        [
            [[109.53572800150546, 602.4030615701347, 349.6979928525322],
             [109.1539111333736, 685.204884716574, 206.91059687267534]],
            [[109.18248413902691, 602.1132543831292, 349.0843370449593],
             [109.42508969964733, 684.7619259970312, 206.36959742442718]],
            [[109.5108160715071, 602.4462094529721, 350.0479906927886],
             [109.56964903411843, 685.1690814279555, 207.28191112738494]],
        ]
    )  # fmt: skip
    p = forward_kinematics(sample_dh(5000, 0, study=SPEC_STUDY)[[0, 4096, 4999]])
    assert np.abs(p[:, [0, 9]] - pinned).max() <= 1e-12


# --- shapes, chunks and errors --------------------------------------------------------------


@pytest.mark.parametrize(
    "shape", [(SPEC_STUDY.n_columns,), (SPEC_STUDY.n_steps, SPEC_STUDY.n_columns), (4, SPEC_STUDY.n_steps, SPEC_STUDY.n_columns), (2, 3, 5, SPEC_STUDY.n_columns)]
)
def test_shapes(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(1)
    dh = SPEC_STUDY.nominal_dh()[0] + rng.normal(0.0, 1.0, shape)
    p = forward_kinematics(dh)
    assert p.shape == (*shape[:-1], 3)
    assert p.dtype == np.float64
    assert np.abs(p - reference_fk(dh)).max() <= FK_TOL_MM
    assert np.array_equal(p.reshape(-1, 3), forward_kinematics(dh.reshape(-1, SPEC_STUDY.n_columns)))


def test_empty_and_lists() -> None:
    assert forward_kinematics(np.empty((0, SPEC_STUDY.n_steps, SPEC_STUDY.n_columns))).shape == (0, SPEC_STUDY.n_steps, 3)
    as_list = forward_kinematics(SPEC_STUDY.nominal_dh().tolist())  # type: ignore[arg-type]
    assert np.array_equal(as_list, SPEC_STUDY.nominal_trajectory_mm())


@pytest.mark.parametrize("shape", [(14,), (SPEC_STUDY.n_steps, 16), (SPEC_STUDY.n_columns, SPEC_STUDY.n_steps), (3, 0), ()])
def test_bad_last_axis_raises(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="15 DH columns"):
        forward_kinematics(np.ones(shape))


def test_chunking_does_not_change_results() -> None:
    """Across chunk boundaries, with columns constant in some chunks and not in others."""
    n = 2 * CHUNK_POSES + 123
    dh = np.tile(SPEC_STUDY.nominal_dh()[0], (n, 1))
    rng = np.random.default_rng(2)
    dh[CHUNK_POSES + 7 :] += rng.normal(0.0, 5.0, (n - CHUNK_POSES - 7, SPEC_STUDY.n_columns))
    whole = forward_kinematics(dh)
    pieces = np.concatenate([forward_kinematics(dh[i : i + 1000]) for i in range(0, n, 1000)])
    assert np.abs(whole - pieces).max() <= 1e-12
    assert np.abs(whole - reference_fk(dh)).max() <= FK_TOL_MM
    assert np.all(whole[: CHUNK_POSES + 7] == whole[0])


@pytest.mark.parametrize("column", range(SPEC_STUDY.n_columns))
def test_nan_propagates_to_its_pose_only(column: int) -> None:
    dh = np.tile(SPEC_STUDY.nominal_dh(), (3, 1, 1))
    dh[1, 4, column] = np.nan
    p = forward_kinematics(dh)
    assert np.isnan(p[1, 4]).any()
    finite = np.ones((3, SPEC_STUDY.n_steps), dtype=bool)
    finite[1, 4] = False
    assert np.isfinite(p[finite]).all()


# --- SPEC's nominal trajectory --------------------------------------------------------------


def test_nominal_trajectory_matches_spec() -> None:
    p = SPEC_STUDY.nominal_trajectory_mm()
    assert p.shape == (SPEC_STUDY.n_steps, 3)
    assert np.abs(p[0] - [109.4, 602.0, 350.2]).max() <= 0.05
    assert np.abs(p[-1] - [109.4, 684.7, 207.4]).max() <= 0.05
    # SPEC's shape: x rises then falls, y rises, z falls
    assert np.argmax(p[:, 0]) not in (0, SPEC_STUDY.n_steps - 1)
    assert np.all(np.diff(p[:, 1]) > 0)
    assert np.all(np.diff(p[:, 2]) < 0)
    assert np.array_equal(SPEC_STUDY.nominal_dh()[:, COLUMNS.index("theta5")], np.linspace(-90, 90, SPEC_STUDY.n_steps))


# --- any n-joint standard-DH arm, against roboticstoolbox-python ---------------------------------



def _rtb_positions(layout: DHLayout, dh: NDArray[np.float64]) -> NDArray[np.float64]:
    """Positions from roboticstoolbox-python's DHRobot, built per pose (its own 4×4 products)."""
    import roboticstoolbox as rtb

    flat = dh.reshape(-1, layout.n_columns)
    out = np.empty((len(flat), 3))
    for k, row in enumerate(flat):
        links = []
        for _theta, i_d, i_a, i_alpha in layout.joints:
            d = row[i_d] / 1000 if i_d is not None else 0.0
            a = row[i_a] / 1000 if i_a is not None else 0.0
            alpha = np.deg2rad(row[i_alpha]) if i_alpha is not None else 0.0
            links.append(rtb.RevoluteDH(d=d, a=a, alpha=alpha))
        q = np.deg2rad([row[j[0]] for j in layout.joints])
        out[k] = rtb.DHRobot(links).fkine(q).t * 1000
    return out.reshape(*dh.shape[:-1], 3)


def _wide_study(robot: Any, n: int, rng: np.random.Generator) -> Study:
    """A study of ``robot`` with a random path and spreads on every parameter of every joint."""
    spreads = {f"theta{i}": {"dist": "normal", "std": 2.0} for i in range(1, n + 1)}
    spreads |= {f"d{i}": {"dist": "uniform", "std": 3.0} for i in range(1, n + 1)}
    spreads |= {f"alpha{i}": {"dist": "normal", "std": 1.0} for i in range(1, n + 1)}
    doc = {
        "name": "wide",
        "robot": robot,
        "path": rng.uniform(-180, 180, (3, n)).round(3).tolist(),
        "uncertainty": spreads,
        "tolerance_mm": 1.0,
    }
    return Study.from_dict(doc)


@pytest.mark.parametrize("preset", sorted(p for p in ROBOTS if ROBOTS[p].convention == "standard"))
def test_every_standard_preset_matches_roboticstoolbox(preset: str) -> None:
    rng = np.random.default_rng(sum(map(ord, preset)))
    study = _wide_study(preset, len(ROBOTS[preset].joints), rng)
    dh = _sample(8, 1, study=study)
    assert study.layout is not None
    np.testing.assert_allclose(forward_kinematics(dh, study.layout), _rtb_positions(study.layout, dh), rtol=0, atol=1e-9)


@pytest.mark.parametrize("n_joints", [1, 2, 3, 5, 7, 9])
def test_random_tables_match_roboticstoolbox(n_joints: int) -> None:
    rng = np.random.default_rng(n_joints)
    joints = [
        {"d": float(rng.choice([0.0, rng.uniform(-500, 500)])), "a": float(rng.choice([0.0, rng.uniform(-800, 800)])),
         "alpha": float(rng.choice([0.0, 90.0, -90.0, rng.uniform(-180, 180)]))}
        for _ in range(n_joints)
    ]  # fmt: skip
    study = _wide_study({"dh": joints}, n_joints, rng)
    dh = _sample(6, 2, study=study)
    assert study.layout is not None
    np.testing.assert_allclose(forward_kinematics(dh, study.layout), _rtb_positions(study.layout, dh), rtol=0, atol=1e-9)
    # the last joint's shortcut (no rotation of an on-axis origin) must hold with and without a_n
    assert study.forward_kinematics(dh).shape == (6, 3, 3)


def test_layout_reads_names_and_refuses_others() -> None:
    layout = DHLayout.from_columns(("theta1", "theta2", "a2", "alpha1"))
    assert layout.joints == ((0, None, None, 3), (1, None, 2, None))
    for bad in [("theta1", "x1"), ("theta1", "theta1"), ("theta2",), ("theta1", "d2")]:
        with pytest.raises(ValueError):
            DHLayout.from_columns(bad)
