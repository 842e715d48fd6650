"""A :class:`~app.learning.served.ServedSurrogate` as JSON and named arrays, and back, checked.

The JSON document (a bundle's ``surrogate.json``) holds the kinds, the scalars and the
names; the arrays (``surrogate.npz``, every member float64 or int64, read without
pickles) hold the numbers, under the names below. :func:`from_state` checks that the two
agree with each other and with the study, field by field, and raises :class:`StateError`
naming the member or field; nothing is built from a state that does not pass.

==========================  ===================================================
``chain.*``                 input_median, input_mad, center, scale (T·C); components
                            (k, T·C), mean (T·C), explained_variance, pca_min,
                            pca_max (k); cumulative_variance; output_median and
                            output_mad (3T) when the chain was fitted on outputs
``structure.*``             index (m,), center and scale (T, m), hessian (T, 3m, m)
                            for taylor features
``plan.*``                  w (T, 3, p), r (T, 3p, p), noise, y_mean, y_std (T, 3, 1)
``gp.<j>.*``                x_train (n, d), alpha, y_train (n,), chol (n, n),
                            noise_alpha (n,) or (), length_scale () or (d,),
                            mean_coef (1 + d,) for residual regressors
==========================  ===================================================

Linear-kernel surrogates are served from ``plan.*``; ``gp.*`` is what scikit-learn's
regressors hold: the rbf kernel's predict, and ``atgp export --sklearn`` for every kernel.

A study with an orientation tolerance has a second surrogate, of its rotation vectors, on
the same chain: the JSON's ``rotation`` object (``target``, ``features``, ``kernel``,
``prior``, ``fallback_std_deg``, ``structure``, ``plan``, ``regressors``) and the members
``rotation.structure.*``, ``rotation.plan.*`` and ``rotation.gp.<j>.*``, named and shaped
as above. It is there exactly when the study has an orientation tolerance; a state without
it is the same document as before there were rotations.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from app.domain.study import Study, Target
from app.errors import BadFile
from app.learning.features import Structure
from app.learning.served import FittedChain, KernelGP, LinearPlan, ServedSurrogate

__all__ = ["STATE_FORMAT", "StateError", "from_state", "to_state"]

STATE_FORMAT = 1
_FEATURES = ("pca", "kinematic", "taylor", "linear")
_CHAIN_VECTORS = ("input_median", "input_mad", "center", "scale", "mean")


class StateError(BadFile):
    """A surrogate state whose JSON and arrays do not describe one model; names the field."""


def to_state(model: ServedSurrogate) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
    """The JSON document and the arrays of ``model`` (see the module docs)."""
    c = model.chain
    arrays: dict[str, NDArray[Any]] = {f"chain.{k}": getattr(c, k) for k in _CHAIN_VECTORS}
    arrays |= {f"chain.{k}": getattr(c, k) for k in ("components", "explained_variance", "cumulative_variance", "pca_min", "pca_max")}
    if c.output_median is not None and c.output_mad is not None:
        arrays |= {"chain.output_median": c.output_median, "chain.output_mad": c.output_mad}
    doc: dict[str, Any] = {
        "format": STATE_FORMAT,
        "n_steps": model.study.n_steps,
        "columns": list(model.study.columns),
        "chain": {
            "whiten": c.whiten,
            "z_threshold": c.z_threshold,
            "variance_share": c.variance_share,
            "n_fitted": c.n_fitted,
            "n_removed": c.n_removed,
            "output_filter": c.output_median is not None,
        },
    }
    doc |= _regressors_state(model, "", arrays)
    if (rotation := model.rotation) is not None:
        if any(not np.array_equal(getattr(rotation.chain, k), getattr(c, k)) for k in (*_CHAIN_VECTORS, "components")):
            raise ValueError("the rotation surrogate is on another chain than the positions'")
        doc["rotation"] = {"target": rotation.target, "fallback_std_deg": rotation.fallback_std_mm.tolist()}
        doc["rotation"] |= _regressors_state(rotation, "rotation.", arrays)
    return doc, {k: np.asarray(v) for k, v in arrays.items()}


def _regressors_state(model: ServedSurrogate, prefix: str, arrays: dict[str, NDArray[Any]]) -> dict[str, Any]:
    """The JSON fields of ``model``'s kinds, structure, plan and regressors; their arrays
    go into ``arrays``, each name starting with ``prefix``."""
    doc: dict[str, Any] = {"features": model.features, "kernel": model.kernel, "prior": model.prior,
                           "structure": None, "plan": None, "regressors": []}  # fmt: skip
    if (s := model.structure) is not None:
        doc["structure"] = {"kind": s.kind, "inputs": list(s.inputs), "n_lengths": s.n_lengths,
                            "pairs": [list(p) for p in s.pairs], "hessian": s.hessian is not None}  # fmt: skip
        arrays |= {f"{prefix}structure.index": s.index.astype(np.int64), f"{prefix}structure.center": s.center,
                   f"{prefix}structure.scale": s.scale}  # fmt: skip
        if s.hessian is not None:
            arrays[f"{prefix}structure.hessian"] = s.hessian
    if (p := model.plan) is not None:
        doc["plan"] = {"p": p.p, "sigma0": p.sigma0}
        arrays |= {f"{prefix}plan.{k}": getattr(p, k) for k in ("w", "r", "noise", "y_mean", "y_std")}
    for j, gp in enumerate(model.regressors or []):
        scalars = {k: getattr(gp, k) for k in ("kernel", "constant", "sigma0", "noise", "y_mean", "y_std", "residual_scale")}
        doc["regressors"].append(scalars | {"residual": gp.mean_coef is not None})
        for k in ("x_train", "alpha", "chol", "y_train", "noise_alpha", "length_scale"):
            arrays[f"{prefix}gp.{j}.{k}"] = getattr(gp, k)
        if gp.mean_coef is not None:
            arrays[f"{prefix}gp.{j}.mean_coef"] = gp.mean_coef
    return doc


class _Reader:
    """Typed access to the state's fields and members, each failure a StateError naming it."""

    def __init__(
        self, doc: Mapping[str, Any], arrays: Mapping[str, NDArray[Any]], json_name: str, npz_name: str, prefix: str = ""
    ) -> None:
        self.doc, self.arrays, self.json_name, self.npz_name = doc, arrays, json_name, npz_name
        self.prefix = prefix  # of the nested surrogate's fields and members ("rotation.")

    def nested(self, name: str) -> _Reader:
        """The reader of the object field ``name`` and of the members named after it."""
        return _Reader(self.field(name, dict), self.arrays, self.json_name, self.npz_name, f"{self.prefix}{name}.")

    def field(self, path: str, kind: type | tuple[type, ...], within: Mapping[str, Any] | None = None) -> Any:
        node: Any = self.doc if within is None else within
        for part in path.split("."):
            if not isinstance(node, Mapping) or part not in node:
                raise StateError(f"{self.json_name}: field {self.prefix + path!r} is missing")
            node = node[part]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if not isinstance(node, kinds) or (isinstance(node, bool) and bool not in kinds):
            raise StateError(f"{self.json_name}: field {self.prefix + path!r} has the wrong type ({type(node).__name__})")
        return node

    def number(self, path: str, within: Mapping[str, Any] | None = None) -> float:
        value = float(self.field(path, (int, float), within))
        if not np.isfinite(value):
            raise StateError(f"{self.json_name}: field {self.prefix + path!r} is not finite")
        return value

    def member(self, key: str) -> NDArray[Any] | None:
        return self.arrays.get(self.prefix + key)

    def array(self, key: str, shape: tuple[int | None, ...], integer: bool = False) -> NDArray[Any]:
        key = self.prefix + key
        if key not in self.arrays:
            raise StateError(f"{self.npz_name}: member {key!r} is missing")
        arr = self.arrays[key]
        want = np.int64 if integer else np.float64
        if arr.dtype != want:
            raise StateError(f"{self.npz_name}: member {key!r} has dtype {arr.dtype}, expected {np.dtype(want)}")
        if len(arr.shape) != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=False)):
            shown = tuple("any" if s is None else s for s in shape)
            raise StateError(f"{self.npz_name}: member {key!r} has shape {arr.shape}, expected {shown} from {self.json_name}")
        if not integer and not np.isfinite(arr).all():
            raise StateError(f"{self.npz_name}: member {key!r} holds NaN or infinite values")
        return arr


