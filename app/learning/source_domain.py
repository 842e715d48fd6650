"""The paper's physics-informed synthetic source domain (SPEC, pipeline step 3).

Points are drawn uniformly inside the bounding box of the target's principal components,
mapped back through inverse PCA and inverse robust scaling to DH matrices, and labelled
with a *simplified* forward kinematics: only theta1 is taken from the synthetic matrix,
every other parameter at its nominal (commanded) value, plus Gaussian noise. The labels
are therefore deliberately approximate: they carry the shape of the motion, not the
effect of the uncertain lengths.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from app.domain.study import Study, Target
from app.learning.preprocessing import PreprocessingChain

__all__ = ["simplified_forward_kinematics", "simplified_target", "synthetic_source"]


def simplified_target(dh: NDArray[np.floating], *, study: Study, target: Target) -> NDArray[np.float64]:
    """The target (positions or rotation vectors) with every parameter nominal except
    theta1: (n, T, C) → (n, T, 3)."""
    theta1 = study.columns.index("theta1")
    simple = np.broadcast_to(study.nominal_dh(), np.shape(dh)).copy()
    simple[..., theta1] = np.asarray(dh)[..., theta1]
    return study.target(target, simple)


def simplified_forward_kinematics(dh: NDArray[np.floating], *, study: Study) -> NDArray[np.float64]:
    """FK with every parameter nominal except theta1: (n, T, C) → (n, T, 3)."""
    return simplified_target(dh, study=study, target="position_mm")


def synthetic_source(
    chain: PreprocessingChain, n_samples: int, noise_std_mm: float, seed: int, *, study: Study
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``n_samples`` synthetic (dh, position_mm) pairs from a chain fitted on ``study``'s pool.

    Returns
    -------
    dh : ndarray of shape (n_samples, T, C)
    position_mm : ndarray of shape (n_samples, T, 3)
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
    components = rng.uniform(chain.pca_min_, chain.pca_max_, (n_samples, chain.n_components_))
    dh = chain.inverse_transform(components)
    position = simplified_forward_kinematics(dh, study=study) + rng.normal(
        0.0, noise_std_mm, (n_samples, *dh.shape[1:2], 3)
    )
    return dh, position
