"""The simulated arm of bench/simulated_arm.py: its FK, the size and sense of its errors, its noise."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh

BENCH = Path(__file__).resolve().parents[2] / "bench"
sys.path.insert(0, str(BENCH))
from simulated_arm import Arm, measure, true_positions  # noqa: E402

PERFECT = Arm(0, 0.0, (np.inf, np.inf), (0.0,) * 6, (0.0,) * 6, 0.0, (0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def dh() -> np.ndarray:
    return sample_dh(2000, 21, study=SPEC_STUDY)


def test_an_arm_without_errors_is_the_dh_model(dh: np.ndarray) -> None:
    # its FK is written apart from app.domain.kinematics: the two agree to rounding
    np.testing.assert_allclose(
        true_positions(dh, PERFECT), SPEC_STUDY.forward_kinematics(dh), rtol=0, atol=1e-9
    )


@pytest.mark.parametrize("number", [1, 2, 3, 4, 5])
def test_non_geometric_errors_are_a_tenth_to_one_millimetre(dh: np.ndarray, number: int) -> None:
    error = np.linalg.norm(true_positions(dh, Arm.draw(number)) - SPEC_STUDY.forward_kinematics(dh), axis=-1)
    assert error.min() >= 0.1 and np.median(error) <= 1.0 and error.max() <= 1.0


def test_each_error_does_what_its_model_says(dh: np.ndarray) -> None:
    fk = SPEC_STUDY.forward_kinematics(dh)
    arm = Arm.draw(1)
    tcp = dataclasses.replace(PERFECT, tcp_mm=arm.tcp_mm)
    # a rigid offset in the flange frame: the same distance in every pose
    np.testing.assert_allclose(
        np.linalg.norm(true_positions(dh, tcp) - fk, axis=-1), np.linalg.norm(arm.tcp_mm)
    )
    # gravity bends the arm down
    sag = true_positions(dh, dataclasses.replace(PERFECT, stiffness_nm_per_rad=arm.stiffness_nm_per_rad)) - fk
    assert (sag[..., 2] < 0).all() and 0.05 < np.abs(sag).max() < 1.0
    # the gear error follows the joint angle along the path: it changes from step to step
    gear = (
        true_positions(
            dh,
            dataclasses.replace(
                PERFECT, gear_amplitude_deg=arm.gear_amplitude_deg, gear_phase_rad=arm.gear_phase_rad
            ),
        )
        - fk
    )
    assert np.ptp(np.linalg.norm(gear, axis=-1).mean(axis=0)) > 0.01
    twist = true_positions(dh, dataclasses.replace(PERFECT, beta_deg=arm.beta_deg)) - fk
    assert np.linalg.norm(twist, axis=-1).min() > 0.05


def test_tracker_noise_is_seeded_per_trajectory(dh: np.ndarray) -> None:
    arm = Arm.draw(3)
    noisy = measure(dh[:500], arm, 0.01)
    noise = noisy - true_positions(dh[:500], arm)
    assert noise.std() == pytest.approx(0.01, rel=0.05)
    np.testing.assert_array_equal(measure(dh[7:9], arm, 0.01), noisy[7:9])  # batch does not matter
    assert not np.array_equal(
        measure(dh[:5], Arm.draw(4), 0.01) - true_positions(dh[:5], Arm.draw(4)), noise[:5]
    )


def test_the_program(tmp_path: Path, dh: np.ndarray) -> None:
    np.save(tmp_path / "dh.npy", dh[:4])
    program = [sys.executable, str(BENCH / "simulated_arm.py"), "--arm", "2"]
    subprocess.run([*program, str(tmp_path / "dh.npy"), str(tmp_path / "out.npy")], check=True)
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), measure(dh[:4], Arm.draw(2)))
    np.savez(tmp_path / "sim.npz", dh=dh[:4], position_mm=np.zeros((4, 10, 3)))
    subprocess.run(
        [*program, "--noise-mm", "0", str(tmp_path / "sim.npz"), str(tmp_path / "m.npz")], check=True
    )
    with np.load(tmp_path / "m.npz") as f:
        np.testing.assert_array_equal(f["dh"], dh[:4])
        np.testing.assert_array_equal(f["position_mm"], true_positions(dh[:4], Arm.draw(2)))
    described = subprocess.run([*program, "--describe"], check=True, capture_output=True, text=True).stdout
    assert json.loads(described)["number"] == 2


def test_the_error_scale_multiplies_every_error_of_the_same_draw(dh: np.ndarray) -> None:
    fk = SPEC_STUDY.forward_kinematics(dh)
    assert Arm.draw(3, scale=1.0) == Arm.draw(3)
    base, big = Arm.draw(3), Arm.draw(3, scale=4.0)
    assert big.tcp_mm == tuple(4 * t for t in base.tcp_mm) and big.beta_deg == 4 * base.beta_deg
    assert big.stiffness_nm_per_rad == tuple(k / 4 for k in base.stiffness_nm_per_rad)
    error = np.linalg.norm(true_positions(dh, big) - fk, axis=-1)
    small = np.linalg.norm(true_positions(dh, base) - fk, axis=-1)
    np.testing.assert_allclose(error, 4 * small, rtol=0.02)  # nearly linear in the errors at this size
    assert 1.0 < error.max() <= 4.0
