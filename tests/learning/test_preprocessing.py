"""Modified Z-score filter, robust scaler and the PCA chain, on data with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import simulate
from app.learning.preprocessing import ModifiedZScoreFilter, PreprocessingChain, RobustScaler, flatten

# -- modified Z-score filter ----------------------------------------------------------------
_MAD_ONE = np.array([[-1.0], [-1.0], [0.0], [1.0], [1.0]])  # median 0, MAD 1 exactly


def test_filter_flags_exactly_the_planted_outliers() -> None:
    rng = np.random.default_rng(1)
    # Uniform columns: MAD = half the half-width, so the largest clean |z| is 0.6745 · 2 ≈ 1.35.
    X = rng.uniform(-1.0, 1.0, (300, 5))
    planted = {7: 0, 42: 3, 150: 4, 299: 1}
    for row, col in planted.items():
        X[row, col] = 10.0 if row % 2 else -10.0
    filt = ModifiedZScoreFilter().fit(X)
    assert np.flatnonzero(~filt.inlier_mask(X)).tolist() == sorted(planted)


def test_filter_zscore_is_the_formula() -> None:
    rng = np.random.default_rng(2)
    X = rng.normal(size=(101, 3))
    filt = ModifiedZScoreFilter().fit(X)
    median = np.median(X, axis=0)
    mad = np.median(np.abs(X - median), axis=0)
    np.testing.assert_array_equal(filt.median_, median)
    np.testing.assert_array_equal(filt.mad_, mad)
    np.testing.assert_allclose(filt.zscore(X), np.abs(0.6745 * (X - median) / mad), rtol=1e-15)


def test_filter_threshold_is_strict_at_the_boundary() -> None:
    filt = ModifiedZScoreFilter(threshold=3.5).fit(_MAD_ONE)
    assert filt.median_[0] == 0.0 and filt.mad_[0] == 1.0  # so z = 0.6745 · |x|
    x0 = 3.5 / 0.6745
    xs = np.array([np.nextafter(x0, 0.0), x0, np.nextafter(x0, np.inf), x0 * (1 - 1e-9), x0 * (1 + 1e-9)])
    xs = np.concatenate([xs, -xs])[:, None]
    expected = ~(0.6745 * np.abs(xs[:, 0]) > 3.5)
    assert expected.any() and not expected.all()  # both sides of the boundary are probed
    np.testing.assert_array_equal(filt.inlier_mask(xs), expected)
    # A z-score equal to the threshold is not above it; one ulp lower threshold flags it.
    point = np.array([[x0]])
    z = float(filt.zscore(point)[0, 0])
    assert ModifiedZScoreFilter(threshold=z).fit(_MAD_ONE).inlier_mask(point)[0]
    assert not ModifiedZScoreFilter(threshold=np.nextafter(z, 0.0)).fit(_MAD_ONE).inlier_mask(point)[0]


def test_filter_mad_zero_columns_never_flag() -> None:
    X = np.array(
        [
            [5.0, 0.0, -1.0],
            [5.0, 0.0, 0.0],
            [5.0, 0.0, 1.0],
            [5.0, 1.0, 0.5],
            [1e9, 7.0, -0.5],  # far out in both MAD-0 columns
        ]
    )
    filt = ModifiedZScoreFilter().fit(X)
    np.testing.assert_array_equal(filt.mad_[:2], [0.0, 0.0])
    assert filt.inlier_mask(X).all()
    np.testing.assert_array_equal(filt.zscore(X)[:, :2], 0.0)
    # The varying column still flags.
    assert not filt.inlier_mask(np.array([[5.0, 0.0, 100.0]]))[0]


# -- robust scaler --------------------------------------------------------------------------
def test_scaler_median_and_iqr_on_a_known_array() -> None:
    X = np.array(
        [
            [1.0, 10.0, 0.0],
            [2.0, 10.0, 0.0],
            [3.0, 10.0, 0.0],
            [4.0, 10.0, 0.0],
            [5.0, 10.0, 100.0],
        ]
    )
    scaler = RobustScaler().fit(X)
    # Column 0: median 3, quartiles 2 and 4 (linear interpolation) → IQR 2.
    np.testing.assert_array_equal(scaler.center_, [3.0, 10.0, 0.0])
    np.testing.assert_array_equal(scaler.scale_, [2.0, 1.0, 1.0])  # IQR 0 → 1
    np.testing.assert_array_equal(scaler.transform(X)[:, 0], [-1.0, -0.5, 0.0, 0.5, 1.0])
    np.testing.assert_array_equal(scaler.transform(X)[:, 1], 0.0)
    np.testing.assert_array_equal(scaler.transform(X)[:, 2], [0.0, 0.0, 0.0, 0.0, 100.0])
    np.testing.assert_array_equal(scaler.inverse_transform(scaler.transform(X)), X)


def test_scaler_inverse_round_trip() -> None:
    rng = np.random.default_rng(3)
    X = rng.normal(100.0, 3.0, (50, 7))
    scaler = RobustScaler().fit(X)
    Z = scaler.transform(X)
    np.testing.assert_allclose(np.median(Z, axis=0), 0.0, atol=1e-12)
    q25, q75 = np.percentile(Z, [25, 75], axis=0)
    np.testing.assert_allclose(q75 - q25, 1.0, rtol=1e-12)
    np.testing.assert_allclose(scaler.inverse_transform(Z), X, rtol=1e-15, atol=1e-12)


# -- PCA chain ------------------------------------------------------------------------------
def _block_rank3(n: int, noise: float, seed: int = 4) -> np.ndarray:
    """(n, 10, 15): 100 columns copy factor A, 30 factor B, 20 factor C (scaled, shifted).

    The three factors are permutations of one uniform sample, so after robust scaling every
    column has the same spread and PCA's variance shares are 100/150, 30/150, 20/150.
    """
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, n)
    factors = np.stack([u, rng.permutation(u), rng.permutation(u)], axis=1)
    owner = np.repeat([0, 1, 2], [100, 30, 20])
    gains = rng.uniform(0.5, 5.0, 150) * rng.choice([-1.0, 1.0], 150)
    X = factors[:, owner] * gains + rng.uniform(-50, 50, 150)
    X += noise * rng.normal(size=X.shape)
    return X.reshape(n, 10, 15)


def test_pca_keeps_the_known_rank() -> None:
    dh = _block_rank3(1500, noise=1e-6)
    chain = PreprocessingChain(variance_share=0.95).fit(dh)
    assert chain.n_removed_ == 0  # uniform-based factors have no modified-Z outliers
    assert chain.n_components_ == 3
    cum = chain.cumulative_variance_
    assert np.all(np.diff(cum) >= -1e-15)
    assert cum[-1] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(cum[:3], [100 / 150, 130 / 150, 1.0], atol=0.01)
    assert cum[2] > 1 - 1e-6
    # Fewest components reaching the share.
    for share, k in [(0.6, 1), (0.8, 2), (0.85, 2), (0.9, 3), (1.0 - 1e-9, 3)]:
        assert PreprocessingChain(variance_share=share).fit(dh).n_components_ == k, share


def test_pca_inverse_of_transform_is_identity_on_low_rank_data() -> None:
    dh = _block_rank3(500, noise=0.0, seed=5)
    chain = PreprocessingChain().fit(dh)
    assert chain.n_components_ == 3
    back = chain.inverse_transform(chain.transform(dh))
    assert back.shape == dh.shape
    np.testing.assert_allclose(back, dh, rtol=0, atol=1e-10 * np.abs(dh).max())
    # The components span the training data: bounds are attained.
    comps = chain.transform(dh)
    np.testing.assert_allclose(comps.min(axis=0), chain.pca_min_, rtol=1e-12)
    np.testing.assert_allclose(comps.max(axis=0), chain.pca_max_, rtol=1e-12)


def test_chain_drops_flagged_samples_on_inputs_and_outputs() -> None:
    dh, pos = simulate(400, 11, study=SPEC_STUDY)
    dh, pos = dh.copy(), pos.copy()
    dh[17, 3, 10] += 10.0  # a2 at one step 10 mm off: an input outlier
    pos[230, 5, 1] += 50.0  # an output outlier
    chain = PreprocessingChain().fit(dh, pos)
    mask = chain.inlier_mask(dh, pos)
    assert not mask[17] and not mask[230]
    assert chain.n_removed_ == int((~mask).sum())
    assert chain.n_fitted_ + chain.n_removed_ == 400
    # Outputs are only checked when given.
    assert chain.inlier_mask(dh)[230]
    # The scaler was fitted on the kept samples only.
    np.testing.assert_array_equal(chain.scaler_.center_, np.median(flatten(dh)[mask], axis=0))


def test_spec_data_keep_about_twenty_components() -> None:
    dh, pos = simulate(2000, 6, study=SPEC_STUDY)
    chain = PreprocessingChain().fit(dh, pos)
    assert 15 <= chain.n_components_ <= 25
    k = chain.n_components_
    assert chain.cumulative_variance_[k - 1] >= 0.95 > chain.cumulative_variance_[k - 2]
    # SPEC: the six lengths (repeated over ten rows) carry ~83 % of the scaled variance.
    assert 0.75 <= chain.cumulative_variance_[5] <= 0.9
    assert chain.transform(dh).shape == (2000, k)


@pytest.mark.parametrize("shape", [(400, 30), (40, 300)])
def test_a_truncated_pca_is_a_second_fits(shape: tuple[int, int]) -> None:
    """The chain fits one full SVD and keeps its first k components: every fitted attribute
    equals that of PCA(n_components=k).fit on the same data, and so do its transforms."""
    from sklearn.decomposition import PCA

    from app.learning.preprocessing import truncated_pca

    X = np.random.default_rng(shape[0]).normal(size=shape) @ np.diag(np.linspace(1, 3, shape[1]))
    full = PCA(svd_solver="full").fit(X)
    for k in (1, 7, min(shape)):
        ours, fitted = truncated_pca(full, k), PCA(n_components=k, svd_solver="full").fit(X)
        assert set(vars(ours)) == set(vars(fitted))
        for name, value in vars(fitted).items():
            np.testing.assert_array_equal(np.asarray(getattr(ours, name)), np.asarray(value), err_msg=name)
            if isinstance(value, np.ndarray):  # the same memory order: the same BLAS path in transform
                assert getattr(ours, name).flags["F_CONTIGUOUS"] == value.flags["F_CONTIGUOUS"], name
        np.testing.assert_array_equal(ours.transform(X), fitted.transform(X))
        np.testing.assert_array_equal(ours.inverse_transform(X[:, :k]), fitted.inverse_transform(X[:, :k]))
