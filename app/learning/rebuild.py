"""A fitted :class:`~app.learning.model.ATGPRegressor` rebuilt from what was saved of one: the
scikit-learn chain and regressors of a pickled bundle (:func:`estimator_from_parts`, which
``atgp migrate`` converts) or a data bundle's state (:func:`estimator_from_state`, what
``atgp export --sklearn`` writes). Either way its predictions are those of the saved model.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from sklearn.gaussian_process import GaussianProcessRegressor

from app.domain.study import Study
from app.learning.blas import single_threaded_blas
from app.learning.features import derive_structure
from app.learning.model import FALLBACK_FLOOR_MM, ATGPRegressor
from app.learning.preprocessing import PreprocessingChain
from app.learning.served import ServedSurrogate
from app.learning.sklearn_state import sklearn_chain, sklearn_gpr
from app.learning.state import from_state

__all__ = ["estimator_from_parts", "estimator_from_state"]


def estimator_from_parts(
    params: dict[str, Any],
    chain: PreprocessingChain,
    regressors: list[GaussianProcessRegressor],
    *,
    study: Study,
    fallback_std_mm: Any = None,
    rotation: ATGPRegressor | None = None,
) -> ATGPRegressor:
    """Rebuild a fitted estimator from its saved chain and regressors (a bundle's
    artifacts), its fallback std (the manifest's; default the floor) and, for a study with
    an orientation tolerance, its rotation model (rebuilt the same way)."""
    n = 3 * study.n_steps
    if len(regressors) != n or not all(isinstance(g, GaussianProcessRegressor) for g in regressors):
        raise ValueError(f"expected {n} fitted GaussianProcessRegressor objects")
    model = ATGPRegressor(chain=chain, study=study, **params)
    model.chain_ = chain
    if model.features != "pca":
        model.structure_ = derive_structure(model.features, chain, study, model.angle_squares, model.target)
    model.regressors_ = list(regressors)
    fallback = np.full(3, FALLBACK_FLOOR_MM) if fallback_std_mm is None else np.asarray(fallback_std_mm, float)
    if fallback.shape != (3,) or not np.all(np.isfinite(fallback)) or not np.all(fallback > 0):
        raise ValueError(f"fallback_std_mm must be 3 positive numbers, got {fallback_std_mm!r}")
    model.fallback_std_mm_ = fallback
    model.rotation_ = rotation
    with single_threaded_blas():
        model.compile_plan()
    return model


def estimator_from_state(
    params: dict[str, Any],
    doc: dict[str, Any],
    arrays: dict[str, NDArray[Any]],
    study: Study,
    fallback_std_mm: Any,
) -> ATGPRegressor:
    """The fitted estimator, scikit-learn objects and all, that a state describes: what
    ``atgp export --sklearn`` writes. Its predictions are the state's, bit for bit (it
    predicts through the same :class:`ServedSurrogate`, and the rbf kernel's through
    scikit-learn's regressors rebuilt from the same arrays)."""
    served = from_state(doc, arrays, study, fallback_std_mm)
    return _from_served(params, served, sklearn_chain(served.chain, study))


def _from_served(params: dict[str, Any], served: ServedSurrogate, chain: PreprocessingChain) -> ATGPRegressor:
    """The estimator of ``served`` with ``params``, and its rotation model on the same chain."""
    model = ATGPRegressor(chain=chain, study=served.study, **params)
    kinds = (model.features, model.kernel, model.prior, model.target)
    if kinds != (served.features, served.kernel, served.prior, served.target):
        raise ValueError("the manifest's model parameters are not those of the state")
    model.chain_ = chain
    if served.structure is not None:
        model.structure_ = served.structure
    assert served.regressors is not None
    model.regressors_ = [sklearn_gpr(gp) for gp in served.regressors]
    model.fallback_std_mm_ = served.fallback_std_mm
    model.rotation_ = None
    if served.rotation is not None:  # as fit_rotation made it: these settings, its features and target
        rotation = params | {"features": served.rotation.features, "target": served.rotation.target}
        model.rotation_ = _from_served(rotation, served.rotation, chain)
    model.plan_, model.served_ = served.plan, served
    return model
