"""The study file as written (STUDY.md): its keys and their types, checked by pydantic.

:class:`app.domain.study.Study` is built from what these models accept; every problem is a
:class:`StudyError` whose message is one line naming the key.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from app.domain.columns import FIELDS, Column
from app.domain.urdf import UrdfError, UrdfJoint, read_chain
from app.errors import BadInput

__all__ = [
    "ANGLE_LIMIT_DEG",
    "LENGTH_MAX_MM",
    "ORIENTATION_MAX_DEG",
    "TOLERANCE_MAX_MM",
    "Spread",
    "StudyError",
    "Tolerance",
    "UrdfRobot",
    "check_limits",
    "parse_path",
    "spreads_of",
    "validate",
]

ANGLE_LIMIT_DEG = 360.0  # |angle| ≤ 360 deg, every theta and alpha
LENGTH_MAX_MM = 10_000.0  # |length| ≤ 10 m
TOLERANCE_MAX_MM = 1e6  # p_fail squares the tolerance; beyond this nothing is meaningful
# A step tolerance in mm, wherever one is given: a study, a request, a setting, a flag.
Tolerance = Annotated[float, AllowInfNan(False), Field(gt=0, le=TOLERANCE_MAX_MM)]
ORIENTATION_MAX_DEG = 180.0  # no rotation is further than this from another


class StudyError(BadInput):
    """A study file or dict that cannot be used; the message is one line naming the key."""


_Finite = Annotated[float, Field(allow_inf_nan=False)]
_Triple = Annotated[list[_Finite], Field(min_length=3, max_length=3)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class JointFile(_Strict):
    d: _Finite
    a: _Finite
    alpha: _Finite


class DHRobotFile(_Strict):
    dh: list[JointFile] = Field(min_length=1)
    convention: Literal["standard", "modified"] = "standard"


class UrdfJointFile(_Strict):
    """One joint of a parsed chain, as :meth:`UrdfRobot.to_dict` writes it (metres, radians)."""

    name: str = Field(min_length=1)
    type: Literal["revolute", "continuous", "fixed"]
    xyz_m: _Triple
    rpy_rad: _Triple
    axis: _Triple
    limit_rad: Annotated[list[_Finite], Field(min_length=2, max_length=2)] | None = None


class UrdfRobotFile(_Strict):
    urdf: str = Field(min_length=1)
    base: str = Field(min_length=1)
    tip: str = Field(min_length=1)
    # what a bundle or campaign writes, so that the study travels with its URDF: the text
    # and its hash, and the chain parsed from it, which is used without parsing the text again
    urdf_sha256: str | None = Field(None, pattern=r"^[0-9a-f]{64}$")
    urdf_text: str | None = None
    chain: list[UrdfJointFile] | None = Field(None, min_length=1)


class ToolFile(_Strict):
    xyz: _Triple = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    rpy: _Triple = Field(default_factory=lambda: [0.0, 0.0, 0.0])


class LineFile(_Strict):
    from_: list[_Finite] = Field(alias="from", min_length=1)
    to: list[_Finite] = Field(min_length=1)
    steps: int = Field(ge=2)


class SpreadFile(_Strict):
    dist: Literal["normal", "uniform"]
    std: _Finite | None = Field(None, ge=0)
    rel_std: _Finite | None = Field(None, ge=0)
    per: Literal["trajectory", "step"] | None = None

    @model_validator(mode="after")
    def _one_spread(self) -> SpreadFile:
        if (self.std is None) == (self.rel_std is None):
            raise ValueError("give exactly one of std and rel_std")
        return self


class StudyFile(_Strict):
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]{0,63}$")
    robot: str | dict[str, Any]  # a preset name, or checked as DHRobotFile or UrdfRobotFile
    path: list[Any] | dict[str, Any]  # rows, checked as _ROWS, or checked as LineFile
    uncertainty: dict[str, SpreadFile]
    tolerance_mm: Tolerance
    tool: ToolFile | None = None
    orientation_tolerance_deg: _Finite | None = Field(None, gt=0, le=ORIENTATION_MAX_DEG)


_TYPE_NAMES = {"str", "int", "float", "bool", "dict", "list"}
_ROWS: TypeAdapter[list[list[float]]] = TypeAdapter(list[list[_Finite]])


def validate(check: Callable[[Any], Any], value: Any, where: str) -> Any:
    """``check(value)``, its first error as one StudyError line naming the key under ``where``."""
    try:
        return check(value)
    except ValidationError as exc:
        first = exc.errors()[0]
        # a union's branches appear in loc as type names ("str", "list[any]"): not keys
        keys = [str(p) for p in first["loc"] if not (isinstance(p, str) and (p in _TYPE_NAMES or "[" in p))]
        loc = ".".join([where, *keys] if where else keys)
        msg = str(first["msg"]).removeprefix("Value error, ")
        if first["type"] == "model_type":
            msg = "expected a JSON object"
        raise StudyError(f"{loc or 'study'}: {msg}") from None


def parse_path(value: list[Any] | dict[str, Any], n: int) -> tuple[tuple[float, ...], ...]:
    """The path's rows of ``n`` joint angles (deg), each within ±360 deg."""
    if isinstance(value, dict):
        line = validate(LineFile.model_validate, value, "path")
        for key, row in (("from", line.from_), ("to", line.to)):
            if len(row) != n:
                raise StudyError(f"path.{key}: expected {n} joint angles, got {len(row)}")
        rows = np.linspace(line.from_, line.to, line.steps).tolist()
    else:
        raw = validate(_ROWS.validate_python, value, "path")
        if not raw:
            raise StudyError("path: expected at least one row")
        for t, row in enumerate(raw):
            if len(row) != n:
                raise StudyError(f"path.{t}: expected {n} joint angles (one per joint), got {len(row)}")
        rows = raw
    for t, row in enumerate(rows):
        for i, angle in enumerate(row):
            if abs(angle) > ANGLE_LIMIT_DEG:
                raise StudyError(f"path.{t}.{i}: {angle:g} deg is beyond ±{ANGLE_LIMIT_DEG:g}")
    return tuple(tuple(float(v) for v in row) for row in rows)


