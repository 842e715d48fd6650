"""Standard (distal) Denavit–Hartenberg forward kinematics of the UR5, vectorised.

A sample is a (10, 15) matrix: one row per time step, the 15 non-zero DH parameters in
the order of :data:`COLUMNS` (degrees for angles, millimetres for lengths). The forward
kinematics returns the end-effector position in millimetres, base at the origin, no tool.

Only the position is needed, so instead of multiplying 4×4 matrices the origin of the
tool frame is carried back through ``T_6 … T_1``: each ``T_i = Rz(θ) Tz(d) Tx(a) Rx(α)``
acts on a point as "rotate about x by α, add a to x, add d to z, rotate about z by θ".
That is a handful of element-wise operations per joint on (N, 10) arrays: no Python loop
over samples or steps, and no (N, 10, 4, 4) temporaries.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ANGLE_COLUMNS",
    "COLUMNS",
    "COMMANDED_THETA5_DEG",
    "LENGTH_COLUMNS",
    "N_COLUMNS",
    "N_STEPS",
    "NOMINAL_DH",
    "OUTPUT_COLUMNS",
    "forward_kinematics",
    "nominal_dh",
    "nominal_trajectory_mm",
]

COLUMNS: tuple[str, ...] = (
    "theta1", "theta2", "theta3", "theta4", "theta5", "theta6",
    "d1", "d4", "d5", "d6", "a2", "a3", "alpha1", "alpha4", "alpha5",
)  # fmt: skip
ANGLE_COLUMNS = tuple(c for c in COLUMNS if c.startswith(("theta", "alpha")))
LENGTH_COLUMNS = tuple(c for c in COLUMNS if c.startswith(("a", "d")) and c not in ANGLE_COLUMNS)
OUTPUT_COLUMNS: tuple[str, ...] = ("x", "y", "z")
N_STEPS = 10
N_COLUMNS = len(COLUMNS)

_INDEX = {name: i for i, name in enumerate(COLUMNS)}

# Nominal UR5 (paper Table 1 as SPEC reads it); theta1 and theta5 are the commanded ones.
NOMINAL_DH: dict[str, float] = {
    "theta1": 90.0, "theta2": -28.4, "theta3": 89.82, "theta4": 58.67, "theta5": 0.0,
    "theta6": -179.99, "d1": 89.2, "d4": 109.4, "d5": 94.75, "d6": 82.5,
    "a2": 425.0, "a3": 392.0, "alpha1": 90.0, "alpha4": 90.0, "alpha5": -90.0,
}  # fmt: skip
# Commanded motion (paper Table 2): theta5 sweeps from -90 to 90 deg in 10 steps.
COMMANDED_THETA5_DEG: NDArray[np.float64] = np.linspace(-90.0, 90.0, N_STEPS)


def nominal_dh() -> NDArray[np.float64]:
    """The nominal (10, 15) DH matrix of the commanded trajectory."""
    row = np.array([NOMINAL_DH[c] for c in COLUMNS])
    dh = np.tile(row, (N_STEPS, 1))
    dh[:, _INDEX["theta5"]] = COMMANDED_THETA5_DEG
    return dh


def _joint_table(dh: NDArray[np.float64]) -> list[tuple[object, object, object, object]]:
    """(theta, d, a, alpha) per joint; zeros where the UR5 has no parameter."""
    col = lambda name: dh[..., _INDEX[name]]  # noqa: E731
    return [
        (col("theta1"), col("d1"), 0.0, col("alpha1")),
        (col("theta2"), 0.0, col("a2"), 0.0),
        (col("theta3"), 0.0, col("a3"), 0.0),
        (col("theta4"), col("d4"), 0.0, col("alpha4")),
        (col("theta5"), col("d5"), 0.0, col("alpha5")),
        (col("theta6"), col("d6"), 0.0, 0.0),
    ]


def forward_kinematics(dh: NDArray[np.floating]) -> NDArray[np.float64]:
    """End-effector positions of DH matrices.

    Parameters
    ----------
    dh : ndarray of shape (..., 15)
        DH parameters in :data:`COLUMNS` order, usually (n_samples, 10, 15).

    Returns
    -------
    position_mm : ndarray of shape (..., 3)
        End-effector (x, y, z) in millimetres.
    """
    dh = np.asarray(dh, dtype=np.float64)
    if dh.shape[-1] != N_COLUMNS:
        raise ValueError(f"last axis must hold the {N_COLUMNS} DH columns, got shape {dh.shape}")
    shape = dh.shape[:-1]
    x = np.zeros(shape)
    y = np.zeros(shape)
    z = np.zeros(shape)
    for theta, d, a, alpha in reversed(_joint_table(dh)):
        if not (isinstance(alpha, float) and alpha == 0.0):
            ca, sa = np.cos(np.deg2rad(alpha)), np.sin(np.deg2rad(alpha))
            y, z = ca * y - sa * z, sa * y + ca * z
        x = x + a
        z = z + d
        ct, st = np.cos(np.deg2rad(theta)), np.sin(np.deg2rad(theta))
        x, y = ct * x - st * y, st * x + ct * y
    return np.stack([x, y, z], axis=-1)


def nominal_trajectory_mm() -> NDArray[np.float64]:
    """FK of the nominal DH matrix, shape (10, 3): the reference for deviations."""
    return forward_kinematics(nominal_dh())
