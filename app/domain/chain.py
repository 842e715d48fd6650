"""Forward kinematics of any serial chain of elementary motions: the pose (position and
orientation) of its last frame, vectorised over poses.

A :class:`Chain` is a list of :class:`Motion` s applied from the base outward: a rotation
about, or a translation along, one axis of the current frame, by a column of the DH matrix
(degrees or millimetres) or by a constant, and fixed rotations given as matrices. Modified
DH (``Rx(α) Tx(a) Rz(θ) Tz(d)`` per joint), standard DH with a tool or an orientation
(``Rz(θ) Tz(d) Tx(a) Rx(α)``), URDF joints (``T(xyz) Rz(yaw) Ry(pitch) Rx(roll) R_axis(θ)``)
and a tool (``T(xyz) Rz(yaw) Ry(pitch) Rx(roll)``) are all such lists
(:meth:`app.domain.study.Study.chain`).

The pose is composed forward, ``(R, p) ← (R · M, p + R · t)``: a rotation about a frame axis
changes two columns of R (four products and two sums of vectors), a translation along one
adds a column of R to p. Constant motions next to each other are folded into one fixed
transform when the chain is built. Poses are processed in chunks of :data:`CHUNK_POSES`
with every column transposed once, so no (n, 4, 4) temporaries are made.

Standard-DH studies without a tool or orientation keep the specialised position-only path
of :mod:`app.domain.kinematics` (SPEC's data are pinned to it bit for bit); the two agree to
1e-9 mm (``tests/domain/test_chain.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["CHUNK_POSES", "Chain", "Motion", "rotvec_deg"]

CHUNK_POSES = 8192


@dataclass(frozen=True)
class Motion:
    """One elementary motion of a chain.

    ``kind`` ``"R"``: rotate about frame axis ``axis`` (0 x, 1 y, 2 z) by ``sign`` × the
    angle; ``"T"``: translate along it by ``sign`` × the length; ``"M"``: apply the fixed
    rotation ``matrix`` (3 × 3). The amount is column ``column`` of a DH row (degrees or
    millimetres) or, when ``column`` is None, the constant ``value`` (radians or mm).
    """

    kind: str
    axis: int = 0
    column: int | None = None
    value: float = 0.0
    sign: float = 1.0
    matrix: tuple[tuple[float, ...], ...] | None = None

    @classmethod
    def rotate(cls, axis: int, column: int | None = None, radians: float = 0.0, sign: float = 1.0) -> Motion:
        return cls("R", axis, column, radians, sign)

    @classmethod
    def translate(cls, axis: int, column: int | None = None, mm: float = 0.0, sign: float = 1.0) -> Motion:
        return cls("T", axis, column, mm, sign)

    @classmethod
    def fixed(cls, matrix: NDArray[np.float64]) -> Motion:
        return cls("M", matrix=tuple(tuple(float(v) for v in row) for row in np.asarray(matrix)))

    @property
    def constant(self) -> bool:
        return self.column is None


def _elementary(m: Motion) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The (R, t) of a constant motion."""
    rot, t = np.eye(3), np.zeros(3)
    if m.kind == "M":
        assert m.matrix is not None
        rot = np.array(m.matrix, dtype=np.float64)
    elif m.kind == "T":
        t[m.axis] = m.sign * m.value
    else:
        c, s = np.cos(m.sign * m.value), np.sin(m.sign * m.value)
        i, j = (m.axis + 1) % 3, (m.axis + 2) % 3
        rot[i, i], rot[i, j], rot[j, i], rot[j, j] = c, -s, s, c
    return rot, t


@dataclass(frozen=True)
class _Fixed:
    """A folded run of constant motions: (R, t) applied as one transform."""

    rotation: NDArray[np.float64]
    translation: NDArray[np.float64]


