"""Robot presets: DH tables as their makers publish them, in mm and deg.

Each row is one revolute joint, base to tool: ``(d_mm, a_mm, alpha_deg)`` of the preset's
convention, standard (distal) DH or, for the Panda, Craig's modified DH, whose row i holds
``d_i``, ``a_(i-1)``, ``alpha_(i-1)`` (STUDY.md). A preset may carry a fixed flange after its
last joint (``flange_mm`` along the last z axis), as its maker publishes it. Sources are
cited in ``docs/design.md`` ("Robot presets"). Universal Robots publish ``a2`` and ``a3``
as negative numbers; they are kept so, and the sign rule of STUDY.md keeps them negative.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

__all__ = ["ROBOTS", "Convention", "Joint", "RobotPreset"]


class Joint(NamedTuple):
    """One revolute joint of a standard DH table: ``T = Rz(theta) Tz(d) Tx(a) Rx(alpha)``."""

    d: float  # mm
    a: float  # mm
    alpha: float  # deg


Convention = Literal["standard", "modified"]


class RobotPreset(NamedTuple):
    joints: tuple[Joint, ...]
    source: str
    convention: Convention = "standard"
    flange_mm: float = 0.0  # a fixed translation along the last joint's z axis


_UR_ALPHA = (90.0, 0.0, 0.0, 90.0, -90.0, 0.0)
_UR_SOURCE = (
    "Universal Robots, 'DH parameters for calculations of kinematics and dynamics' "
    "(universal-robots.com/articles/ur/application-installation/"
    "dh-parameters-for-calculations-of-kinematics-and-dynamics/)"
)


def _ur(d1: float, a2: float, a3: float, d4: float, d5: float, d6: float) -> RobotPreset:
    """A Universal Robots table from its six non-zero lengths (metres, as published)."""
    d = (d1, 0.0, 0.0, d4, d5, d6)
    a = (0.0, a2, a3, 0.0, 0.0, 0.0)
    joints = tuple(
        Joint(round(di * 1000, 6) + 0.0, round(ai * 1000, 6) + 0.0, alpha)
        for di, ai, alpha in zip(d, a, _UR_ALPHA, strict=True)
    )
    return RobotPreset(joints, _UR_SOURCE)


ROBOTS: dict[str, RobotPreset] = {
    "UR3": _ur(0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819),
    "UR5": _ur(0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823),
    "UR10": _ur(0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922),
    "UR3e": _ur(0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921),
    "UR5e": _ur(0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996),
    "UR10e": _ur(0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655),
    "UR16e": _ur(0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655),
    "UR20": _ur(0.2363, -0.862, -0.7287, 0.201, 0.1593, 0.1543),
    "UR30": _ur(0.2363, -0.637, -0.5037, 0.201, 0.1593, 0.1543),
    # Corke's Puma 560 (standard DH, Robotics Toolbox for Python, models/DH/Puma560.py, after
    # Armstrong, Khatib & Burdick 1986), its 0.67183 m shoulder height as d1.
    "Puma560": RobotPreset(
        (
            Joint(671.83, 0.0, 90.0),
            Joint(0.0, 431.8, 0.0),
            Joint(150.05, 20.3, -90.0),
            Joint(431.8, 0.0, 90.0),
            Joint(0.0, 0.0, -90.0),
            Joint(0.0, 0.0, 0.0),
        ),
        "P. Corke, Robotics Toolbox for Python, roboticstoolbox/models/DH/Puma560.py "
        "(Armstrong, Khatib & Burdick, 'The explicit dynamic model and inertial parameters "
        "of the PUMA 560 arm', ICRA 1986)",
    ),
    # Franka Emika's published table (modified DH; frankaemika.github.io/docs/control_parameters.html),
    # row i = (d_i, a_(i-1), alpha_(i-1)), and its flange 107 mm along the last z axis.
    "Panda": RobotPreset(
        (
            Joint(333.0, 0.0, 0.0),
            Joint(0.0, 0.0, -90.0),
            Joint(316.0, 0.0, 90.0),
            Joint(0.0, 82.5, 90.0),
            Joint(384.0, -82.5, -90.0),
            Joint(0.0, 0.0, 90.0),
            Joint(0.0, 88.0, 90.0),
        ),
        "Franka Emika, 'Robot and interface specifications: Denavit-Hartenberg parameters' "
        "(frankaemika.github.io/docs/control_parameters.html), modified DH after Craig, flange d = 107 mm",
        convention="modified",
        flange_mm=107.0,
    ),
}