class UrdfRobot:
    """A URDF robot: the file's name, its text (kept whole: a bundle never needs the file),
    the SHA-256 of its bytes, and the chain from ``base`` to ``tip``: parsed from the text
    (:func:`app.domain.urdf.read_chain`), or given as parsed before (``joints``)."""

    def __init__(self, file: str, base: str, tip: str, text: str, joints: tuple[UrdfJoint, ...] | None = None) -> None:
        self.file, self.base, self.tip, self.text = file, base, tip, text
        data = text.encode("utf-8")
        self.sha256 = hashlib.sha256(data).hexdigest()
        if joints is None:
            try:
                joints = read_chain(data, base, tip)
            except UrdfError as exc:
                raise StudyError(f"robot.urdf: {file}: {exc}") from None
        self.joints: tuple[UrdfJoint, ...] = joints

    @classmethod
    def from_file(cls, raw: UrdfRobotFile, base_dir: Path | None) -> UrdfRobot:
        """The robot of a study's ``robot`` object: its text as given, else the file, relative
        to ``base_dir`` (the study file's directory).

        With the ``chain`` that :meth:`to_dict` writes (a bundle's manifest, a campaign's
        study), beside the text and its hash, the chain is taken as written and the text is
        not parsed again: loading a bundle needs no URDF parser. The text stays for provenance;
        ``urdf_sha256`` must still be its hash.
        """
        if raw.chain is not None:
            if raw.urdf_text is None or raw.urdf_sha256 is None:
                raise StudyError("robot.chain: only with the urdf_text and urdf_sha256 it was parsed from")
            robot = cls(raw.urdf, raw.base, raw.tip, raw.urdf_text, _joints_of(raw.chain))
            if raw.urdf_sha256 != robot.sha256:
                raise StudyError(f"robot.urdf_sha256: {raw.urdf_sha256} is not the SHA-256 of urdf_text ({robot.sha256})")
            return robot
        text = raw.urdf_text
        if text is None:
            path = (base_dir or Path()) / raw.urdf
            try:
                data = path.read_bytes()
            except FileNotFoundError:
                raise StudyError(f"robot.urdf: {path}: no such file") from None
            except OSError as exc:
                raise StudyError(f"robot.urdf: {path}: cannot be read ({exc.strerror})") from None
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError:
                raise StudyError(f"robot.urdf: {path}: not UTF-8 text") from None
        robot = cls(raw.urdf, raw.base, raw.tip, text)
        if raw.urdf_sha256 is not None and raw.urdf_sha256 != robot.sha256:
            raise StudyError(f"robot.urdf_sha256: {raw.urdf_sha256} is not the SHA-256 of urdf_text ({robot.sha256})")
        return robot

    @property
    def moving(self) -> tuple[UrdfJoint, ...]:
        return tuple(j for j in self.joints if j.moving)

    def to_dict(self) -> dict[str, Any]:
        chain = [
            {"name": j.name, "type": j.type, "xyz_m": list(j.xyz_m), "rpy_rad": list(j.rpy_rad), "axis": list(j.axis),
             "limit_rad": None if j.limit_rad is None else list(j.limit_rad)}
            for j in self.joints
        ]  # fmt: skip
        return {
            "urdf": PurePath(self.file).name,  # its name, never a local path: a bundle's manifest is public
            "base": self.base,
            "tip": self.tip,
            "urdf_sha256": self.sha256,
            "urdf_text": self.text,
            "chain": chain,
        }