def from_state(
    doc: Mapping[str, Any],
    arrays: Mapping[str, NDArray[Any]],
    study: Study,
    fallback_std_mm: Any,
    json_name: str = "surrogate.json",
    npz_name: str = "surrogate.npz",
) -> ServedSurrogate:
    """The surrogate a state describes for ``study``, or StateError naming what disagrees."""
    r = _Reader(doc, arrays, json_name, npz_name)
    if r.field("format", int) != STATE_FORMAT:
        raise StateError(f"{json_name}: field 'format' is {doc['format']}, this version reads {STATE_FORMAT}")
    steps, width = study.n_steps, study.n_columns
    if r.field("n_steps", int) != steps or r.field("columns", list) != list(study.columns):
        raise StateError(f"{json_name}: fields 'n_steps' and 'columns' are not those of study {study.name}")
    chain = _chain(r, steps * width, 3 * steps)
    if study.orientation and "rotation" not in doc:
        raise StateError(f"{json_name}: field 'rotation' is missing: study {study.name} has an orientation tolerance")
    if "rotation" in doc and not study.orientation:
        raise StateError(f"{json_name}: field 'rotation' is there, but study {study.name} has no orientation tolerance")
    rotation = None
    if study.orientation:
        nested = r.nested("rotation")
        if nested.field("target", str) != "rotvec_deg":
            raise StateError(f"{json_name}: field 'rotation.target' must be 'rotvec_deg'")
        fallback = nested.field("fallback_std_deg", list)
        rotation = _surrogate(nested, study, chain, "rotvec_deg", fallback, "rotation.fallback_std_deg")
    return _surrogate(r, study, chain, "position_mm", fallback_std_mm, "fallback_std_mm", rotation)


