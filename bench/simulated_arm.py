"""A simulated real arm: measured positions that the DH model alone cannot predict.

    python bench/simulated_arm.py [--arm N] [--noise-mm S] [--error-scale K] [--study FILE] DH.npy OUT.npy
    python bench/simulated_arm.py --arm N --noise-mm 0 SIM.npz MEASURED.npz
    python bench/simulated_arm.py --arm N --describe

Usable as ``atgp train --label-command`` (the two positional arguments) and as the
"tracker" of a campaign. Reads k DH matrices (k, T, C) of the study (default SPEC's),
writes their measured TCP positions (k, T, 3) float64 mm. Given an NPZ with ``dh`` (what
``atgp simulate`` writes) and an output ending in ``.npz``, it writes a measured data set
instead, ``dh`` and ``position_mm``, as ``atgp evaluate --data`` reads.

The arm's geometry is the DH matrix itself (the study's sampler plays the role of the
arm's tolerances); on top of it, arm ``N`` has these non-geometric errors, its parameters
drawn once from ``default_rng(N)`` within the ranges below (``--describe`` prints them):

1. **Joint compliance of joints 2 and 3 under gravity.** Point masses: the upper arm
   (8.4 kg) half-way between joints 2 and 3, the forearm (2.3 kg) half-way between joint 3
   and the wrist, the wrist and a payload (2.7 kg + U(0, 3) kg) at the flange. The gravity
   torque about each of the two axes (gravity along −z of the base) bends the joint by
   ``Δθ = τ / K``, K2 ~ U(1, 2.5)·10⁵ N·m/rad, K3 ~ U(2, 5)·10⁴ N·m/rad: 0.2–0.5 mrad.
2. **Gear transmission error**, periodic in each joint's angle: ``Δθ_i = A_i sin(2 θ_i + φ_i)``
   (two cycles per revolution, as a harmonic drive's), A ~ U(0.003, 0.01)° for joints 1–3
   and U(0.005, 0.02)° for joints 4–6, φ ~ U(0, 2π).
3. **Axes 2 and 3 not parallel**: a rotation ``Ry(β)`` after joint 2's DH transform (the
   Hayati parameter that standard DH cannot express, since it only twists about x),
   |β| ~ U(0.02, 0.06)°, either sign.
4. **TCP offset**: the measured point sits at (tx, ty, tz) in the flange frame, each
   component ±U(0.05, 0.35) mm, instead of at the flange's origin.
5. **Tracker noise**: N(0, S²) per coordinate, S = ``--noise-mm`` (default 0.005 mm),
   drawn from a seed made of the arm number and the SHA-256 of the trajectory's DH
   matrix, so a trajectory's measurement does not depend on the batch it came in (and
   measuring it again gives the same numbers).

``--error-scale K`` multiplies errors 1–4 by K (the compliance through 1/K of the stiffness):
K = 4 makes an arm whose non-geometric errors reach 2–4 mm.

Angles bend before the FK (compliance from the torques of the commanded pose, one pass:
the deflection is a millionth of a radian's worth of a change in the torque). The FK here
is written apart from ``app.domain.kinematics`` on purpose: it is the "real" arm.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from app.domain.study import SPEC_STUDY, Study, load_study  # noqa: E402

GRAVITY = 9.81  # m/s²
CHUNK = 65536  # poses per FK chunk


@dataclass(frozen=True)
class Arm:
    """The non-geometric errors of one arm (SI units for the mechanics, mm and deg otherwise)."""

    number: int
    payload_kg: float
    stiffness_nm_per_rad: tuple[float, float]  # joints 2, 3
    gear_amplitude_deg: tuple[float, ...]  # joints 1…n
    gear_phase_rad: tuple[float, ...]
    beta_deg: float  # Ry between axes 2 and 3
    tcp_mm: tuple[float, float, float]  # in the flange frame

    MASSES_KG = (8.4, 2.3, 2.7)  # upper arm, forearm, wrist (payload added)

    @classmethod
    def draw(cls, number: int, n_joints: int = 6, scale: float = 1.0) -> Arm:
        """Arm ``number``'s errors, each multiplied by ``scale`` (the same draws)."""
        rng = np.random.default_rng(number)
        sign = rng.choice([-1.0, 1.0], size=4)
        amplitude = [rng.uniform(0.003, 0.01) if i < 3 else rng.uniform(0.005, 0.02) for i in range(n_joints)]
        return cls(
            number=number,
            payload_kg=float(rng.uniform(0.0, 3.0)),
            stiffness_nm_per_rad=(float(rng.uniform(1e5, 2.5e5)) / scale, float(rng.uniform(2e4, 5e4)) / scale),
            gear_amplitude_deg=tuple(float(a) * scale for a in amplitude),
            gear_phase_rad=tuple(float(p) for p in rng.uniform(0.0, 2 * np.pi, n_joints)),
            beta_deg=float(sign[0] * rng.uniform(0.02, 0.06)) * scale,
            tcp_mm=tuple(float(s * rng.uniform(0.05, 0.35)) * scale for s in sign[1:]),  # type: ignore[arg-type]
        )