class Chain:
    """A serial chain over DH rows of ``width`` columns.

    Parameters
    ----------
    motions : sequence of Motion
        Base to tip; constant runs are folded into fixed transforms.
    width : int
        Columns of a DH row.
    angle_columns : sequence of int
        The columns in degrees (the rest are millimetres).
    """

    def __init__(self, motions: Sequence[Motion], width: int, angle_columns: Sequence[int]) -> None:
        self.width = width
        self.angle_columns = tuple(angle_columns)
        self.steps: list[Motion | _Fixed] = []
        rot, t, pending = np.eye(3), np.zeros(3), False
        for m in motions:
            if m.constant:
                r2, t2 = _elementary(m)
                rot, t, pending = rot @ r2, t + rot @ t2, True
                continue
            if pending:
                self.steps.append(_Fixed(rot, t))
                rot, t, pending = np.eye(3), np.zeros(3), False
            self.steps.append(m)
        if pending:
            self.steps.append(_Fixed(rot, t))

    def pose(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Position (..., 3) in mm and rotation matrix (..., 3, 3) of the chain's last frame
        for DH rows (..., width)."""
        arr = np.asarray(dh, dtype=np.float64)
        if arr.ndim == 0 or arr.shape[-1] != self.width:
            raise ValueError(f"last axis must hold the {self.width} columns, got shape {arr.shape}")
        rows = arr.reshape(-1, self.width)
        n = len(rows)
        position, rotation = np.empty((n, 3)), np.empty((n, 3, 3))
        for start in range(0, n, CHUNK_POSES):
            stop = min(start + CHUNK_POSES, n)
            self._chunk(rows[start:stop], position[start:stop], rotation[start:stop])
        return position.reshape(*arr.shape[:-1], 3), rotation.reshape(*arr.shape[:-1], 3, 3)

    def position(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        return self.pose(dh)[0]

    def _chunk(self, rows: NDArray[np.float64], position: NDArray[np.float64], rotation: NDArray[np.float64]) -> None:
        m = len(rows)
        columns = rows.T.copy()  # (width, m), converted to radians below: never the caller's array
        if self.angle_columns:
            columns[list(self.angle_columns)] = np.deg2rad(columns[list(self.angle_columns)])
        # r[k] is the k-th column of R (a (3, m) array of its components); p is (3, m)
        r = [np.zeros((3, m)) for _ in range(3)]
        for k in range(3):
            r[k][k] = 1.0
        p = np.zeros((3, m))
        for step in self.steps:
            if isinstance(step, _Fixed):
                for k in range(3):
                    if step.translation[k] != 0.0:
                        p += r[k] * step.translation[k]
                r = [_combine(r, step.rotation[:, j], m) for j in range(3)]
                continue
            assert step.column is not None
            amount = columns[step.column] if step.sign == 1.0 else step.sign * columns[step.column]
            if step.kind == "T":
                p += r[step.axis] * amount
                continue
            i, j = (step.axis + 1) % 3, (step.axis + 2) % 3
            c, s = np.cos(amount), np.sin(amount)
            r[i], r[j] = r[i] * c + r[j] * s, r[j] * c - r[i] * s
        position[:] = p.T
        rotation[:] = np.stack(r, axis=-1).transpose(1, 0, 2)  # (3 comps, m, 3 cols) → (m, 3, 3)


def _combine(r: list[NDArray[np.float64]], weights: NDArray[np.float64], m: int) -> NDArray[np.float64]:
    """Σ_i weights[i] · r[i], skipping zero weights (a fixed rotation's column of R · M)."""
    out = np.zeros((3, m))
    for i in range(3):
        if weights[i] != 0.0:
            out += r[i] * weights[i]
    return out


def rotvec_deg(nominal: NDArray[np.float64], rotation: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation vectors (deg) of ``nominalᵀ · rotation``: (..., 3, 3) → (..., 3), in the
    nominal frame; ``nominal`` broadcasts against ``rotation``."""
    delta = np.matmul(np.swapaxes(nominal, -1, -2), rotation)
    shape = delta.shape[:-2]
    flat = delta.reshape(-1, 3, 3)
    if not len(flat):
        return np.empty((*shape, 3))
    # Imported here: only exact rotations need it (training, evaluation, simulate, the
    # out-of-domain fallback), so that reading a study or starting the CLI imports no scipy.
    from scipy.spatial.transform import Rotation

    out = Rotation.from_matrix(flat).as_rotvec(degrees=True)
    return np.asarray(out, dtype=np.float64).reshape(*shape, 3)
