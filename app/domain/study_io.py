"""A study's DH input as the service, the command line and a manifest meet it: the bounds of
each column, the one check of a matrix against them (called through
:meth:`app.domain.study.Study.check_dh`) with its :class:`InputError`, and the schema of a
surrogate's input and output that a manifest records (:func:`io_schema`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from app.domain.studyfile import ANGLE_LIMIT_DEG, LENGTH_MAX_MM
from app.errors import BadInput

if TYPE_CHECKING:
    from app.domain.study import Study

__all__ = ["InputError", "check_dh", "column_bounds", "io_schema", "out_of_bounds"]


class InputError(BadInput):
    """DH matrices that do not fit a study; ``errors`` lists ``{"loc", "msg", "type"}`` entries.

    ``loc`` indexes the (n, T, C) array: ``[trajectory, step, column]``.
    """

    def __init__(self, message: str, errors: list[dict[str, Any]]) -> None:
        super().__init__(message)
        self.errors = errors


def column_bounds(study: Study) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
    """Per column ``(low, high, low_exclusive, high_exclusive)``.

    Angles within ±360 deg; a DH length keeps its nominal's sign (STUDY.md): positive
    nominal (0, 10,000] mm, negative [−10,000, 0), zero [−10,000, 10,000]; other
    lengths (origins, the tool) within ±10,000 mm.
    """
    low, high = np.empty(study.n_columns), np.empty(study.n_columns)
    low_x, high_x = np.zeros(study.n_columns, bool), np.zeros(study.n_columns, bool)
    for j, column in enumerate(study.column_info):
        if column.angle:
            low[j], high[j] = -ANGLE_LIMIT_DEG, ANGLE_LIMIT_DEG
        elif column.dh_length and column.nominal > 0:
            low[j], high[j], low_x[j] = 0.0, LENGTH_MAX_MM, True
        elif column.dh_length and column.nominal < 0:
            low[j], high[j], high_x[j] = -LENGTH_MAX_MM, 0.0, True
        else:
            low[j], high[j] = -LENGTH_MAX_MM, LENGTH_MAX_MM
    for a in (low, high, low_x, high_x):
        a.setflags(write=False)
    return low, high, low_x, high_x


def check_dh(study: Study, dh: NDArray[np.generic], max_errors: int = 10, first: int = 0) -> NDArray[np.float64]:
    """``dh`` as float64 if it is (n, T, C), real, finite and in bounds; else InputError.

    The one check of a study's input, for the service and the command line alike. The
    error lists up to ``max_errors`` offending entries, each naming its column;
    trajectories are numbered from ``first`` (a chunk's offset in a larger file).
    """
    shape = (study.n_steps, study.n_columns)
    if dh.dtype.kind not in "fiu":
        raise InputError(f"expected real numbers, got dtype {dh.dtype}", [_err([], f"dtype {dh.dtype}", "dtype")])
    if dh.ndim != 3 or dh.shape[1:] != shape:
        msg = f"expected shape (n, {shape[0]}, {shape[1]}) for study {study.name}, got {dh.shape}"
        raise InputError(msg, [_err([], msg, "shape")])
    arr = np.asarray(dh, dtype=np.float64)
    bad = out_of_bounds(study, arr)
    if bad is None:
        return arr
    errors = []
    for i, t, j in np.argwhere(bad)[:max_errors].tolist():
        value, name = float(arr[i, t, j]), study.columns[j]
        if not math.isfinite(value):
            errors.append(_err([first + i, t, j], f"{name} must be a finite number, got {value}", "finite_number"))
        else:
            msg = f"{name} = {value:g} {study.units[j]} is outside {study.describe_bounds(j)}"
            errors.append(_err([first + i, t, j], msg, "out_of_range"))
    count = int(np.count_nonzero(bad))
    head = errors[0]
    more = f" (and {count - 1} more)" if count > 1 else ""
    where = "trajectory {}, step {}".format(*head["loc"][:2])
    raise InputError(f"{where}: {head['msg']}{more}", errors)


_FEW = 16  # trajectories up to which out_of_bounds compares every entry (9 µs less for one)


def out_of_bounds(study: Study, arr: NDArray[np.float64]) -> NDArray[np.bool_] | None:
    """Mask of bad entries of ``arr`` (n, T, C), or None when every entry is finite and in
    bounds (the common case: decided from each column's least and greatest value, without
    building the mask)."""
    low, high, low_x, high_x = study.bounds
    open_low, open_high = study.open_bounds
    if not len(arr):
        return None
    if len(arr) <= _FEW:  # the service's single request: the entries themselves, fewer calls
        inside = bool(((arr > open_low) & (arr < open_high)).all())
    else:
        # Every entry is inside its open interval exactly when, per column of every step, the
        # least is above the low end and the greatest below the high end (a NaN makes both
        # NaN, which is neither): two reductions over the trajectories, not three passes.
        flat = arr.reshape(len(arr), -1)
        shape = (study.n_steps, study.n_columns)
        low_ok = (flat.min(axis=0).reshape(shape) > open_low).all()
        inside = bool(low_ok and (flat.max(axis=0).reshape(shape) < open_high).all())
    if inside:
        return None
    above = np.where(low_x, arr > low, arr >= low)
    below = np.where(high_x, arr < high, arr <= high)
    return ~(above & below)  # NaN compares False: bad


def io_schema(study: Study) -> dict[str, Any]:
    """The input and output of a surrogate of this study: names, units, shapes."""
    if study.urdf is not None:
        convention = (
            f"URDF chain {study.urdf.base} → {study.urdf.tip} of {study.urdf.file}: theta_i turns joint i "
            "about its axis from the URDF's zero; origins T(xyz) Rz(yaw) Ry(pitch) Rx(roll)"
        )
    elif study.convention == "modified":
        convention = "modified DH, T_i = Rx(alpha_i) Tx(a_i) Rz(theta_i) Tz(d_i) (row i holds a_(i-1), alpha_(i-1))"
    else:
        convention = "standard DH, T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)"
    frame = "base at the origin, " + ("the tool centre point" if study.tool is not None else "no tool offset")
    if study.flange_mm:
        frame += f" (after the {study.flange_mm:g} mm flange)"
    schema: dict[str, Any] = {
        "input": {
            "name": "dh",
            "shape": [study.n_steps, study.n_columns],
            "columns": list(study.columns),
            "units": dict(zip(study.columns, study.units, strict=True)),
            "bounds": {c: study.describe_bounds(j) for j, c in enumerate(study.columns)},
            "convention": convention + "; row t = time step t",
        },
        "output": {
            "name": "position_mm",
            "shape": [study.n_steps, 3],
            "columns": ["x", "y", "z"],
            "units": "mm",
            "frame": frame,
        },
    }
    if study.orientation:
        schema["orientation"] = {
            "name": "rotvec_deg",
            "shape": [study.n_steps, 3],
            "units": "deg",
            "frame": "rotation vector of R_nominal^T R, in the nominal tool frame",
            "tolerance_deg": study.orientation_tolerance_deg,
        }
    return schema


def _err(loc: list[Any], msg: str, kind: str) -> dict[str, Any]:
    return {"loc": loc, "msg": msg, "type": kind}