def _joint_table(dh: NDArray[np.float64], study: Study) -> NDArray[np.float64]:
    """(N, n, 4) rows of (theta deg, d mm, a mm, alpha deg) per joint from (N, C) DH rows."""
    table = np.zeros((len(dh), study.n_joints, 4))
    kinds = {"theta": 0, "d": 1, "a": 2, "alpha": 3}
    for j, name in enumerate(study.columns):
        kind = name.rstrip("0123456789")
        table[:, int(name[len(kind) :]) - 1, kinds[kind]] = dh[:, j]
    return table


def _transforms(table: NDArray[np.float64], beta_rad: float) -> list[NDArray[np.float64]]:
    """Cumulative base→frame i transforms (N, 4, 4), i = 0…n, standard DH plus Ry(β) after joint 2."""
    n = len(table)
    frames = [np.broadcast_to(np.eye(4), (n, 4, 4)).copy()]
    for i in range(table.shape[1]):
        th, d, a, al = np.radians(table[:, i, 0]), table[:, i, 1], table[:, i, 2], np.radians(table[:, i, 3])
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        t = np.zeros((n, 4, 4))
        t[:, 0, 0], t[:, 0, 1], t[:, 0, 2], t[:, 0, 3] = ct, -st * ca, st * sa, a * ct
        t[:, 1, 0], t[:, 1, 1], t[:, 1, 2], t[:, 1, 3] = st, ct * ca, -ct * sa, a * st
        t[:, 2, 1], t[:, 2, 2], t[:, 2, 3] = sa, ca, d
        t[:, 3, 3] = 1.0
        if i == 1 and beta_rad:
            cb, sb = np.cos(beta_rad), np.sin(beta_rad)
            ry = np.array([[cb, 0, sb, 0], [0, 1, 0, 0], [-sb, 0, cb, 0], [0, 0, 0, 1.0]])
            t = t @ ry
        frames.append(frames[-1] @ t)
    return frames


def _gravity_deflection(frames: list[NDArray[np.float64]], arm: Arm) -> NDArray[np.float64]:
    """Δθ (N, 2) in rad of joints 2 and 3 from the gravity torques of the given pose."""
    o = [f[:, :3, 3] / 1000.0 for f in frames]  # origins in m
    z = [f[:, :3, 2] for f in frames]
    m_upper, m_fore, m_wrist = arm.MASSES_KG
    masses = [
        (m_upper, (o[1] + o[2]) / 2),
        (m_fore, (o[2] + o[3]) / 2),
        (m_wrist + arm.payload_kg, o[-1]),
    ]
    force = np.array([0.0, 0.0, -GRAVITY])
    out = np.zeros((len(o[0]), 2))
    for col, joint in enumerate((2, 3)):  # joint j turns about z_{j-1} through o_{j-1}
        axis, origin = z[joint - 1], o[joint - 1]
        for k, (mass, point) in enumerate(masses):
            if k < joint - 2:  # the upper arm does not load joint 3
                continue
            torque = np.cross(point - origin, mass * force)
            out[:, col] += np.einsum("nk,nk->n", torque, axis)
    return out / np.array(arm.stiffness_nm_per_rad)


