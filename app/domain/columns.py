"""A study's columns (STUDY.md, "Columns") and the serial chain they drive.

A DH matrix has one row per step and one column per parameter that moves the arm: every
joint angle, then the DH table's non-zero or uncertain ``d``, ``a`` and ``alpha`` (a DH
robot), or the uncertain numbers of the joints' origins ``<joint>.<x|y|z|roll|pitch|yaw>``
(a URDF robot), then the tool's non-zero or uncertain ``tool.<x|y|z|roll|pitch|yaw>``.
:func:`build_chain` turns a robot and its columns into the :class:`app.domain.chain.Chain`
of elementary motions whose last frame is the tool centre point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from app.domain.chain import Chain, Motion
from app.domain.robots import Convention, Joint
from app.domain.urdf import UrdfJoint

__all__ = ["FIELDS", "Column", "Tool", "build_chain", "dh_columns", "urdf_columns"]

Kind = Literal["theta", "d", "a", "alpha", "origin", "tool"]
FIELDS = ("x", "y", "z", "roll", "pitch", "yaw")
_ANGLE_FIELDS = ("roll", "pitch", "yaw")
# The sampler's draw order of kinds: SPEC's lengths were first drawn as a2 a3 d1 d4 d5 d6,
# then theta1 theta5 (the data of every seed depend on it); origins and tools come after.
_DRAW_ORDER: dict[str, int] = {"a": 0, "d": 1, "alpha": 2, "theta": 3, "origin": 4, "tool": 5}


@dataclass(frozen=True)
class Tool:
    """A fixed transform from the last frame to the tool centre point, mm and deg."""

    xyz_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def value(self, field: str) -> float:
        index = FIELDS.index(field)
        return self.xyz_mm[index] if index < 3 else self.rpy_deg[index - 3]


@dataclass(frozen=True)
class Column:
    """One column: its name, what it is and its nominal value (none for a joint angle,
    whose nominal is the path's)."""

    name: str
    kind: Kind
    joint: int  # 1-based: the DH joint, the joint angle's joint, or the URDF chain's joint; 0 for the tool
    field: str = ""  # origin and tool: x, y, z, roll, pitch or yaw
    nominal: float = 0.0

    @property
    def angle(self) -> bool:
        return self.kind in ("theta", "alpha") or self.field in _ANGLE_FIELDS

    @property
    def unit(self) -> str:
        return "deg" if self.angle else "mm"

    @property
    def dh_length(self) -> bool:
        """A DH length, which keeps its nominal's sign (STUDY.md)."""
        return self.kind in ("d", "a")

    @property
    def draw_key(self) -> tuple[int, int, int]:
        """The sampler's order within a draw group: kind (a, d, alpha, theta, origin, tool),
        joint, field."""
        return _DRAW_ORDER[self.kind], self.joint, FIELDS.index(self.field) if self.field else 0


def _tool_columns(tool: Tool | None, listed: set[str]) -> list[Column]:
    tool = tool or Tool()
    return [
        Column(f"tool.{f}", "tool", 0, f, tool.value(f))
        for f in FIELDS
        if tool.value(f) != 0.0 or f"tool.{f}" in listed
    ]


def dh_columns(joints: tuple[Joint, ...], listed: set[str], tool: Tool | None) -> tuple[Column, ...]:
    """theta1 … thetan, then the d, a and alpha that are non-zero or listed, then the tool's."""
    cols = [Column(f"theta{i + 1}", "theta", i + 1) for i in range(len(joints))]
    for kind in ("d", "a", "alpha"):
        for i, joint in enumerate(joints):
            value, name = getattr(joint, kind), f"{kind}{i + 1}"
            if value != 0.0 or name in listed:
                cols.append(Column(name, kind, i + 1, nominal=float(value)))
    return (*cols, *_tool_columns(tool, listed))


def _origin_value(joint: UrdfJoint, field: str) -> float:
    """An origin's number in the study's units: mm for xyz (URDF: m), deg for rpy (rad)."""
    index = FIELDS.index(field)
    return joint.xyz_m[index] * 1000.0 if index < 3 else math.degrees(joint.rpy_rad[index - 3])


def urdf_columns(joints: tuple[UrdfJoint, ...], listed: set[str], tool: Tool | None) -> tuple[Column, ...]:
    """theta1 … thetan of the moving joints, then each listed origin number by joint and
    field, then the tool's."""
    moving = [j for j in joints if j.moving]
    cols = [Column(f"theta{i + 1}", "theta", i + 1) for i in range(len(moving))]
    for k, joint in enumerate(joints):
        for f in FIELDS:
            name = f"{joint.name}.{f}"
            if name in listed:
                cols.append(Column(name, "origin", k + 1, f, _origin_value(joint, f)))
    return (*cols, *_tool_columns(tool, listed))


# --- the chain -----------------------------------------------------------------------------------


class _Motions:
    """Motions of a chain, each by its column when it has one, else by the constant."""

    def __init__(self, columns: tuple[Column, ...]) -> None:
        self.index = {c.name: j for j, c in enumerate(columns)}
        self.out: list[Motion] = []

    def add(self, kind: str, axis: int, name: str, constant: float, *, angle: bool, sign: float = 1.0) -> None:
        """Translate (``"T"``, mm) or rotate (``"R"``, deg) by column ``name`` or ``constant``;
        a zero constant is no motion."""
        column = self.index.get(name)
        if column is None and constant == 0.0:
            return
        value = math.radians(constant) if angle else constant
        motion = Motion.rotate if kind == "R" else Motion.translate
        self.out.append(motion(axis, column, value, sign))

    def add_raw(self, motion: Motion) -> None:
        self.out.append(motion)


def _rpy_xyz(m: _Motions, prefix: str, xyz_mm: tuple[float, ...], rpy: tuple[float, ...], *, rpy_in_deg: bool) -> None:
    """``T(x) T(y) T(z) Rz(yaw) Ry(pitch) Rx(roll)``: URDF's origin and the tool's transform."""
    for axis, f in enumerate(("x", "y", "z")):
        m.add("T", axis, f"{prefix}.{f}", xyz_mm[axis], angle=False)
    for f, axis, value in (("yaw", 2, rpy[2]), ("pitch", 1, rpy[1]), ("roll", 0, rpy[0])):
        if f"{prefix}.{f}" in m.index or rpy_in_deg:
            m.add("R", axis, f"{prefix}.{f}", value if rpy_in_deg else math.degrees(value), angle=True)
        elif value != 0.0:  # a constant URDF angle stays in radians, exactly as the file has it
            m.add_raw(Motion.rotate(axis, None, value))


def _axis_frame(axis: tuple[float, float, float]) -> NDArray[np.float64]:
    """A rotation whose z column is ``axis``."""
    z = np.asarray(axis, dtype=np.float64)
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _joint_rotation(m: _Motions, joint: UrdfJoint, theta: str) -> None:
    """The joint's angle about its axis: a frame axis (with its sign) when it is one, else
    through a fixed frame whose z is the axis."""
    axis = np.asarray(joint.axis)
    unit = np.flatnonzero(np.abs(axis) == 1.0)
    if len(unit) == 1:
        m.add("R", int(unit[0]), theta, 0.0, angle=True, sign=float(axis[unit[0]]))
        return
    frame = _axis_frame(joint.axis)
    m.add_raw(Motion.fixed(frame))
    m.add("R", 2, theta, 0.0, angle=True)
    m.add_raw(Motion.fixed(frame.T))


def build_chain(
    columns: tuple[Column, ...],
    *,
    joints: tuple[Joint, ...] = (),
    convention: Convention = "standard",
    flange_mm: float = 0.0,
    urdf: tuple[UrdfJoint, ...] = (),
    tool: Tool | None = None,
) -> Chain:
    """The chain of a DH table (``joints``, ``convention``, ``flange_mm``) or of a URDF
    chain (``urdf``), then the tool; amounts from ``columns`` where they are columns."""
    m = _Motions(columns)
    for i, j in enumerate(joints, start=1):
        if convention == "modified":  # T_i = Rx(alpha_(i-1)) Tx(a_(i-1)) Rz(theta_i) Tz(d_i)
            m.add("R", 0, f"alpha{i}", j.alpha, angle=True)
            m.add("T", 0, f"a{i}", j.a, angle=False)
            m.add("R", 2, f"theta{i}", 0.0, angle=True)
            m.add("T", 2, f"d{i}", j.d, angle=False)
        else:  # T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)
            m.add("R", 2, f"theta{i}", 0.0, angle=True)
            m.add("T", 2, f"d{i}", j.d, angle=False)
            m.add("T", 0, f"a{i}", j.a, angle=False)
            m.add("R", 0, f"alpha{i}", j.alpha, angle=True)
    m.add("T", 2, "", flange_mm, angle=False)
    moving = 0
    for joint in urdf:
        xyz_mm = tuple(v * 1000.0 for v in joint.xyz_m)
        _rpy_xyz(m, joint.name, xyz_mm, joint.rpy_rad, rpy_in_deg=False)
        if joint.moving:
            moving += 1
            _joint_rotation(m, joint, f"theta{moving}")
    tool = tool or Tool()
    _rpy_xyz(m, "tool", tool.xyz_mm, tool.rpy_deg, rpy_in_deg=True)
    return Chain(m.out, len(columns), [j for j, c in enumerate(columns) if c.angle])
