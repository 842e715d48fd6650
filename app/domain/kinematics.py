"""Standard (distal) Denavit–Hartenberg forward kinematics of any revolute arm, vectorised.

A sample is a (T, C) matrix: one row per time step, C DH parameters whose names say where
they go (``theta3``, ``d4``, ``a2``, ``alpha1``: degrees for angles, millimetres for
lengths); a :class:`DHLayout` reads the names once. A parameter that is not a column is
zero. The forward kinematics returns the end-effector position in millimetres, base at
the origin, no tool. SPEC's UR5 columns (:data:`COLUMNS`, :data:`UR5_LAYOUT`) are the
default; SPEC's nominal path and spreads are a study (:data:`app.domain.study.SPEC_STUDY`).

Only the position is needed, so instead of multiplying 4×4 matrices the origin of the
tool frame is carried back through ``T_6 … T_1``: each ``T_i = Rz(θ) Tz(d) Tx(a) Rx(α)``
acts on a point as "rotate about x by α, add a to x, add d to z, rotate about z by θ".
That is a handful of element-wise operations per joint: no Python loop over samples or
steps, and no (N, 10, 4, 4) temporaries.

For speed the poses are processed in cache-sized chunks of :data:`CHUNK_POSES`: each
chunk's columns are transposed once into a preallocated buffer, every operation writes
into preallocated work vectors (``out=``), and the trig of a column that is constant over
the chunk (the fixed joints and twists of a sampled data set) is evaluated once. None of
this changes a result: the arithmetic is the same sequence of IEEE operations as the plain
expression, so the output is bit-identical to it (checked on sampled, nominal and
far-from-nominal inputs, including NaN/inf propagation).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ANGLE_COLUMNS",
    "CHUNK_POSES",
    "COLUMNS",
    "LENGTH_COLUMNS",
    "OUTPUT_COLUMNS",
    "UR5_LAYOUT",
    "DHLayout",
    "forward_kinematics",
]

COLUMNS: tuple[str, ...] = (
    "theta1", "theta2", "theta3", "theta4", "theta5", "theta6",
    "d1", "d4", "d5", "d6", "a2", "a3", "alpha1", "alpha4", "alpha5",
)  # fmt: skip
ANGLE_COLUMNS = tuple(c for c in COLUMNS if c.startswith(("theta", "alpha")))
LENGTH_COLUMNS = tuple(c for c in COLUMNS if c.startswith(("a", "d")) and c not in ANGLE_COLUMNS)
OUTPUT_COLUMNS: tuple[str, ...] = ("x", "y", "z")

_COLUMN_NAME = re.compile(r"(theta|d|a|alpha)([1-9][0-9]*)")
_Joint = tuple[int, int | None, int | None, int | None]  # column of theta, d, a, alpha (None: zero)


@dataclass(frozen=True)
class DHLayout:
    """Where each joint's (theta, d, a, alpha) sits among a DH matrix's named columns.

    ``joints[i]`` holds the column indices of joint i + 1's theta, d, a and alpha, ``None``
    where the parameter is not a column (it is zero, and adding or rotating by zero is
    skipped exactly). Every joint's theta is a column.
    """

    columns: tuple[str, ...]
    joints: tuple[_Joint, ...]

    @classmethod
    def from_columns(cls, columns: Sequence[str]) -> DHLayout:
        """Read a layout from column names such as ``theta1 … theta6 d1 d4 a2 alpha1``."""
        found: dict[tuple[str, int], int] = {}
        for index, name in enumerate(columns):
            m = _COLUMN_NAME.fullmatch(name)
            if m is None or (m.group(1), int(m.group(2))) in found:
                raise ValueError(f"column {name!r} is not a DH parameter name, or repeats one")
            found[m.group(1), int(m.group(2))] = index
        n = sum(1 for kind, _ in found if kind == "theta")
        if n == 0 or any(i > n for _, i in found) or any(("theta", i) not in found for i in range(1, n + 1)):
            raise ValueError(f"columns {list(columns)} must hold theta1 … theta{n} and parameters of those joints")
        joints = tuple(
            (found["theta", i], found.get(("d", i)), found.get(("a", i)), found.get(("alpha", i)))
            for i in range(1, n + 1)
        )
        return cls(tuple(columns), joints)

    @property
    def n_columns(self) -> int:
        return len(self.columns)


UR5_LAYOUT = DHLayout.from_columns(COLUMNS)
# Poses per internal chunk: the chunk's 15 transposed columns plus seven work vectors
# (~1.4 MB) stay in a 2 MB L2 cache. Measured fastest of 4k..64k on the reference machine.
CHUNK_POSES = 8192

_Trig = tuple[float, float] | tuple[NDArray[np.float64], NDArray[np.float64]]


class _Workspace:
    """Preallocated buffers for one chunk of ``size`` poses of ``n_columns`` columns."""

    def __init__(self, size: int, n_columns: int) -> None:
        self.columns = np.empty((n_columns, size))
        self.vectors = [np.empty(size) for _ in range(7)]


def _trig(
    columns: NDArray[np.float64], j: int, constant: bool, c: NDArray[np.float64], s: NDArray[np.float64]
) -> _Trig:
    """cos and sin of column ``j`` (degrees): scalars when it is constant over the chunk.

    A constant column gets the same ``cos(deg2rad(·))`` as every one of its elements
    would, evaluated once; otherwise the trig is written into ``c`` and ``s``.
    """
    if constant:
        radians = np.deg2rad(columns[j, :1])
        return float(np.cos(radians)[0]), float(np.sin(radians)[0])
    np.deg2rad(columns[j], out=s)
    np.cos(s, out=c)
    np.sin(s, out=s)
    return c, s


def _rotate(
    trig: _Trig,
    u: NDArray[np.float64],
    v: NDArray[np.float64],
    t: NDArray[np.float64],
    w: NDArray[np.float64],
) -> tuple[NDArray[np.float64], ...]:
    """``(u, v) ← (c u − s v, s u + c v)`` with the operations of the plain expression.

    ``t`` and ``w`` are scratch; returns the buffers now holding ``(u, v, scratch1, scratch2)``.
    """
    c, s = trig
    np.multiply(c, u, out=t)
    np.multiply(s, v, out=w)
    np.subtract(t, w, out=t)  # new u
    np.multiply(s, u, out=w)
    np.multiply(c, v, out=v)
    np.add(w, v, out=v)  # new v
    return t, v, u, w


def _fk_chunk(rows: NDArray[np.float64], out: NDArray[np.float64], ws: _Workspace, layout: DHLayout) -> None:
    """FK of ``rows`` (m, C) into ``out`` (m, 3), carrying the tool origin back to the base."""
    m = rows.shape[0]
    columns = ws.columns[:, :m]
    np.copyto(columns, rows.T)
    constant = columns.min(axis=1) == columns.max(axis=1)  # False for NaN
    x, y, z, t, w, c, s = (v[:m] for v in ws.vectors)
    x.fill(0.0)
    y.fill(0.0)
    z.fill(0.0)
    for last, (i_theta, i_d, i_a, i_alpha) in zip(
        (True, *(False,) * (len(layout.joints) - 1)), reversed(layout.joints), strict=True
    ):
        if i_alpha is not None:
            y, z, t, w = _rotate(_trig(columns, i_alpha, bool(constant[i_alpha]), c, s), y, z, t, w)
        if i_a is not None:
            np.add(x, columns[i_a], out=x)
        if i_d is not None:
            np.add(z, columns[i_d], out=z)
        if last and i_a is None and np.isfinite(columns[i_theta]).all():
            continue  # the tool origin is on the last joint's z axis: rotating (0, 0, d) about z is exact
        x, y, t, w = _rotate(_trig(columns, i_theta, bool(constant[i_theta]), c, s), x, y, t, w)
    out[:, 0] = x
    out[:, 1] = y
    out[:, 2] = z


def forward_kinematics(dh: NDArray[np.floating], layout: DHLayout = UR5_LAYOUT) -> NDArray[np.float64]:
    """End-effector positions of DH matrices.

    Parameters
    ----------
    dh : ndarray of shape (..., C)
        DH parameters in ``layout.columns`` order, usually (n_samples, T, C).
    layout : DHLayout
        The columns' meaning; default SPEC's UR5 (:data:`COLUMNS`).

    Returns
    -------
    position_mm : ndarray of shape (..., 3)
        End-effector (x, y, z) in millimetres.
    """
    arr: NDArray[np.float64] = np.asarray(dh, dtype=np.float64)
    width = layout.n_columns
    if arr.ndim == 0 or arr.shape[-1] != width:
        raise ValueError(f"last axis must hold the {width} DH columns, got shape {arr.shape}")
    shape = arr.shape[:-1]
    rows = arr.reshape(-1, width)
    n = rows.shape[0]
    out = np.empty((n, 3))
    if n:
        ws = _Workspace(min(n, CHUNK_POSES), width)
        for start in range(0, n, CHUNK_POSES):
            stop = min(start + CHUNK_POSES, n)
            _fk_chunk(rows[start:stop], out[start:stop], ws, layout)
    return out.reshape(*shape, 3)
