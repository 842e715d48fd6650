"""The general chain: standard DH (against the specialised FK), modified DH and the Panda,
tools, URDF robots (KR16, IRB140, LBR iiwa 14 of rtb-data) and rotation vectors, each
against roboticstoolbox-python."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from app.domain.chain import Chain, Motion, rotvec_deg
from app.domain.kinematics import forward_kinematics
from app.domain.robots import ROBOTS
from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import sample_dh

FK_TOL_MM = 1e-9
ROT_TOL = 1e-12

RTB_URDFS = {  # rtb-data's processed URDFs and the xacro package each one's meshes name
    "kr16_2": ("kuka_description/kuka_kr16/urdf/kr16_2.urdf", {"kuka_kr16_support": "kuka_description/kuka_kr16"}),
    "irb140": ("abb_irb140_description/urdf/irb140.urdf", {"abb_irb140_support": "abb_irb140_description"}),
    "lbr_iiwa_14_r820": (
        "kuka_description/kuka_lbr_iiwa/urdf/lbr_iiwa_14_r820.urdf",
        {"kuka_lbr_iiwa_support": "kuka_description/kuka_lbr_iiwa"},
    ),
}


def rtb_urdf_path(name: str) -> Path:
    import rtbdata

    return Path(rtbdata.__file__).parent / "xacro" / RTB_URDFS[name][0]


def _rtb_urdf_robot(name: str, text: str | None = None) -> Any:
    """roboticstoolbox's own URDF loader on the file (or on ``text``, the file edited)."""
    import roboticstoolbox as rtb
    from roboticstoolbox.models.URDF.URDFRobot import URDF_file

    source: Any = rtb_urdf_path(name) if text is None else io.StringIO(text)
    links, robot_name, _ = URDF_file(source, extra_packages=RTB_URDFS[name][1])
    return rtb.Robot(links, name=robot_name)


def _urdf_study(name: str, tmp: Path, **extra: Any) -> Study:
    path = rtb_urdf_path(name)
    text = path.read_text(encoding="utf-8")
    doc = {
        "name": "urdf",
        "robot": {"urdf": path.name, "base": "base_link", "tip": "tool0", "urdf_text": text},
        "path": [[0.0] * (7 if "iiwa" in name else 6)],
        "uncertainty": {},
        "tolerance_mm": 1.0,
    } | extra
    return Study.from_dict(doc)


def _random_path(study: Study, rng: np.random.Generator, rows: int) -> list[list[float]]:
    assert study.urdf is not None
    limits = np.degrees([j.limit_rad for j in study.urdf.moving])
    return rng.uniform(limits[:, 0] * 0.9, limits[:, 1] * 0.9, (rows, len(limits))).round(4).tolist()


# --- standard DH: the chain against the specialised FK -------------------------------------------


def test_the_chain_of_a_standard_table_equals_the_specialised_fk() -> None:
    dh = sample_dh(500, 3, study=SPEC_STUDY)
    dh[:100] += np.random.default_rng(0).normal(0.0, 5.0, dh[:100].shape) * (np.arange(15) < 6)  # far from nominal too
    np.testing.assert_allclose(SPEC_STUDY.chain.position(dh), forward_kinematics(dh), rtol=0, atol=FK_TOL_MM)
    assert SPEC_STUDY.layout is not None  # SPEC's study keeps the specialised path