def true_positions(dh: NDArray[np.float64], arm: Arm, study: Study = SPEC_STUDY) -> NDArray[np.float64]:
    """The arm's noiseless TCP positions (k, T, 3) mm of DH matrices (k, T, C)."""
    k, steps = dh.shape[:2]
    rows = np.asarray(dh, dtype=np.float64).reshape(-1, study.n_columns)
    out = np.empty((len(rows), 3))
    amplitude = np.array(arm.gear_amplitude_deg)
    phase = np.array(arm.gear_phase_rad)
    beta = np.radians(arm.beta_deg)
    tcp = np.array([*arm.tcp_mm, 1.0])
    for start in range(0, len(rows), CHUNK):
        table = _joint_table(rows[start : start + CHUNK], study)
        table[:, :, 0] += amplitude * np.sin(2 * np.radians(table[:, :, 0]) + phase)
        deflection = _gravity_deflection(_transforms(table, beta), arm)
        table[:, 1:3, 0] += np.degrees(deflection)
        flange = _transforms(table, beta)[-1]
        out[start : start + len(table)] = (flange @ tcp)[:, :3]
    return out.reshape(k, steps, 3)


def measure(
    dh: NDArray[np.float64], arm: Arm, noise_mm: float = 0.005, study: Study = SPEC_STUDY
) -> NDArray[np.float64]:
    """Measured positions: :func:`true_positions` plus seeded tracker noise per trajectory."""
    positions = true_positions(dh, arm, study)
    if noise_mm > 0:
        for i, matrix in enumerate(np.ascontiguousarray(dh, dtype=np.float64)):
            digest = hashlib.sha256(matrix.tobytes()).digest()
            words = [int.from_bytes(digest[j : j + 4], "little") for j in range(0, 16, 4)]
            rng = np.random.default_rng([arm.number, *words])
            positions[i] += rng.normal(0.0, noise_mm, positions[i].shape)
    return positions


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dh", nargs="?", help="input NPY of DH matrices (k, T, C), or an NPZ with dh")
    parser.add_argument("out", nargs="?", help="output NPY of measured positions (k, T, 3) mm, or NPZ")
    parser.add_argument("--arm", type=int, default=1, help="which arm (seed of its errors)")
    parser.add_argument("--noise-mm", type=float, default=0.005, help="tracker noise std per coordinate")
    parser.add_argument("--error-scale", type=float, default=1.0, help="multiply the non-geometric errors by this")
    parser.add_argument("--study", help="study file; default SPEC's UR5 problem")
    parser.add_argument("--describe", action="store_true", help="print the arm's parameters as JSON")
    args = parser.parse_args(argv)
    study = load_study(args.study) if args.study else SPEC_STUDY
    arm = Arm.draw(args.arm, study.n_joints, args.error_scale)
    if args.describe:
        print(json.dumps(asdict(arm), indent=2))
        return 0
    if args.dh is None or args.out is None:
        parser.error("give DH.npy and OUT.npy (or --describe)")
    loaded = np.load(args.dh, allow_pickle=False)
    dh = loaded["dh"] if isinstance(loaded, np.lib.npyio.NpzFile) else loaded
    positions = measure(dh, arm, args.noise_mm, study)
    if args.out.endswith(".npz"):  # a measured data set, as `atgp evaluate --data` reads
        np.savez(args.out, dh=dh, position_mm=positions)
    else:
        np.save(args.out, positions)
    return 0


if __name__ == "__main__":
    sys.exit(main())
