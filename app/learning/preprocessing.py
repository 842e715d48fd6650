"""The paper's preprocessing chain as scikit-learn transformers.

Modified Z-score outlier removal (on inputs and outputs), robust scaling by median and
IQR, and PCA keeping a share of the variance. :class:`PreprocessingChain` fits all three
on DH matrices and is saved and loaded as one object.

A sample's T·C inputs are its (T, C) DH matrix flattened row-major, as in the paper (150 for SPEC's 10 × 15).
"""

from __future__ import annotations

from typing import Any, Self

import numpy as np
from numpy.typing import NDArray
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.decomposition import PCA
from sklearn.utils.validation import check_is_fitted

from app.learning.features import flatten

__all__ = ["ModifiedZScoreFilter", "PreprocessingChain", "RobustScaler", "flatten", "truncated_pca"]

_MAD_TO_Z = 0.6745  # the paper's constant: MAD of a standard normal ≈ 0.6745


def truncated_pca(full: PCA, k: int) -> PCA:
    """``PCA(n_components=k, svd_solver="full").fit(X)`` from ``full``, the same PCA of all
    components fitted on the same X: its first k, without a second SVD (what a long path's
    pool of thousands of columns costs most). scikit-learn's full solver truncates one SVD in
    exactly this way (``_fit_full``); ``tests/learning/test_preprocessing.py`` holds every
    fitted attribute equal to a second fit's."""
    out = PCA(n_components=k, svd_solver="full")
    out.n_features_in_ = full.n_features_in_
    out._fit_svd_solver = "full"
    out.mean_ = np.asarray(full.mean_, copy=True)
    ranks = len(full.explained_variance_)
    out.noise_variance_ = np.mean(full.explained_variance_[k:]) if k < ranks else 0.0
    out.n_samples_ = full.n_samples_
    out.n_components_ = k
    # asarray(copy=True) keeps each array's memory order, as scikit-learn's truncation does
    out.components_ = np.asarray(full.components_[:k], copy=True)
    out.explained_variance_ = np.asarray(full.explained_variance_[:k], copy=True)
    out.explained_variance_ratio_ = np.asarray(full.explained_variance_ratio_[:k], copy=True)
    out.singular_values_ = np.asarray(full.singular_values_[:k], copy=True)
    return out


class ModifiedZScoreFilter(BaseEstimator):  # type: ignore[misc]
    """Flags samples whose modified Z-score ``|0.6745 (x − median) / MAD|`` exceeds a threshold.

    Columns whose MAD is zero (constant in the fitted data) cannot flag anything.

    Parameters
    ----------
    threshold : float, default 3.5
    """

    def __init__(self, threshold: float = 3.5) -> None:
        self.threshold = threshold

    def fit(self, X: NDArray[np.floating], y: Any = None) -> Self:
        X = np.asarray(X, dtype=np.float64)
        self.median_ = np.median(X, axis=0)
        self.mad_ = np.median(np.abs(X - self.median_), axis=0)
        return self

    def zscore(self, X: NDArray[np.floating]) -> NDArray[np.float64]:
        """Modified Z-score per entry; 0 in columns with zero MAD."""
        check_is_fitted(self, "mad_")
        X = np.asarray(X, dtype=np.float64)
        safe = np.where(self.mad_ > 0, self.mad_, 1.0)
        z = _MAD_TO_Z * (X - self.median_) / safe
        return np.where(self.mad_ > 0, np.abs(z), 0.0)

    def inlier_mask(self, X: NDArray[np.floating]) -> NDArray[np.bool_]:
        """True for samples (rows) with no entry above the threshold."""
        return np.asarray(~(self.zscore(X) > self.threshold).any(axis=1))