def _rtb_dh(study: Study, row: NDArray[np.float64]) -> Any:
    """roboticstoolbox's DHRobot (standard or modified) of one DH row of ``study``, with its tool."""
    import roboticstoolbox as rtb
    from spatialmath import SE3

    col = dict(zip(study.columns, row, strict=True))
    kind = rtb.RevoluteMDH if study.convention == "modified" else rtb.RevoluteDH
    links = [
        kind(d=col.get(f"d{i}", 0.0) / 1000, a=col.get(f"a{i}", 0.0) / 1000, alpha=np.deg2rad(col.get(f"alpha{i}", 0.0)))
        for i in range(1, study.n_joints + 1)
    ]
    tool = SE3(0, 0, study.flange_mm / 1000)
    tool *= SE3(*(col.get(f"tool.{f}", 0.0) / 1000 for f in "xyz"))
    tool *= SE3.RPY([col.get(f"tool.{f}", 0.0) for f in ("roll", "pitch", "yaw")], unit="deg", order="zyx")
    robot = rtb.DHRobot(links, tool=tool)
    return robot.fkine(np.deg2rad([col[f"theta{i}"] for i in range(1, study.n_joints + 1)]))


def _compare_with_rtb_dh(study: Study, dh: NDArray[np.float64]) -> None:
    position, rotation = study.chain.pose(dh)
    np.testing.assert_allclose(study.forward_kinematics(dh), position, rtol=0, atol=0)
    for i in range(len(dh)):
        for t in range(study.n_steps):
            ref = _rtb_dh(study, dh[i, t])
            np.testing.assert_allclose(position[i, t], ref.t * 1000, rtol=0, atol=FK_TOL_MM)
            np.testing.assert_allclose(rotation[i, t], ref.R, rtol=0, atol=ROT_TOL)


TOOL = {"xyz": [12.5, -30.0, 180.0], "rpy": [5.0, -20.0, 35.0]}


def test_the_panda_is_frankas_modified_table_with_its_flange() -> None:
    study = Study.from_dict(
        {"name": "panda", "robot": "Panda", "path": [[0, -30, 0, -120, 0, 90, 45], [10, -20, 5, -110, 5, 95, 40]],
         "uncertainty": {}, "tolerance_mm": 1.0}
    )  # fmt: skip
    assert study.convention == "modified" and study.flange_mm == 107.0 and study.layout is None
    assert study.columns == (
        "theta1", "theta2", "theta3", "theta4", "theta5", "theta6", "theta7",
        "d1", "d3", "d5", "a4", "a5", "a7", "alpha2", "alpha3", "alpha4", "alpha5", "alpha6", "alpha7",
    )  # fmt: skip
    _compare_with_rtb_dh(study, study.nominal_dh()[None])
    # roboticstoolbox's own Panda (Franka's table with d7 = the flange), its hand taken off
    import roboticstoolbox as rtb

    panda = rtb.models.DH.Panda()
    from spatialmath import SE3

    panda.tool = SE3()
    for row in study.path_deg:
        ref = panda.fkine(np.deg2rad(row))
        position, rotation = study.chain.pose(study.nominal_dh()[study.path_deg.index(row)])
        np.testing.assert_allclose(position, ref.t * 1000, rtol=0, atol=FK_TOL_MM)
        np.testing.assert_allclose(rotation, ref.R, rtol=0, atol=ROT_TOL)


@pytest.mark.parametrize("robot", ["Panda", "UR10e", "Puma560"])
def test_a_tool_with_uncertain_columns_matches_roboticstoolbox(robot: str) -> None:
    n = len(ROBOTS[robot].joints)
    rng = np.random.default_rng(n)
    spreads: dict[str, Any] = {f"tool.{f}": {"dist": "normal", "std": 0.5} for f in ("x", "y", "z", "roll", "pitch", "yaw")}
    spreads |= {f"theta{i}": {"dist": "normal", "std": 1.0} for i in range(1, n + 1)}
    spreads |= {"a2": {"dist": "normal", "std": 1.0}, "alpha3": {"dist": "normal", "std": 0.5}}
    study = Study.from_dict(
        {"name": "tool", "robot": robot, "path": rng.uniform(-150, 150, (2, n)).round(2).tolist(),
         "uncertainty": spreads, "tolerance_mm": 1.0, "tool": TOOL}
    )  # fmt: skip
    assert study.columns[-6:] == ("tool.x", "tool.y", "tool.z", "tool.roll", "tool.pitch", "tool.yaw")
    _compare_with_rtb_dh(study, sample_dh(3, 4, study=study))


