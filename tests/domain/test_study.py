"""Studies: the file of STUDY.md read and checked, columns, nominal, bounds, presets."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.domain import kinematics
from app.domain.robots import ROBOTS
from app.domain.study import SPEC_STUDY, Study, StudyError, load_study

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
UR_COLUMNS = kinematics.COLUMNS


def _study(**changes: Any) -> dict[str, Any]:
    doc = SPEC_STUDY.to_dict()
    doc.update(changes)
    return doc


def test_spec_study_is_studys_own_text_and_specs_problem() -> None:
    from_file = load_study(FIXTURES / "ur5-paper.study.json")  # copied from STUDY.md
    assert from_file == SPEC_STUDY
    assert SPEC_STUDY.columns == UR_COLUMNS
    # SPEC's Tables 1 and 2: the nominal UR5, theta5 commanded from -90 to 90 deg in 10 steps
    table1 = {
        "theta1": 90.0, "theta2": -28.4, "theta3": 89.82, "theta4": 58.67, "theta5": 0.0,
        "theta6": -179.99, "d1": 89.2, "d4": 109.4, "d5": 94.75, "d6": 82.5,
        "a2": 425.0, "a3": 392.0, "alpha1": 90.0, "alpha4": 90.0, "alpha5": -90.0,
    }  # fmt: skip
    expected = np.tile([table1[c] for c in UR_COLUMNS], (10, 1))
    expected[:, UR_COLUMNS.index("theta5")] = np.linspace(-90.0, 90.0, 10)
    assert np.array_equal(SPEC_STUDY.nominal_dh(), expected)
    assert np.array_equal(SPEC_STUDY.nominal_trajectory_mm(), kinematics.forward_kinematics(expected))
    assert SPEC_STUDY.tolerance_mm == 1.35
    spreads = {s.column: s for s in SPEC_STUDY.spreads}
    assert spreads["a2"].std == pytest.approx(0.425) and spreads["a2"].per == "trajectory"
    assert spreads["theta5"].dist == "uniform" and spreads["theta5"].per == "step"
    assert SPEC_STUDY.uncertain_columns == ("theta1", "theta5", "d1", "d4", "d5", "d6", "a2", "a3")


@pytest.mark.parametrize("preset", [p for p in ROBOTS if p.startswith("UR")])
def test_every_ur_preset_has_specs_fifteen_columns(preset: str) -> None:
    study = Study.from_dict(_study(robot=preset, uncertainty={}))
    assert study.columns == UR_COLUMNS
    nominal = study.nominal_dh()[0]
    assert nominal[UR_COLUMNS.index("a2")] < 0 and nominal[UR_COLUMNS.index("a3")] < 0  # as published


def test_puma_columns_follow_the_rule() -> None:
    study = Study.from_dict(_study(robot="Puma560", uncertainty={"d2": {"dist": "normal", "std": 0.1}}))
    # d2 is zero in the table but uncertain, so it is a column; a1 is zero and not listed
    assert study.columns == (
        "theta1", "theta2", "theta3", "theta4", "theta5", "theta6",
        "d1", "d2", "d3", "d4", "a2", "a3", "alpha1", "alpha3", "alpha4", "alpha5",
    )  # fmt: skip
    assert study.describe_bounds(study.columns.index("d2")) == "[-10000, 10000] mm"  # zero nominal: either sign


def test_path_from_to_is_a_line_in_joint_space() -> None:
    study = Study.from_dict(_study(path={"from": [0, 0, 0, 0, 0, 0], "to": [90, 45, 0, 0, -30, 10], "steps": 4}))
    path = np.array(study.path_deg)
    assert path.shape == (4, 6)
    assert np.array_equal(path[:, 0], [0, 30, 60, 90]) and np.array_equal(path[:, 4], [0, -10, -20, -30])


def test_defaults_of_per_and_uniform_half_width() -> None:
    study = Study.from_dict(
        _study(uncertainty={"theta2": {"dist": "uniform", "std": 0.01}, "alpha1": {"dist": "normal", "std": 0.1}})
    )
    spreads = {s.column: s for s in study.spreads}
    assert spreads["theta2"].per == "step" and spreads["alpha1"].per == "trajectory"
    assert spreads["theta2"].half_width == pytest.approx(0.01 * math.sqrt(3))


def test_round_trip_through_json() -> None:
    study = Study.from_dict(_study(robot="UR10e", uncertainty={"a2": {"dist": "normal", "rel_std": 0.002}}))
    again = Study.from_dict(json.loads(json.dumps(study.to_dict())))
    assert again == study and hash(again) == hash(study)
    assert again.to_dict()["uncertainty"]["a2"] == {"dist": "normal", "rel_std": 0.002, "per": "trajectory"}


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"robot": "UR99"}, "robot: unknown preset 'UR99'"),
        ({"robot": {"dh": [{"d": 1, "a": 2}]}}, "robot.dh.0.alpha: Field required"),
        ({"robot": {"dh": [{"d": 1, "a": 2, "alpha": 0, "theta": 0}]}}, "robot.dh.0.theta: Extra inputs"),
        ({"robot": {"dh": [{"d": 1e5, "a": 2, "alpha": 0}]}}, "robot.dh.0.d: 100000 is beyond ±10000"),
        ({"path": [[1, 2, 3]]}, "path.0: expected 6 joint angles"),
        ({"path": []}, "path: expected at least one row"),
        ({"path": [[0, 0, 0, 0, 0, 400]]}, "path.0.5: 400 deg is beyond ±360"),
        ({"path": {"from": [0] * 6, "to": [1] * 6, "steps": 1}}, "path.steps: Input should be greater than or equal to 2"),
        ({"path": {"from": [0] * 5, "to": [1] * 6, "steps": 3}}, "path.from: expected 6 joint angles, got 5"),
        ({"uncertainty": {"theta9": {"dist": "normal", "std": 1}}}, "uncertainty.theta9: unknown column"),
        ({"uncertainty": {"beta1": {"dist": "normal", "std": 1}}}, "uncertainty.beta1: unknown column"),
        ({"uncertainty": {"a2": {"dist": "normal", "std": -1}}}, "uncertainty.a2.std: Input should be greater than or equal to 0"),
        ({"uncertainty": {"a2": {"dist": "normal", "std": 1, "rel_std": 0.1}}}, "uncertainty.a2: give exactly one"),
        ({"uncertainty": {"a2": {"dist": "normal"}}}, "uncertainty.a2: give exactly one"),
        ({"uncertainty": {"a2": {"dist": "cauchy", "std": 1}}}, "uncertainty.a2.dist"),
        ({"uncertainty": {"a2": {"dist": "normal", "std": 1, "per": "day"}}}, "uncertainty.a2.per"),
        ({"uncertainty": {"a1": {"dist": "normal", "rel_std": 0.1}}}, "uncertainty.a1.rel_std: the nominal is 0"),
        ({"uncertainty": {"theta1": {"dist": "normal", "rel_std": 0.1}}}, "uncertainty.theta1.rel_std"),
        ({"uncertainty": {"a2": {"dist": "normal", "std": 100}}}, "uncertainty.a2: a spread of 100 mm would cross zero"),
        ({"tolerance_mm": 0}, "tolerance_mm: Input should be greater than 0"),
        ({"tolerance_mm": math.nan}, "tolerance_mm: Input should be a finite number"),
        ({"tolerance_mm": math.inf}, "tolerance_mm: Input should be a finite number"),
        ({"name": "Has Spaces"}, "name: String should match pattern"),
        ({"colour": "red"}, "colour: Extra inputs are not permitted"),
        ({"tool": {"xyz": [1, 2]}}, "tool.xyz: List should have at least 3 items"),
        ({"tool": {"xyz": [1, 2, 3], "rpy": [0, 0, 0, 0]}}, "tool.rpy: List should have at most 3 items"),
        ({"tool": {"xyz": [1, 2, 3], "offset": 4}}, "tool.offset: Extra inputs"),
        ({"robot": {"dh": [{"d": 1, "a": 2, "alpha": 0}], "convention": "craig"}},
         "robot.convention: Input should be 'standard' or 'modified'"),
        ({"orientation_tolerance_deg": 0}, "orientation_tolerance_deg: Input should be greater than 0"),
        ({"orientation_tolerance_deg": -0.5}, "orientation_tolerance_deg: Input should be greater than 0"),
        ({"orientation_tolerance_deg": 200}, "orientation_tolerance_deg: Input should be less than or equal to 180"),
        ({"uncertainty": {"tool.w": {"dist": "normal", "std": 1}}}, "uncertainty.tool.w: unknown column"),
        ({"uncertainty": {"tool.z": {"dist": "normal", "rel_std": 0.1}}}, "uncertainty.tool.z.rel_std: the nominal is 0"),
    ],
)
def test_bad_studies_are_refused_naming_the_key(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(StudyError) as info:
        Study.from_dict(_study(**changes))
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_key_and_not_an_object() -> None:
    doc = _study()
    del doc["path"]
    with pytest.raises(StudyError, match=r"^path: Field required"):
        Study.from_dict(doc)
    with pytest.raises(StudyError, match=r"^study: expected a JSON object"):
        Study.from_dict([1, 2])


def test_load_study_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(StudyError, match="no such study file"):
        load_study(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(StudyError, match=r"bad.json: not valid JSON"):
        load_study(bad)
    nan = tmp_path / "nan.json"
    nan.write_text(json.dumps(_study()).replace("1.35", "NaN"))
    with pytest.raises(StudyError, match=r"nan.json: tolerance_mm: Input should be a finite number"):
        load_study(nan)


def test_a_tool_and_an_orientation_tolerance_are_part_of_the_study() -> None:
    study = Study.from_dict(
        _study(tool={"xyz": [0, 0, 150]}, orientation_tolerance_deg=0.05,
               uncertainty={"tool.z": {"dist": "normal", "std": 0.2}, "theta1": {"dist": "normal", "std": 0.01}})
    )  # fmt: skip
    assert study.columns == (*UR_COLUMNS, "tool.z") and study.units[-1] == "mm"
    assert study.layout is None and study.orientation and study.spreads[-1].per == "trajectory"
    assert study.describe_bounds(study.n_columns - 1) == "[-10000, 10000] mm"  # no sign rule beyond DH lengths
    # the tool's 150 mm along the flange's z axis
    flange = SPEC_STUDY.chain.pose(SPEC_STUDY.nominal_dh())
    np.testing.assert_allclose(study.nominal_trajectory_mm(), flange[0] + 150.0 * flange[1][..., :, 2], atol=1e-9)
    doc = study.to_dict()
    assert doc["tool"] == {"xyz": [0.0, 0.0, 150.0], "rpy": [0.0, 0.0, 0.0]} and doc["orientation_tolerance_deg"] == 0.05
    assert Study.from_dict(json.loads(json.dumps(doc))) == study
    assert "tool" not in SPEC_STUDY.to_dict() and "orientation_tolerance_deg" not in SPEC_STUDY.to_dict()
    position, rotvec = study.exact(study.nominal_dh()[None])
    assert rotvec is not None and np.array_equal(rotvec, np.zeros_like(rotvec))
    np.testing.assert_array_equal(position[0], study.nominal_trajectory_mm())