class RobustScaler(TransformerMixin, BaseEstimator):  # type: ignore[misc]
    """``(x − median) / IQR`` per column; a zero IQR scales by 1."""

    def fit(self, X: NDArray[np.floating], y: Any = None) -> Self:
        X = np.asarray(X, dtype=np.float64)
        q25, self.center_, q75 = np.percentile(X, [25.0, 50.0, 75.0], axis=0)
        iqr = q75 - q25
        self.scale_ = np.where(iqr > 0, iqr, 1.0)
        return self

    def transform(self, X: NDArray[np.floating]) -> NDArray[np.float64]:
        check_is_fitted(self, "scale_")
        return np.asarray((np.asarray(X, dtype=np.float64) - self.center_) / self.scale_)

    def inverse_transform(self, X: NDArray[np.floating]) -> NDArray[np.float64]:
        check_is_fitted(self, "scale_")
        return np.asarray(np.asarray(X, dtype=np.float64) * self.scale_ + self.center_)


class PreprocessingChain(TransformerMixin, BaseEstimator):  # type: ignore[misc]
    """Outlier filter, robust scaler and PCA fitted on DH matrices (and, optionally, outputs).

    ``fit`` drops the samples the Z-score filter flags (on inputs, and on outputs when
    given), then fits the scaler and the PCA on the rest. ``transform`` maps DH matrices
    to principal components; :meth:`scale` stops after the scaler.

    Parameters
    ----------
    z_threshold : float, default 3.5
    variance_share : float, default 0.95
        Keep the fewest components whose cumulative explained variance reaches this share.
    """

    def __init__(self, z_threshold: float = 3.5, variance_share: float = 0.95) -> None:
        self.z_threshold = z_threshold
        self.variance_share = variance_share

    def fit(self, dh: NDArray[np.floating], position_mm: NDArray[np.floating] | None = None) -> Self:
        """Fit on ``dh`` of shape (n, T, C) and optional ``position_mm`` (n, T, 3)."""
        X = flatten(dh)
        self.input_shape_ = tuple(np.shape(dh)[1:])
        self.input_filter_ = ModifiedZScoreFilter(self.z_threshold).fit(X)
        keep = self.input_filter_.inlier_mask(X)
        self.output_filter_: ModifiedZScoreFilter | None = None
        if position_mm is not None:
            Y = flatten(position_mm)
            self.output_filter_ = ModifiedZScoreFilter(self.z_threshold).fit(Y)
            keep &= self.output_filter_.inlier_mask(Y)
        self.n_fitted_, self.n_removed_ = int(keep.sum()), int((~keep).sum())
        self.scaler_ = RobustScaler().fit(X[keep])
        scaled = self.scaler_.transform(X[keep])
        full = PCA(svd_solver="full").fit(scaled)
        self.cumulative_variance_ = np.cumsum(full.explained_variance_ratio_)
        k = int(np.searchsorted(self.cumulative_variance_, self.variance_share - 1e-12) + 1)
        self.pca_ = truncated_pca(full, min(k, scaled.shape[1], scaled.shape[0]))
        self.n_components_ = int(self.pca_.n_components_)
        components = self.pca_.transform(scaled)
        self.pca_min_, self.pca_max_ = components.min(axis=0), components.max(axis=0)
        return self

    def inlier_mask(
        self, dh: NDArray[np.floating], position_mm: NDArray[np.floating] | None = None
    ) -> NDArray[np.bool_]:
        """The fitted filters applied to new samples: True where no entry is an outlier."""
        check_is_fitted(self, "scaler_")
        keep = self.input_filter_.inlier_mask(flatten(dh))
        if position_mm is not None and self.output_filter_ is not None:
            keep &= self.output_filter_.inlier_mask(flatten(position_mm))
        return keep

    def scale(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Robust-scaled inputs, shape (n, T·C)."""
        check_is_fitted(self, "scaler_")
        return self.scaler_.transform(flatten(dh))

    def transform(self, dh: NDArray[np.floating]) -> NDArray[np.float64]:
        """Principal components, shape (n, n_components_)."""
        return np.asarray(self.pca_.transform(self.scale(dh)))

    def inverse_transform(self, components: NDArray[np.floating]) -> NDArray[np.float64]:
        """Principal components back to DH matrices, shape (n, T, C)."""
        check_is_fitted(self, "pca_")
        scaled = self.pca_.inverse_transform(np.asarray(components, dtype=np.float64))
        return self.scaler_.inverse_transform(scaled).reshape(-1, *self.input_shape_)