def test_a_standard_table_with_a_modified_convention_is_another_arm() -> None:
    table = {"dh": [{"d": 100, "a": 0, "alpha": 0}, {"d": 0, "a": 300, "alpha": 90}, {"d": 50, "a": 250, "alpha": -90}]}
    doc = {"name": "m", "path": [[10, 20, 30]], "uncertainty": {}, "tolerance_mm": 1.0}
    standard = Study.from_dict(doc | {"robot": table})
    modified = Study.from_dict(doc | {"robot": table | {"convention": "modified"}})
    assert standard.columns == modified.columns
    _compare_with_rtb_dh(modified, modified.nominal_dh()[None])
    assert np.abs(standard.nominal_trajectory_mm() - modified.nominal_trajectory_mm()).max() > 10
    assert modified.to_dict()["robot"]["convention"] == "modified" and "convention" not in standard.to_dict()["robot"]


# --- URDF robots against roboticstoolbox's URDF loader -------------------------------------------


@pytest.mark.parametrize("name", sorted(RTB_URDFS))
def test_urdf_chains_match_roboticstoolbox(name: str, tmp_path: Path) -> None:
    rng = np.random.default_rng(len(name))
    study = _urdf_study(name, tmp_path)
    study = Study.from_dict(study.to_dict() | {"path": _random_path(study, rng, 6)})
    robot = _rtb_urdf_robot(name)
    position, rotation = study.chain.pose(study.nominal_dh())
    for t, row in enumerate(study.path_deg):
        ref = robot.fkine(np.deg2rad(row), end="tool0")
        np.testing.assert_allclose(position[t], ref.t * 1000, rtol=0, atol=FK_TOL_MM)
        np.testing.assert_allclose(rotation[t], ref.R, rtol=0, atol=ROT_TOL)


def _edit_origin(text: str, joint: str, xyz: list[float], rpy: list[float]) -> str:
    """The URDF with ``joint``'s origin replaced (lxml, as a calibration tool would write it)."""
    from lxml import etree

    root = etree.fromstring(text.encode())
    element = next(j for j in root.iter("joint") if j.get("name") == joint)
    origin = element.find("origin")
    if origin is None:
        origin = etree.SubElement(element, "origin")
    origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
    origin.set("rpy", " ".join(repr(float(v)) for v in rpy))
    return str(etree.tostring(root, encoding="unicode"))


def test_uncertain_origin_columns_mean_the_urdfs_numbers(tmp_path: Path) -> None:
    """A DH row whose origin columns are moved gives the FK of the URDF with those numbers
    written in (by roboticstoolbox's loader), at nominal and at moved values."""
    fields = ("x", "y", "z", "roll", "pitch", "yaw")
    spreads = {f"joint_a3.{f}": {"dist": "normal", "std": 0.5} for f in fields}
    spreads |= {f"joint_a6-tool0.{f}": {"dist": "normal", "std": 0.5} for f in fields}
    study = _urdf_study("kr16_2", tmp_path, uncertainty=spreads, path=[[10, -60, 80, 20, 40, -30]])
    assert study.columns[6:12] == tuple(f"joint_a3.{f}" for f in fields)
    nominal = study.nominal_dh()[0]
    col = dict(zip(study.columns, nominal, strict=True))
    assert col["joint_a3.x"] == 680.0 and col["joint_a6-tool0.pitch"] == np.degrees(1.57079632679)
    moved = nominal + np.random.default_rng(5).normal(0.0, 2.0, nominal.shape) * (np.arange(len(nominal)) >= 6)
    text = study.urdf.text if study.urdf else ""
    for row in (nominal, moved):
        m = dict(zip(study.columns, row, strict=True))
        for joint in ("joint_a3", "joint_a6-tool0"):
            xyz = [m[f"{joint}.{f}"] / 1000 for f in "xyz"]
            rpy = [float(np.deg2rad(m[f"{joint}.{f}"])) for f in ("roll", "pitch", "yaw")]
            text = _edit_origin(text, joint, xyz, rpy)
        ref = _rtb_urdf_robot("kr16_2", text).fkine(np.deg2rad(row[:6]), end="tool0")
        position, rotation = study.chain.pose(row)
        np.testing.assert_allclose(position, ref.t * 1000, rtol=0, atol=FK_TOL_MM)
        np.testing.assert_allclose(rotation, ref.R, rtol=0, atol=ROT_TOL)
        text = study.urdf.text if study.urdf else ""


