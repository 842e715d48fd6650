"""The synthetic source domain: inside the target's PCA box, labelled by simplified FK + noise."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.kinematics import COLUMNS, forward_kinematics
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import UNCERTAIN_ANGLES, UNCERTAIN_LENGTHS, simulate
from app.learning.preprocessing import PreprocessingChain
from app.learning.source_domain import simplified_forward_kinematics, synthetic_source


@pytest.fixture(scope="module")
def chain() -> PreprocessingChain:
    dh, pos = simulate(1000, 21, study=SPEC_STUDY)
    return PreprocessingChain().fit(dh, pos)


def test_simplified_fk_uses_only_theta1() -> None:
    rng = np.random.default_rng(0)
    dh = np.broadcast_to(SPEC_STUDY.nominal_dh(), (4, 10, 15)).copy()
    dh += rng.normal(0.0, 0.5, dh.shape)  # every parameter off nominal
    expected = np.broadcast_to(SPEC_STUDY.nominal_dh(), dh.shape).copy()
    expected[..., 0] = dh[..., 0]
    np.testing.assert_array_equal(simplified_forward_kinematics(dh, study=SPEC_STUDY), forward_kinematics(expected))
    np.testing.assert_array_equal(
        simplified_forward_kinematics(SPEC_STUDY.nominal_dh()[None], study=SPEC_STUDY), SPEC_STUDY.nominal_trajectory_mm()[None]
    )
    # theta1 matters: a base rotation of 1 deg moves the tool by ~2 π r / 360 at r ≈ 610 mm.
    turned = SPEC_STUDY.nominal_dh()[None].copy()
    turned[..., COLUMNS.index("theta1")] += 1.0
    shift = np.linalg.norm(simplified_forward_kinematics(turned, study=SPEC_STUDY) - SPEC_STUDY.nominal_trajectory_mm(), axis=-1)
    radius = np.linalg.norm(SPEC_STUDY.nominal_trajectory_mm()[:, :2], axis=-1)
    np.testing.assert_allclose(shift[0], 2 * radius * np.sin(np.deg2rad(0.5)), rtol=1e-12)


def test_source_points_lie_inside_the_target_pca_box(chain: PreprocessingChain) -> None:
    dh, pos = synthetic_source(chain, 500, 0.1, seed=3, study=SPEC_STUDY)
    assert dh.shape == (500, 10, 15) and pos.shape == (500, 10, 3)
    comps = chain.transform(dh)
    assert np.all(comps >= chain.pca_min_ - 1e-8) and np.all(comps <= chain.pca_max_ + 1e-8)
    # They fill the box: every coordinate reaches close to both of its bounds.
    width = chain.pca_max_ - chain.pca_min_
    assert np.all(comps.min(axis=0) < chain.pca_min_ + 0.05 * width)
    assert np.all(comps.max(axis=0) > chain.pca_max_ - 0.05 * width)


def test_inverse_transform_then_transform_returns_the_components(chain: PreprocessingChain) -> None:
    rng = np.random.default_rng(8)
    comps = rng.uniform(chain.pca_min_, chain.pca_max_, (200, chain.n_components_))
    np.testing.assert_allclose(chain.transform(chain.inverse_transform(comps)), comps, rtol=0, atol=1e-8)


def test_source_keeps_the_fixed_parameters_nominal(chain: PreprocessingChain) -> None:
    dh, _ = synthetic_source(chain, 100, 0.1, seed=4, study=SPEC_STUDY)
    fixed = [i for i, c in enumerate(COLUMNS) if c not in UNCERTAIN_ANGLES + UNCERTAIN_LENGTHS]
    assert len(fixed) == 7  # theta2 theta3 theta4 theta6 alpha1 alpha4 alpha5
    np.testing.assert_allclose(
        dh[..., fixed], np.broadcast_to(SPEC_STUDY.nominal_dh()[..., fixed], dh[..., fixed].shape), atol=1e-9
    )


def test_labels_are_simplified_fk_plus_the_configured_noise(chain: PreprocessingChain) -> None:
    noise = 0.25
    dh, pos = synthetic_source(chain, 2000, noise, seed=5, study=SPEC_STUDY)
    residual = pos - simplified_forward_kinematics(dh, study=SPEC_STUDY)
    # 60,000 residuals: the std estimate's relative standard error is ~0.3 %.
    assert np.std(residual) == pytest.approx(noise, rel=0.02)
    assert abs(np.mean(residual)) < 5 * noise / np.sqrt(residual.size)
    for axis in range(3):
        assert np.std(residual[..., axis]) == pytest.approx(noise, rel=0.04)


def test_zero_noise_gives_exact_simplified_fk(chain: PreprocessingChain) -> None:
    dh, pos = synthetic_source(chain, 50, 0.0, seed=6, study=SPEC_STUDY)
    np.testing.assert_array_equal(pos, simplified_forward_kinematics(dh, study=SPEC_STUDY))


def test_source_is_seeded(chain: PreprocessingChain) -> None:
    a = synthetic_source(chain, 40, 0.1, seed=9, study=SPEC_STUDY)
    b = synthetic_source(chain, 40, 0.1, seed=9, study=SPEC_STUDY)
    c = synthetic_source(chain, 40, 0.1, seed=10, study=SPEC_STUDY)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[1], c[1])
