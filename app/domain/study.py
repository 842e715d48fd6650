"""Studies (docs/study-format.md): the user's arm, path, uncertainty and tolerance, read and checked.

A study file is parsed by :func:`load_study` (or :meth:`Study.from_dict`) into a frozen
:class:`Study`, which then answers everything the rest of the product asks of "the
problem": its DH columns and their units, the nominal matrix and trajectory, the spreads
of its uncertain columns, the bounds a DH matrix must keep (:meth:`Study.check_dh`), and a
canonical JSON form for manifests (:meth:`Study.to_dict`). :data:`SPEC_STUDY` is SPEC's
problem as a study: the command line's default. Below the command line every function takes
its study as a required argument, so that none silently means the UR5.

Every problem with a file is a :class:`StudyError` whose message is one line naming the key.

The file's rules and the study they define are one contract (docs/study-format.md): the
columns rule, the sign rule and the bounds are read by the parser and by
:meth:`Study.check_dh` alike.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from app.domain.kinematics import DHLayout, forward_kinematics
from app.domain.robots import ROBOTS, Joint
from app.errors import BadInput

__all__ = [
    "ANGLE_LIMIT_DEG",
    "LENGTH_MAX_MM",
    "SPEC_STUDY",
    "TOLERANCE_MAX_MM",
    "InputError",
    "Spread",
    "Study",
    "StudyError",
    "Tolerance",
    "load_study",
]

ANGLE_LIMIT_DEG = 360.0  # |angle| ≤ 360 deg, every theta and alpha
LENGTH_MAX_MM = 10_000.0  # |length| ≤ 10 m
TOLERANCE_MAX_MM = 1e6  # p_fail squares the tolerance; beyond this nothing is meaningful
# A step tolerance in mm, wherever one is given: a study, a request, a setting, a flag.
Tolerance = Annotated[float, AllowInfNan(False), Field(gt=0, le=TOLERANCE_MAX_MM)]
# A normal length spread must keep this many standard deviations between the nominal and
# zero, so that the sign rule holds for every draw (P(beyond 6 std) ≈ 2e-9).
_SIGN_MARGIN_STD = 6.0

_KINDS = ("theta", "d", "a", "alpha")
# The order in which the sampler draws a group's columns: SPEC's lengths were first drawn
# as a2 a3 d1 d4 d5 d6, then theta1 theta5 (the data of every seed depend on it).
_DRAW_ORDER = {"a": 0, "d": 1, "alpha": 2, "theta": 3}


class StudyError(BadInput):
    """A study file or dict that cannot be used; the message is one line naming the key."""


class InputError(BadInput):
    """DH matrices that do not fit a study; ``errors`` lists ``{"loc", "msg", "type"}`` entries.

    ``loc`` indexes the (n, T, C) array: ``[trajectory, step, column]``.
    """

    def __init__(self, message: str, errors: list[dict[str, Any]]) -> None:
        super().__init__(message)
        self.errors = errors


# --- the file, as written ----------------------------------------------------------------

_Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class _JointFile(_Strict):
    d: _Finite
    a: _Finite
    alpha: _Finite


class _RobotFile(_Strict):
    dh: list[_JointFile] = Field(min_length=1)


class _LineFile(_Strict):
    from_: list[_Finite] = Field(alias="from", min_length=1)
    to: list[_Finite] = Field(min_length=1)
    steps: int = Field(ge=2)


class _SpreadFile(_Strict):
    dist: Literal["normal", "uniform"]
    std: _Finite | None = Field(None, ge=0)
    rel_std: _Finite | None = Field(None, ge=0)
    per: Literal["trajectory", "step"] | None = None

    @model_validator(mode="after")
    def _one_spread(self) -> _SpreadFile:
        if (self.std is None) == (self.rel_std is None):
            raise ValueError("give exactly one of std and rel_std")
        return self


class _StudyFile(_Strict):
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]{0,63}$")
    robot: str | dict[str, Any]  # a preset name, or checked as _RobotFile
    path: list[Any] | dict[str, Any]  # rows, checked as _ROWS, or checked as _LineFile
    uncertainty: dict[str, _SpreadFile]
    tolerance_mm: Tolerance


_TYPE_NAMES = {"str", "int", "float", "bool", "dict", "list"}
_ROWS: TypeAdapter[list[list[float]]] = TypeAdapter(list[list[_Finite]])


def _validate(check: Callable[[Any], Any], value: Any, where: str) -> Any:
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


# --- the resolved study ------------------------------------------------------------------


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


def _column_name(kind: str, joint: int) -> str:
    return f"{kind}{joint}"


@dataclass(frozen=True, eq=False)
class Study:
    """A checked study. Build it with :meth:`from_dict` or :func:`load_study`."""

    name: str
    robot: str | None  # preset name, or None for a table given in the file
    joints: tuple[Joint, ...]
    path_deg: tuple[tuple[float, ...], ...]  # (T, n) commanded joint angles
    spreads: tuple[Spread, ...]  # in column order
    tolerance_mm: float

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_dict(cls, doc: Any) -> Study:
        """Check a study document (the parsed JSON of a study file); raises StudyError."""
        raw = _validate(_StudyFile.model_validate, doc, "")
        if isinstance(raw.robot, str):
            if raw.robot not in ROBOTS:
                raise StudyError(f"robot: unknown preset {raw.robot!r}; choose one of {', '.join(ROBOTS)}")
            robot: str | None = raw.robot
            joints = ROBOTS[raw.robot].joints
        else:
            robot = None
            table = _validate(_RobotFile.model_validate, raw.robot, "robot")
            joints = tuple(Joint(j.d, j.a, j.alpha) for j in table.dh)
        n = len(joints)
        for i, joint in enumerate(joints):
            for key, value, limit in (("d", joint.d, LENGTH_MAX_MM), ("a", joint.a, LENGTH_MAX_MM),
                                      ("alpha", joint.alpha, ANGLE_LIMIT_DEG)):  # fmt: skip
                if abs(value) > limit:
                    raise StudyError(f"robot.dh.{i}.{key}: {value:g} is beyond ±{limit:g}")
        path = _path(raw.path, n)
        spreads = _spreads(raw.uncertainty, joints)
        study = cls(raw.name, robot, tuple(joints), path, spreads, float(raw.tolerance_mm))
        nominal = study.nominal_dh()
        for s in spreads:
            if s.column.startswith(("d", "a")) and not s.column.startswith("alpha"):
                value = float(nominal[0, study.columns.index(s.column)])
                reach = s.half_width if s.dist == "uniform" else _SIGN_MARGIN_STD * s.std
                if value != 0.0 and reach >= abs(value):
                    raise StudyError(
                        f"uncertainty.{s.column}: a spread of {s.std:g} mm would cross zero from the nominal "
                        f"{value:g} mm; a length keeps its nominal's sign"
                    )
        return study

    # -- what the study fixes -------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def n_steps(self) -> int:
        return len(self.path_deg)

    @cached_property
    def columns(self) -> tuple[str, ...]:
        """theta1 … thetan, then the d, a and alpha that are non-zero or uncertain (STUDY.md)."""
        listed = {s.column for s in self.spreads}
        cols = [_column_name("theta", i + 1) for i in range(self.n_joints)]
        for kind in ("d", "a", "alpha"):
            for i, joint in enumerate(self.joints):
                name = _column_name(kind, i + 1)
                if getattr(joint, kind) != 0.0 or name in listed:
                    cols.append(name)
        return tuple(cols)

    @property
    def n_columns(self) -> int:
        return len(self.columns)

    @cached_property
    def layout(self) -> DHLayout:
        return DHLayout.from_columns(self.columns)

    @cached_property
    def units(self) -> tuple[str, ...]:
        return tuple("deg" if c.startswith(("theta", "alpha")) else "mm" for c in self.columns)

    def nominal_dh(self) -> NDArray[np.float64]:
        """The nominal (T, C) matrix: the table's values and the path's angles."""
        out = np.empty((self.n_steps, self.n_columns))
        path = np.array(self.path_deg, dtype=np.float64)
        for j, name in enumerate(self.columns):
            kind, joint = _split(name)
            out[:, j] = path[:, joint - 1] if kind == "theta" else getattr(self.joints[joint - 1], kind)
        return out

    @cached_property
    def _nominal_mm(self) -> NDArray[np.float64]:
        trajectory = forward_kinematics(self.nominal_dh(), self.layout)
        trajectory.setflags(write=False)
        return trajectory

    def nominal_trajectory_mm(self) -> NDArray[np.float64]:
        """FK of the nominal matrix, (T, 3): the reference for deviations."""
        return self._nominal_mm.copy()

    def forward_kinematics(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Exact positions (..., T, 3) of DH matrices (..., T, C) of this study."""
        return forward_kinematics(dh, self.layout)

    # -- bounds ---------------------------------------------------------------------------
    @cached_property
    def bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
        """Per column ``(low, high, low_exclusive, high_exclusive)``.

        Angles within ±360 deg; a length keeps its nominal's sign (STUDY.md): positive
        nominal (0, 10,000] mm, negative [−10,000, 0), zero [−10,000, 10,000].
        """
        nominal = self.nominal_dh()[0]
        low, high = np.empty(self.n_columns), np.empty(self.n_columns)
        low_x, high_x = np.zeros(self.n_columns, bool), np.zeros(self.n_columns, bool)
        for j, name in enumerate(self.columns):
            if name.startswith(("theta", "alpha")):
                low[j], high[j] = -ANGLE_LIMIT_DEG, ANGLE_LIMIT_DEG
            elif nominal[j] > 0:
                low[j], high[j], low_x[j] = 0.0, LENGTH_MAX_MM, True
            elif nominal[j] < 0:
                low[j], high[j], high_x[j] = -LENGTH_MAX_MM, 0.0, True
            else:
                low[j], high[j] = -LENGTH_MAX_MM, LENGTH_MAX_MM
        for a in (low, high, low_x, high_x):
            a.setflags(write=False)
        return low, high, low_x, high_x

    def describe_bounds(self, j: int) -> str:
        low, high, low_x, high_x = (float(b[j]) for b in self.bounds)
        unit = self.units[j]
        return f"{'(' if low_x else '['}{low:g}, {high:g}{')' if high_x else ']'} {unit}"

    def check_dh(self, dh: NDArray[np.generic], max_errors: int = 10, first: int = 0) -> NDArray[np.float64]:
        """``dh`` as float64 if it is (n, T, C), real, finite and in bounds; else InputError.

        The one check of a study's input, for the service and the command line alike. The
        error lists up to ``max_errors`` offending entries, each naming its column;
        trajectories are numbered from ``first`` (a chunk's offset in a larger file).
        """
        shape = (self.n_steps, self.n_columns)
        if dh.dtype.kind not in "fiu":
            raise InputError(f"expected real numbers, got dtype {dh.dtype}", [_err([], f"dtype {dh.dtype}", "dtype")])
        if dh.ndim != 3 or dh.shape[1:] != shape:
            msg = f"expected shape (n, {shape[0]}, {shape[1]}) for study {self.name}, got {dh.shape}"
            raise InputError(msg, [_err([], msg, "shape")])
        arr = np.asarray(dh, dtype=np.float64)
        bad = self._out_of_bounds(arr)
        if bad is None:
            return arr
        errors = []
        for i, t, j in np.argwhere(bad)[:max_errors].tolist():
            value, name = float(arr[i, t, j]), self.columns[j]
            if not math.isfinite(value):
                errors.append(_err([first + i, t, j], f"{name} must be a finite number, got {value}", "finite_number"))
            else:
                msg = f"{name} = {value:g} {self.units[j]} is outside {self.describe_bounds(j)}"
                errors.append(_err([first + i, t, j], msg, "out_of_range"))
        count = int(np.count_nonzero(bad))
        head = errors[0]
        more = f" (and {count - 1} more)" if count > 1 else ""
        where = "trajectory {}, step {}".format(*head["loc"][:2])
        raise InputError(f"{where}: {head['msg']}{more}", errors)

    @cached_property
    def _open_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The bounds as an open interval per column: ``low < x < high`` exactly when ``x``
        is in :attr:`bounds` (an inclusive bound moved to the next float outward)."""
        low, high, low_x, high_x = self.bounds
        return np.where(low_x, low, np.nextafter(low, -np.inf)), np.where(high_x, high, np.nextafter(high, np.inf))

    def _out_of_bounds(self, arr: NDArray[np.float64]) -> NDArray[np.bool_] | None:
        """Mask of bad entries, or None when every entry is finite and in bounds (the common
        case: checked in row blocks without building the mask)."""
        low, high, low_x, high_x = self.bounds
        open_low, open_high = self._open_bounds
        rows = arr.reshape(-1, self.n_columns)

        def bad_of(part: NDArray[np.float64]) -> NDArray[np.bool_]:
            above = np.where(low_x, part > low, part >= low)
            below = np.where(high_x, part < high, part <= high)
            return ~(above & below)  # NaN compares False: bad

        block = 16384
        for start in range(0, len(rows), block):
            part = rows[start : start + block]
            if not ((part > open_low) & (part < open_high)).all():  # NaN compares False: not all
                return bad_of(rows).reshape(arr.shape)
        return None

    # -- uncertainty ----------------------------------------------------------------------
    def draw_groups(self) -> list[tuple[str, str, list[Spread]]]:
        """The sampler's draw groups in draw order: (per, dist, spreads) with spreads in
        draw order (a, d, alpha, theta, each by joint); empty groups left out."""
        groups = []
        for per in ("trajectory", "step"):
            for dist in ("normal", "uniform"):
                members = [s for s in self.spreads if s.per == per and s.dist == dist and s.std > 0]
                members.sort(key=lambda s: (_DRAW_ORDER[_split(s.column)[0]], _split(s.column)[1]))
                if members:
                    groups.append((per, dist, members))
        return groups

    @property
    def uncertain_columns(self) -> tuple[str, ...]:
        """Columns with a non-zero spread, in column order."""
        return tuple(s.column for s in self.spreads if s.std > 0)

    def io_schema(self) -> dict[str, Any]:
        """The input and output of a surrogate of this study: names, units, shapes."""
        return {
            "input": {
                "name": "dh",
                "shape": [self.n_steps, self.n_columns],
                "columns": list(self.columns),
                "units": dict(zip(self.columns, self.units, strict=True)),
                "bounds": {c: self.describe_bounds(j) for j, c in enumerate(self.columns)},
                "convention": "standard DH, T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i); row t = time step t",
            },
            "output": {
                "name": "position_mm",
                "shape": [self.n_steps, 3],
                "columns": ["x", "y", "z"],
                "units": "mm",
                "frame": "base at the origin, no tool offset",
            },
        }

    # -- serialisation --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The study file that :meth:`from_dict` turns back into this study."""
        uncertainty: dict[str, Any] = {}
        for s in self.spreads:
            entry: dict[str, Any] = {"dist": s.dist}
            entry["rel_std" if s.rel_std is not None else "std"] = s.rel_std if s.rel_std is not None else s.std
            entry["per"] = s.per
            uncertainty[s.column] = entry
        robot: Any = self.robot or {"dh": [{"d": j.d, "a": j.a, "alpha": j.alpha} for j in self.joints]}
        return {
            "name": self.name,
            "robot": robot,
            "path": [list(row) for row in self.path_deg],
            "uncertainty": uncertainty,
            "tolerance_mm": self.tolerance_mm,
        }

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Study) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(json.dumps(self.to_dict(), sort_keys=True))