def _surrogate(
    r: _Reader,
    study: Study,
    chain: FittedChain,
    target: Target,
    fallback_std: Any,
    fallback_name: str,
    rotation: ServedSurrogate | None = None,
) -> ServedSurrogate:
    """The surrogate of ``target`` that ``r``'s fields and members describe, on ``chain``."""
    steps = study.n_steps
    features = r.field("features", str)
    kernel, prior = r.field("kernel", str), r.field("prior", str)
    if features not in _FEATURES or kernel not in ("linear", "rbf") or prior not in ("none", "dh"):
        names = ", ".join(repr(r.prefix + f) for f in ("features", "kernel", "prior"))
        raise StateError(f"{r.json_name}: fields {names} hold {features!r}, {kernel!r}, {prior!r}")
    structure = None if features == "pca" else _structure(r, study, features)
    plan = _plan(r, steps, chain, structure) if kernel == "linear" else None
    regressors = _regressors(r, 3 * steps, chain, structure, kernel)
    numbers = list(fallback_std) if isinstance(fallback_std, list | tuple | np.ndarray) else []
    if len(numbers) != 3 or not all(isinstance(v, int | float | np.floating) and not isinstance(v, bool) for v in numbers):
        raise StateError(f"{fallback_name} must be 3 positive numbers, got {fallback_std!r}")
    fallback = np.asarray(numbers, dtype=np.float64)
    if not np.all(np.isfinite(fallback)) or not np.all(fallback > 0):
        raise StateError(f"{fallback_name} must be 3 positive numbers, got {fallback_std!r}")
    return ServedSurrogate(study=study, features=features, kernel=kernel, prior=prior, chain=chain, structure=structure,
                           plan=plan, regressors=regressors, fallback_std_mm=fallback, target=target,
                           rotation=rotation)  # fmt: skip


def _chain(r: _Reader, width: int, outputs: int) -> FittedChain:
    vectors = {k: r.array(f"chain.{k}", (width,)) for k in _CHAIN_VECTORS}
    components = r.array("chain.components", (None, width))
    k = components.shape[0]
    per_component = {key: r.array(f"chain.{key}", (k,)) for key in ("explained_variance", "pca_min", "pca_max")}
    output = r.field("chain.output_filter", bool)
    return FittedChain(
        **vectors,
        output_median=r.array("chain.output_median", (outputs,)) if output else None,
        output_mad=r.array("chain.output_mad", (outputs,)) if output else None,
        components=components,
        **per_component,
        cumulative_variance=r.array("chain.cumulative_variance", (None,)),
        whiten=r.field("chain.whiten", bool),
        z_threshold=r.number("chain.z_threshold"),
        variance_share=r.number("chain.variance_share"),
        n_fitted=r.field("chain.n_fitted", int),
        n_removed=r.field("chain.n_removed", int),
    )