_UNIT_AXIS_TOL = 1e-12  # read_chain writes unit axes; JSON keeps their float64s exactly


def _joints_of(chain: list[UrdfJointFile]) -> tuple[UrdfJoint, ...]:
    """The chain as :meth:`UrdfRobot.to_dict` wrote it: the joints in order, each moving one's
    axis a unit vector and its limit ordered."""
    def three(v: list[float]) -> tuple[float, float, float]:
        return v[0], v[1], v[2]

    joints = []
    for i, j in enumerate(chain):
        axis = three(j.axis)
        if j.type != "fixed" and abs(math.sqrt(sum(a * a for a in axis)) - 1.0) > _UNIT_AXIS_TOL:
            raise StudyError(f"robot.chain.{i}.axis: {list(axis)} is not a unit vector")
        limit = None if j.limit_rad is None else (j.limit_rad[0], j.limit_rad[1])
        if limit is not None and not limit[0] <= limit[1]:
            raise StudyError(f"robot.chain.{i}.limit_rad: {list(limit)} is not [lower, upper]")
        joints.append(UrdfJoint(j.name, j.type, three(j.xyz_m), three(j.rpy_rad), axis, limit))
    return tuple(joints)


@dataclass(frozen=True)
class Spread:
    """The spread of one uncertain column, resolved to an absolute standard deviation."""

    column: str
    dist: Literal["normal", "uniform"]
    std: float  # mm or deg
    per: Literal["trajectory", "step"]
    rel_std: float | None = None  # as written, when the file gave a relative spread

    @property
    def half_width(self) -> float:
        """A uniform's half-width, ``std · √3``."""
        return self.std * math.sqrt(3.0)


def _unknown_column(name: str, urdf: UrdfRobot | None, n: int) -> StudyError:
    tools = "tool.x … tool.yaw"
    if urdf is None:
        if name[-1:].isdigit() and name.rstrip("0123456789") in ("theta", "d", "a", "alpha"):
            return StudyError(f"uncertainty.{name}: unknown column; this arm has {n} joints")
        return StudyError(
            f"uncertainty.{name}: unknown column; columns are theta1…theta{n}, d1…d{n}, a1…a{n}, alpha1…alpha{n}, {tools}"
        )
    joint, _, field = name.rpartition(".")
    names = [j.name for j in urdf.joints]
    if joint and joint != "tool" and joint not in names:
        return StudyError(
            f"uncertainty.{name}: the chain {urdf.base} → {urdf.tip} has no joint {joint!r} (its joints: {', '.join(names)})"
        )
    if joint and field not in FIELDS:
        return StudyError(f"uncertainty.{name}: unknown column; an origin's columns are <joint>.{'|'.join(FIELDS)}")
    return StudyError(f"uncertainty.{name}: unknown column; columns are theta1…theta{n}, <joint>.<x|y|…|yaw>, {tools}")


def spreads_of(raw: Mapping[str, SpreadFile], columns: tuple[Column, ...], urdf: UrdfRobot | None) -> tuple[Spread, ...]:
    info = {c.name: (j, c) for j, c in enumerate(columns)}
    n = sum(1 for c in columns if c.kind == "theta")
    out = []
    for name, spec in raw.items():
        if name not in info:
            raise _unknown_column(name, urdf, n)
        column = info[name][1]
        per = spec.per or ("step" if column.kind == "theta" else "trajectory")
        if spec.rel_std is not None:
            if column.kind == "theta":
                raise StudyError(
                    f"uncertainty.{name}.rel_std: a joint angle's nominal changes along the path; give std (deg)"
                )
            if column.nominal == 0.0:
                raise StudyError(f"uncertainty.{name}.rel_std: the nominal is 0; give std instead")
            std = spec.rel_std * abs(column.nominal)
        else:
            assert spec.std is not None
            std = spec.std
        out.append(Spread(name, spec.dist, float(std), per, spec.rel_std))
    out.sort(key=lambda s: info[s.column][0])
    return tuple(out)


def check_limits(urdf: UrdfRobot, path: tuple[tuple[float, ...], ...]) -> None:
    """Every path angle within its joint's limit (a URDF's revolute joints)."""
    for i, joint in enumerate(urdf.moving):
        if joint.limit_rad is None:
            continue
        low, high = (math.degrees(v) for v in joint.limit_rad)
        for t, row in enumerate(path):
            if not low <= row[i] <= high:
                raise StudyError(
                    f"path.{t}.{i}: {row[i]:g} deg is beyond joint {joint.name}'s limit [{low:.6g}, {high:.6g}] deg"
                )
