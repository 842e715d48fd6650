"""URDF robots as studies: the chain from base to tip, its columns, limits, the text kept
with the study, and every bad input refused in one line (tests/fixtures/arm3.urdf)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.domain.study import Study, StudyError, load_study

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
ARM3 = FIXTURES / "arm3.urdf"


def _doc(**changes: Any) -> dict[str, Any]:
    doc = {
        "name": "arm3",
        "robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "tool0"},
        "path": [[0, 10, 20], [10, 20, 30]],
        "uncertainty": {"theta1": {"dist": "normal", "std": 0.01}, "elbow.x": {"dist": "normal", "std": 0.1}},
        "tolerance_mm": 0.5,
    }
    doc.update(changes)
    return doc


@pytest.fixture
def study_dir(tmp_path: Path) -> Path:
    shutil.copy(ARM3, tmp_path / "arm3.urdf")
    return tmp_path


def _write(directory: Path, doc: dict[str, Any]) -> Path:
    path = directory / "s.study.json"
    path.write_text(json.dumps(doc))
    return path


def test_the_chain_its_columns_and_the_text_kept_with_the_study(study_dir: Path) -> None:
    study = load_study(_write(study_dir, _doc()))
    assert study.urdf is not None
    assert [j.name for j in study.urdf.joints] == ["shoulder", "elbow", "wrist", "flange"]  # the branches left out
    assert study.columns == ("theta1", "theta2", "theta3", "elbow.x")
    assert study.n_joints == 3 and study.nominal_dh()[0, 3] == 50.0  # 0.05 m in mm
    assert study.spreads[1].per == "trajectory"
    doc = study.to_dict()
    assert doc["robot"]["urdf_text"] == ARM3.read_text() and len(doc["robot"]["urdf_sha256"]) == 64
    (study_dir / "arm3.urdf").unlink()  # the study travels with its text: no file needed
    again = Study.from_dict(json.loads(json.dumps(doc)))
    assert again == study
    np.testing.assert_array_equal(again.nominal_trajectory_mm(), study.nominal_trajectory_mm())


def test_meshes_are_never_loaded(study_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import trimesh

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("a mesh was loaded")

    monkeypatch.setattr(trimesh, "load", refuse)
    monkeypatch.setattr(trimesh, "load_mesh", refuse)
    study = load_study(_write(study_dir, _doc()))  # arm3.urdf names package://nowhere/meshes/base.dae
    assert study.urdf is not None and "nowhere" in study.urdf.text


def test_a_hash_that_does_not_match_the_text_is_refused(study_dir: Path) -> None:
    doc = load_study(_write(study_dir, _doc())).to_dict()
    doc["robot"]["urdf_text"] = doc["robot"]["urdf_text"].replace("0.4", "0.5")
    with pytest.raises(StudyError, match=r"^robot.urdf_sha256: .* is not the SHA-256 of urdf_text"):
        Study.from_dict(doc)


BAD_URDF = [
    ("not xml at all", r"robot.urdf: arm3.urdf: not well-formed XML"),
    ("<robot name='x'><link name='a'></robot>", r"not well-formed XML"),
    ("<!DOCTYPE r [<!ENTITY e 'x'>]><robot name='r'/>", r"declares a DOCTYPE"),
    ("<sdf version='1.6'/>", r"the root element is <sdf>, not <robot>"),
]


@pytest.mark.parametrize(("text", "message"), BAD_URDF)
def test_a_urdf_that_is_not_one_is_refused(study_dir: Path, text: str, message: str) -> None:
    (study_dir / "arm3.urdf").write_text(text)
    with pytest.raises(StudyError, match=message) as info:
        load_study(_write(study_dir, _doc()))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "nose"}}, r"tip: no link 'nose' in the URDF"),
        ({"robot": {"urdf": "arm3.urdf", "base": "link_2", "tip": "camera"}}, r"tip: link 'camera' is not reachable from base 'link_2'"),
        ({"robot": {"urdf": "arm3.urdf", "base": "tool0", "tip": "base_link"}}, r"not reachable from base 'tool0'"),
        ({"robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "slider"}}, r"joint 'rail' on the chain base_link → slider is prismatic"),
        ({"robot": {"urdf": "missing.urdf", "base": "base_link", "tip": "tool0"}}, r"robot.urdf: .*missing.urdf: no such file"),
        ({"robot": {"urdf": "arm3.urdf", "base": "base_link"}}, r"robot.tip: Field required"),
        ({"uncertainty": {"knee.x": {"dist": "normal", "std": 0.1}}}, r"uncertainty.knee.x: the chain base_link → tool0 has no joint 'knee'"),
        ({"uncertainty": {"elbow.w": {"dist": "normal", "std": 0.1}}}, r"uncertainty.elbow.w: unknown column"),
        ({"uncertainty": {"theta4": {"dist": "normal", "std": 0.1}}}, r"uncertainty.theta4: unknown column"),
        ({"uncertainty": {"d1": {"dist": "normal", "std": 0.1}}}, r"uncertainty.d1: unknown column"),
        ({"path": [[0, 90, 0]]}, r"path.0.1: 90 deg is beyond joint elbow's limit \[-85.9437, 85.9437\] deg"),
        ({"path": [[0, 0]]}, r"path.0: expected 3 joint angles"),
    ],
)
def test_bad_urdf_studies_are_refused_naming_the_key(study_dir: Path, changes: dict[str, Any], message: str) -> None:
    with pytest.raises(StudyError, match=message) as info:
        load_study(_write(study_dir, _doc(**changes)))
    assert "\n" not in str(info.value)


def test_a_continuous_joint_has_no_limit(study_dir: Path) -> None:
    study = load_study(_write(study_dir, _doc(path=[[0, 10, 359]])))
    assert study.urdf is not None and study.urdf.moving[2].limit_rad is None