def _err(loc: list[Any], msg: str, kind: str) -> dict[str, Any]:
    return {"loc": loc, "msg": msg, "type": kind}


def _split(column: str) -> tuple[str, int]:
    for kind in ("theta", "alpha", "d", "a"):
        rest = column[len(kind) :]
        if column.startswith(kind) and rest.isdigit():
            return kind, int(rest)
    raise ValueError(f"not a DH column name: {column!r}")


def _path(value: list[Any] | dict[str, Any], n: int) -> tuple[tuple[float, ...], ...]:
    if isinstance(value, dict):
        line = _validate(_LineFile.model_validate, value, "path")
        for key, row in (("from", line.from_), ("to", line.to)):
            if len(row) != n:
                raise StudyError(f"path.{key}: expected {n} joint angles, got {len(row)}")
        rows = np.linspace(line.from_, line.to, line.steps).tolist()
    else:
        raw = _validate(_ROWS.validate_python, value, "path")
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


def _spreads(raw: Mapping[str, _SpreadFile], joints: tuple[Joint, ...]) -> tuple[Spread, ...]:
    n = len(joints)
    out = []
    for column, spec in raw.items():
        try:
            kind, joint = _split(column)
        except ValueError:
            raise StudyError(
                f"uncertainty.{column}: unknown column; columns are theta1…theta{n}, d1…d{n}, a1…a{n}, alpha1…alpha{n}"
            ) from None
        if not 1 <= joint <= n:
            raise StudyError(f"uncertainty.{column}: unknown column; this arm has {n} joints")
        per = spec.per or ("step" if kind == "theta" else "trajectory")
        if spec.rel_std is not None:
            if kind == "theta":
                raise StudyError(
                    f"uncertainty.{column}.rel_std: a joint angle's nominal changes along the path; give std (deg)"
                )
            nominal = getattr(joints[joint - 1], kind)
            if nominal == 0.0:
                raise StudyError(f"uncertainty.{column}.rel_std: the nominal is 0; give std instead")
            std = spec.rel_std * abs(nominal)
        else:
            assert spec.std is not None
            std = spec.std
        out.append(Spread(column, spec.dist, float(std), per, spec.rel_std))
    order = {(k, i + 1): r for r, (k, i) in enumerate((k, i) for k in _KINDS for i in range(n))}
    out.sort(key=lambda s: order[_split(s.column)])
    return tuple(out)


def load_study(path: Path | str) -> Study:
    """Read and check a study file; StudyError names the file and the key."""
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
        return Study.from_dict(doc)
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
