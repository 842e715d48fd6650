"""Studies (docs/study-format.md): the user's arm, path, uncertainty and tolerances, read and checked.

A study file is parsed by :func:`load_study` (or :meth:`Study.from_dict`) into a frozen
:class:`Study`, which then answers everything the rest of the product asks of "the
problem": its columns and their units, the nominal matrix, trajectory and orientations,
the exact kinematics of its arm (a DH table in either convention or a URDF chain, and a
tool), the spreads of its uncertain columns, the bounds a DH matrix must keep
(:meth:`Study.check_dh`, :mod:`app.domain.study_io`), and a canonical JSON form for manifests (:meth:`Study.to_dict`),
which holds a URDF robot's text so that a bundle never needs the file. :data:`SPEC_STUDY`
is SPEC's problem as a study: the command line's default. Below the command line every
function takes its study as a required argument, so that none silently means the UR5.

Every problem with a file is a :class:`StudyError` whose message is one line naming the key.
The file's keys and types are :mod:`app.domain.studyfile`'s; the columns and the chain they
drive, :mod:`app.domain.columns`'.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from app.domain import study_io
from app.domain.chain import Chain, rotvec_deg
from app.domain.columns import Column, Tool, build_chain, dh_columns, urdf_columns
from app.domain.kinematics import DHLayout, forward_kinematics
from app.domain.robots import ROBOTS, Convention, Joint
from app.domain.studyfile import (
    ANGLE_LIMIT_DEG,
    LENGTH_MAX_MM,
    ORIENTATION_MAX_DEG,
    TOLERANCE_MAX_MM,
    DHRobotFile,
    Spread,
    StudyError,
    StudyFile,
    Tolerance,
    UrdfRobot,
    UrdfRobotFile,
    check_limits,
    parse_path,
    spreads_of,
    validate,
)

__all__ = [
    "ANGLE_LIMIT_DEG",
    "LENGTH_MAX_MM",
    "ORIENTATION_MAX_DEG",
    "SPEC_STUDY",
    "TOLERANCE_MAX_MM",
    "Column",
    "Spread",
    "Study",
    "StudyError",
    "Tolerance",
    "Tool",
    "UrdfRobot",
    "load_study",
]

# The DH values one chunk of work may hold (128 MiB of float64): a long path's chunks hold
# fewer trajectories (Study.chunk); every study of today's sizes keeps its chunks.
MAX_CHUNK_VALUES = 1 << 24
# A normal length spread must keep this many standard deviations between the nominal and
# zero, so that the sign rule holds for every draw (P(beyond 6 std) ≈ 2e-9).
_SIGN_MARGIN_STD = 6.0
Target = Literal["position_mm", "rotvec_deg"]


@dataclass(frozen=True, eq=False)
class Study:
    """A checked study. Build it with :meth:`from_dict` or :func:`load_study`."""

    name: str
    robot: str | None  # preset name, or None for a table or URDF given in the file
    joints: tuple[Joint, ...]  # the DH table's rows; empty for a URDF robot
    path_deg: tuple[tuple[float, ...], ...]  # (T, n) commanded joint angles
    spreads: tuple[Spread, ...]  # in column order
    tolerance_mm: float
    convention: Convention = "standard"
    flange_mm: float = 0.0
    urdf: UrdfRobot | None = None
    tool: Tool | None = None
    orientation_tolerance_deg: float | None = None

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_dict(cls, doc: Any, base_dir: Path | None = None) -> Study:
        """Check a study document (the parsed JSON of a study file); raises StudyError.

        A URDF robot's file is read relative to ``base_dir`` (the study file's directory;
        default the working directory) unless the document holds its text.
        """
        raw = validate(StudyFile.model_validate, doc, "")
        robot: str | None = None
        joints: tuple[Joint, ...] = ()
        convention: Convention = "standard"
        flange, urdf = 0.0, None
        if isinstance(raw.robot, str):
            if raw.robot not in ROBOTS:
                raise StudyError(f"robot: unknown preset {raw.robot!r}; choose one of {', '.join(ROBOTS)}")
            preset = ROBOTS[raw.robot]
            robot, joints, convention, flange = raw.robot, preset.joints, preset.convention, preset.flange_mm
        elif "urdf" in raw.robot:
            urdf = UrdfRobot.from_file(validate(UrdfRobotFile.model_validate, raw.robot, "robot"), base_dir)
        else:
            table = validate(DHRobotFile.model_validate, raw.robot, "robot")
            joints, convention = tuple(Joint(j.d, j.a, j.alpha) for j in table.dh), table.convention
        for i, joint in enumerate(joints):
            for key, value, limit in (("d", joint.d, LENGTH_MAX_MM), ("a", joint.a, LENGTH_MAX_MM),
                                      ("alpha", joint.alpha, ANGLE_LIMIT_DEG)):  # fmt: skip
                if abs(value) > limit:
                    raise StudyError(f"robot.dh.{i}.{key}: {value:g} is beyond ±{limit:g}")
        tool = None if raw.tool is None else Tool(tuple(raw.tool.xyz), tuple(raw.tool.rpy))
        n = len(joints) if urdf is None else len(urdf.moving)
        if n == 0:
            raise StudyError(f"robot.tip: the chain {urdf.base} → {urdf.tip} has no moving joint" if urdf else "robot.dh: no joint")
        path = parse_path(raw.path, n)
        if urdf is not None:
            check_limits(urdf, path)
        columns = _columns(joints, urdf, tool, set(raw.uncertainty))
        spreads = spreads_of(raw.uncertainty, columns, urdf)
        orientation = None if raw.orientation_tolerance_deg is None else float(raw.orientation_tolerance_deg)
        study = cls(raw.name, robot, joints, path, spreads, float(raw.tolerance_mm), convention, float(flange),
                    urdf, tool, orientation)  # fmt: skip
        for s in spreads:
            column = study.column_info[study.columns.index(s.column)]
            reach = s.half_width if s.dist == "uniform" else _SIGN_MARGIN_STD * s.std
            if column.dh_length and column.nominal != 0.0 and reach >= abs(column.nominal):
                raise StudyError(
                    f"uncertainty.{s.column}: a spread of {s.std:g} mm would cross zero from the nominal "
                    f"{column.nominal:g} mm; a length keeps its nominal's sign"
                )
        return study

    # -- what the study fixes -------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        """Moving joints: the path's angles per step."""
        return len(self.path_deg[0])

    @property
    def n_steps(self) -> int:
        return len(self.path_deg)

    @cached_property
    def column_info(self) -> tuple[Column, ...]:
        return _columns(self.joints, self.urdf, self.tool, {s.column for s in self.spreads})

    @cached_property
    def columns(self) -> tuple[str, ...]:
        """theta1 … thetan, then the DH d, a and alpha that are non-zero or uncertain (a URDF
        robot: the uncertain origin numbers), then the tool's (STUDY.md)."""
        return tuple(c.name for c in self.column_info)

    @property
    def n_columns(self) -> int:
        return len(self.columns)

    @cached_property
    def units(self) -> tuple[str, ...]:
        return tuple(c.unit for c in self.column_info)

    def chunk(self, trajectories: int) -> int:
        """``trajectories``, or fewer so that a chunk of them holds at most
        :data:`MAX_CHUNK_VALUES` DH values (a long path's); at least 1."""
        width = self.n_steps * self.n_columns
        return trajectories if trajectories * width <= MAX_CHUNK_VALUES else max(1, MAX_CHUNK_VALUES // width)

    def at_steps(self, steps: NDArray[np.intp]) -> Study:
        """The same study on the path's rows ``steps`` only (a long path's active loop)."""
        return replace(self, path_deg=tuple(self.path_deg[int(t)] for t in steps))

    @property
    def orientation(self) -> bool:
        """Whether the study has an orientation tolerance (and so orientation outputs)."""
        return self.orientation_tolerance_deg is not None

    def nominal_dh(self) -> NDArray[np.float64]:
        """The nominal (T, C) matrix: the table's values and the path's angles."""
        out = np.empty((self.n_steps, self.n_columns))
        path = np.array(self.path_deg, dtype=np.float64)
        for j, column in enumerate(self.column_info):
            out[:, j] = path[:, column.joint - 1] if column.kind == "theta" else column.nominal
        return out

    # -- kinematics -----------------------------------------------------------------------
    @cached_property
    def layout(self) -> DHLayout | None:
        """The standard-DH position-only layout, where the arm is such a table without a
        flange or tool (SPEC's kind: its specialised FK); else None."""
        plain = self.urdf is None and self.convention == "standard" and self.flange_mm == 0.0 and self.tool is None
        return DHLayout.from_columns(self.columns) if plain else None

    @cached_property
    def chain(self) -> Chain:
        """The arm base to tool centre point as elementary motions (:mod:`app.domain.chain`)."""
        return build_chain(
            self.column_info,
            joints=self.joints,
            convention=self.convention,
            flange_mm=self.flange_mm,
            urdf=self.urdf.joints if self.urdf is not None else (),
            tool=self.tool,
        )

    def forward_kinematics(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Exact positions (..., T, 3) of the tool centre point for DH matrices (..., T, C)."""
        if self.layout is not None:
            return forward_kinematics(dh, self.layout)
        return self.chain.position(dh)

    @cached_property
    def _nominal_pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        nominal = self.nominal_dh()
        position = forward_kinematics(nominal, self.layout) if self.layout is not None else self.chain.position(nominal)
        rotation = self.chain.pose(nominal)[1]
        for a in (position, rotation):
            a.setflags(write=False)
        return position, rotation

    def nominal_trajectory_mm(self) -> NDArray[np.float64]:
        """FK of the nominal matrix, (T, 3): the reference for deviations."""
        return self._nominal_pose[0].copy()

    def nominal_rotation(self) -> NDArray[np.float64]:
        """The nominal orientations (T, 3, 3): the reference for rotation vectors."""
        return self._nominal_pose[1].copy()

    def rotvec_deg(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Exact rotation vectors (..., T, 3) of ``R_nominalᵀ · R`` (deg, nominal TCP frame)."""
        return rotvec_deg(self._nominal_pose[1], self.chain.pose(dh)[1])

    def exact(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Positions (..., T, 3) and, with an orientation tolerance, rotation vectors
        (..., T, 3) of DH matrices, from one pass of the chain where it gives both."""
        if not self.orientation:
            return self.forward_kinematics(dh), None
        position, rotation = self.chain.pose(dh)
        if self.layout is not None:
            position = forward_kinematics(dh, self.layout)
        return position, rotvec_deg(self._nominal_pose[1], rotation)

    def target(self, name: Target, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """The exact values of output ``name`` (what a surrogate of that target learns)."""
        return self.forward_kinematics(dh) if name == "position_mm" else self.rotvec_deg(dh)

    # -- bounds ---------------------------------------------------------------------------
    @cached_property
    def bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
        """Per column ``(low, high, low_exclusive, high_exclusive)``
        (:func:`app.domain.study_io.column_bounds`)."""
        return study_io.column_bounds(self)

    def describe_bounds(self, j: int) -> str:
        low, high, low_x, high_x = (float(b[j]) for b in self.bounds)
        unit = self.units[j]
        return f"{'(' if low_x else '['}{low:g}, {high:g}{')' if high_x else ']'} {unit}"

    def check_dh(self, dh: NDArray[np.generic], max_errors: int = 10, first: int = 0) -> NDArray[np.float64]:
        """``dh`` as float64 if it is (n, T, C), real, finite and in bounds; else InputError: the
        one check of a study's input (:func:`app.domain.study_io.check_dh`)."""
        return study_io.check_dh(self, dh, max_errors, first)

    @cached_property
    def open_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The bounds as an open interval per column: ``low < x < high`` exactly when ``x``
        is in :attr:`bounds` (an inclusive bound moved to the next float outward)."""
        low, high, low_x, high_x = self.bounds
        return np.where(low_x, low, np.nextafter(low, -np.inf)), np.where(high_x, high, np.nextafter(high, np.inf))

    # -- uncertainty ----------------------------------------------------------------------
    def draw_groups(self) -> list[tuple[str, str, list[Spread]]]:
        """The sampler's draw groups in draw order: (per, dist, spreads) with spreads in
        draw order (a, d, alpha, theta, origins, tool, each by joint); empty groups left out."""
        info = {c.name: c for c in self.column_info}
        groups = []
        for per in ("trajectory", "step"):
            for dist in ("normal", "uniform"):
                members = [s for s in self.spreads if s.per == per and s.dist == dist and s.std > 0]
                members.sort(key=lambda s: info[s.column].draw_key)
                if members:
                    groups.append((per, dist, members))
        return groups

    @property
    def uncertain_columns(self) -> tuple[str, ...]:
        """Columns with a non-zero spread, in column order."""
        return tuple(s.column for s in self.spreads if s.std > 0)

    # -- serialisation --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The study file that :meth:`from_dict` turns back into this study (a URDF robot's
        text included)."""
        uncertainty: dict[str, Any] = {}
        for s in self.spreads:
            entry: dict[str, Any] = {"dist": s.dist}
            entry["rel_std" if s.rel_std is not None else "std"] = s.rel_std if s.rel_std is not None else s.std
            entry["per"] = s.per
            uncertainty[s.column] = entry
        robot: Any = self.robot
        if self.urdf is not None:
            robot = self.urdf.to_dict()
        elif robot is None:
            robot = {"dh": [{"d": j.d, "a": j.a, "alpha": j.alpha} for j in self.joints]}
            if self.convention != "standard":
                robot["convention"] = self.convention
        doc: dict[str, Any] = {
            "name": self.name,
            "robot": robot,
            "path": [list(row) for row in self.path_deg],
            "uncertainty": uncertainty,
            "tolerance_mm": self.tolerance_mm,
        }
        if self.tool is not None:
            doc["tool"] = {"xyz": list(self.tool.xyz_mm), "rpy": list(self.tool.rpy_deg)}
        if self.orientation_tolerance_deg is not None:
            doc["orientation_tolerance_deg"] = self.orientation_tolerance_deg
        return doc

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Study) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(json.dumps(self.to_dict(), sort_keys=True))


def _columns(
    joints: tuple[Joint, ...], urdf: UrdfRobot | None, tool: Tool | None, listed: set[str]
) -> tuple[Column, ...]:
    return dh_columns(joints, listed, tool) if urdf is None else urdf_columns(urdf.joints, listed, tool)


def load_study(path: Path | str) -> Study:
    """Read and check a study file; StudyError names the file and the key. A URDF robot's
    file is read relative to the study file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise StudyError(f"{path}: no such study file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise StudyError(f"{path}: cannot be read ({exc})") from None
    try:
        doc = json.loads(text, parse_constant=lambda c: math.nan)  # NaN/Infinity: refused below, by key
    except json.JSONDecodeError as exc:
        raise StudyError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    try:
        return Study.from_dict(doc, base_dir=path.parent)
    except StudyError as exc:
        raise StudyError(f"{path}: {exc}") from None


# SPEC's problem as a study (STUDY.md, "SPEC's problem as a study").
SPEC_STUDY = Study.from_dict(
    {
        "name": "ur5-paper",
        "robot": {
            "dh": [
                {"d": 89.2, "a": 0, "alpha": 90},
                {"d": 0, "a": 425, "alpha": 0},
                {"d": 0, "a": 392, "alpha": 0},
                {"d": 109.4, "a": 0, "alpha": 90},
                {"d": 94.75, "a": 0, "alpha": -90},
                {"d": 82.5, "a": 0, "alpha": 0},
            ]
        },
        "path": [[90, -28.4, 89.82, 58.67, theta5, -179.99] for theta5 in range(-90, 91, 20)],
        "uncertainty": {
            "theta1": {"dist": "uniform", "std": 0.0183},
            "theta5": {"dist": "uniform", "std": 0.0183},
            **{c: {"dist": "normal", "rel_std": 0.001} for c in ("d1", "d4", "d5", "d6", "a2", "a3")},
        },
        "tolerance_mm": 1.35,
    }
)