def _structure(r: _Reader, study: Study, features: str) -> Structure:
    kind = r.field("structure.kind", str)
    inputs = r.field("structure.inputs", list)
    if kind != features or not all(isinstance(c, str) and c in study.columns for c in inputs):
        raise StateError(f"{r.json_name}: field '{r.prefix}structure' does not describe {features} features of study {study.name}")
    m, steps = len(inputs), study.n_steps
    index = r.array("structure.index", (m,), integer=True)
    if [study.columns[i] if 0 <= i < study.n_columns else None for i in index.tolist()] != inputs:
        raise StateError(f"{r.npz_name}: member '{r.prefix}structure.index' does not name the inputs of {r.json_name}")
    n_lengths = r.field("structure.n_lengths", int)
    n_angles = m - n_lengths
    pairs = r.field("structure.pairs", list)
    if not 0 <= n_lengths <= m or not all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(i, int) and 0 <= i < n_angles for i in p) for p in pairs
    ):
        raise StateError(f"{r.json_name}: fields '{r.prefix}structure.n_lengths' and '{r.prefix}structure.pairs' do not fit its inputs")
    hessian = r.array("structure.hessian", (steps, 3 * m, m)) if r.field("structure.hessian", bool) else None
    if (hessian is None) == (kind == "taylor"):
        raise StateError(f"{r.json_name}: field '{r.prefix}structure.hessian' must be true exactly for taylor features")
    return Structure(kind, study.columns, steps, tuple(inputs), np.asarray(index, dtype=np.intp), n_lengths,
                     r.array("structure.center", (steps, m)), r.array("structure.scale", (steps, m)),
                     tuple((int(i), int(j)) for i, j in pairs), hessian)  # fmt: skip


def _plan(r: _Reader, steps: int, chain: FittedChain, structure: Structure | None) -> LinearPlan:
    p = r.field("plan.p", int)
    expected = 1 + (chain.n_components if structure is None else structure.n_features)
    if p != expected:
        raise StateError(f"{r.json_name}: field '{r.prefix}plan.p' is {p}, the features give {expected}")
    return LinearPlan(
        p=p,
        sigma0=r.number("plan.sigma0"),
        w=r.array("plan.w", (steps, 3, p)),
        r=r.array("plan.r", (steps, 3 * p, p)),
        noise=r.array("plan.noise", (steps, 3, 1)),
        y_mean=r.array("plan.y_mean", (steps, 3, 1)),
        y_std=r.array("plan.y_std", (steps, 3, 1)),
    )


def _regressors(
    r: _Reader, n_outputs: int, chain: FittedChain, structure: Structure | None, kernel: str
) -> list[KernelGP]:
    listed = r.field("regressors", list)
    if len(listed) != n_outputs:
        raise StateError(f"{r.json_name}: field '{r.prefix}regressors' lists {len(listed)} regressors, the study has {n_outputs} outputs")
    d = chain.n_components if structure is None else structure.n_features
    return [_regressor(r, j, cast(Mapping[str, Any], entry), d, kernel) for j, entry in enumerate(listed)]


def _regressor(r: _Reader, j: int, entry: Mapping[str, Any], d: int, kernel: str) -> KernelGP:
    if not isinstance(entry, Mapping) or entry.get("kernel") != kernel:
        raise StateError(f"{r.json_name}: field '{r.prefix}regressors[{j}]' is not an object of kernel {kernel!r}")
    key = f"gp.{j}"
    x_train = r.array(f"{key}.x_train", (None, d))
    n = x_train.shape[0]
    residual = r.field("residual", bool, entry)
    length_scale = r.member(f"{key}.length_scale")
    scale_shape: tuple[int | None, ...] = () if length_scale is None or length_scale.ndim == 0 else (d,)
    noise_alpha = r.member(f"{key}.noise_alpha")
    return KernelGP(
        kernel=r.field("kernel", str, entry),
        x_train=x_train,
        alpha=r.array(f"{key}.alpha", (n,)),
        chol=r.array(f"{key}.chol", (n, n)),
        y_train=r.array(f"{key}.y_train", (n,)),
        noise_alpha=r.array(f"{key}.noise_alpha", () if noise_alpha is None or noise_alpha.ndim == 0 else (n,)),
        constant=r.number("constant", entry),
        length_scale=r.array(f"{key}.length_scale", scale_shape),
        sigma0=r.number("sigma0", entry),
        noise=r.number("noise", entry),
        y_mean=r.number("y_mean", entry),
        y_std=r.number("y_std", entry),
        mean_coef=r.array(f"{key}.mean_coef", (1 + d,)) if residual else None,
        residual_scale=r.number("residual_scale", entry),
    )