def test_an_oblique_axis_and_a_tool_on_a_urdf_are_the_4x4_product(tmp_path: Path) -> None:
    """An axis that is no frame axis, against the textbook product ``Π origin_i · Rot(axis_i, q_i)``
    · tool (scipy's rotation from axis and angle; roboticstoolbox's loader turns the child frame
    with such an axis, which URDF does not)."""
    from app.domain.urdf import origin_matrix

    text = rtb_urdf_path("irb140").read_text().replace('<axis xyz="1 0 0"/>', '<axis xyz="0.6 0.8 0"/>', 1)
    study = Study.from_dict(
        {"name": "oblique", "robot": {"urdf": "x.urdf", "base": "base_link", "tip": "tool0", "urdf_text": text},
         "path": [[10, 20, -30, 40, 50, 60]], "uncertainty": {}, "tolerance_mm": 1.0, "tool": TOOL}
    )  # fmt: skip
    assert study.urdf is not None and study.urdf.joints[3].axis == (0.6, 0.8, 0.0)
    q = iter(np.deg2rad(study.path_deg[0]))
    total = np.eye(4)
    for joint in study.urdf.joints:
        total = total @ origin_matrix(tuple(v * 1000 for v in joint.xyz_m), joint.rpy_rad)
        if joint.moving:
            turn = np.eye(4)
            turn[:3, :3] = Rotation.from_rotvec(np.array(joint.axis) * next(q)).as_matrix()
            total = total @ turn
    total = total @ origin_matrix(tuple(TOOL["xyz"]), tuple(np.deg2rad(TOOL["rpy"])))
    position, rotation = study.chain.pose(study.nominal_dh()[0])
    np.testing.assert_allclose(position, total[:3, 3], rtol=0, atol=FK_TOL_MM)
    np.testing.assert_allclose(rotation, total[:3, :3], rtol=0, atol=ROT_TOL)


# --- rotation vectors ------------------------------------------------------------------------------


def test_rotation_vectors_are_in_the_nominal_frame() -> None:
    rng = np.random.default_rng(1)
    nominal = Rotation.random(5, random_state=2).as_matrix()
    small = rng.normal(0.0, 0.01, (5, 3))  # deg
    rotation = nominal @ Rotation.from_rotvec(small, degrees=True).as_matrix()
    np.testing.assert_allclose(rotvec_deg(nominal, rotation), small, rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(rotvec_deg(nominal, nominal), np.zeros((5, 3)))


def test_a_chain_folds_constants_and_rotates_about_the_right_axes() -> None:
    chain = Chain([Motion.translate(0, None, 100.0), Motion.rotate(2, 0), Motion.translate(0, None, 50.0),
                   Motion.rotate(1, None, np.pi / 2), Motion.translate(2, 1)], 2, [0])  # fmt: skip
    assert len(chain.steps) == 4  # T(100) folded; T(50) Ry(90°) folded into one fixed transform
    position, rotation = chain.pose(np.array([90.0, 10.0]))
    # T(100) Rz(90) T(50 x) Ry(90) T(10 z): x → 100, then along y by 50; then z' = x of the frame
    np.testing.assert_allclose(position, [100.0, 50.0 + 10.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rotation @ [0, 0, 1], [0.0, 1.0, 0.0], atol=1e-15)
