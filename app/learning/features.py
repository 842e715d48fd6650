"""Which inputs can move which output, and the per-step features built from them.

A :class:`Structure` is derived, never written down: from the fitted preprocessing chain
(which DH entries vary in the candidate pool, their medians and IQRs) and the study's DH
model (which of those can move the end-effector at each step, and how curved the map is
there). Regressor ``(t, axis)`` then sees only step ``t``'s row of those inputs,
robust-scaled, and features of them:

``kinematic``
    the inputs, every length × angle product (the FK is affine in the lengths, with
    coefficients that move with the angles), and the second-order angle terms
    ``angle_squares`` asks for: ``largest`` (the one whose coefficient in the DH model's
    Taylor expansion, in scaled units, is largest), ``all`` (every square and cross
    product) or ``none``. Its size grows as lengths × angles.
``linear``
    the inputs alone, all that vary in the pool (none pruned by the DH model: a real arm
    may depend on what its DH model ignores). For the discrepancy between measurements
    and the DH model (``prior: dh``), which is nearly affine over the spreads.
``taylor``
    the inputs and, per axis, the DH model's own second-order form at the pool's median,
    ``q_k = ½ δᵀ H_k δ`` (δ the scaled inputs), whose weights are learned with the rest:
    the labels fit the first-order terms, the physics supplies the shape of the
    second-order ones. Its size is inputs + 3, whatever the arm.

Physics enters only through derivatives of the DH model at the pool's median, by central
differences of the exact FK one IQR apart (exact for the lengths, ~1e-7 relative for the
angles, whose IQRs are hundredths of a degree).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from app.domain.study import Study, Target

if TYPE_CHECKING:  # the chain is scikit-learn's; a served surrogate imports this module without it
    from app.learning.preprocessing import PreprocessingChain

__all__ = ["MIN_DOF", "AngleSquares", "Structure", "choose_features", "derive_structure", "flatten"]

AngleSquares = Literal["none", "largest", "all"]
StructureKind = Literal["kinematic", "taylor", "linear"]

# An input "moves" an output when one IQR of it moves the position, to first or second
# order, by more than this (mm): far below any tolerance, far above FK rounding (~1e-13).
_MOVES_MM = 1e-9
_STACKED = 8  # up to this many trajectories, a design's taylor forms are one stacked product


def flatten(x: NDArray[np.floating]) -> NDArray[np.float64]:
    """(n, T, C) or (n, T, 3) → (n, T·C) or (n, 3T), row-major (the paper's features)."""
    arr: NDArray[np.float64] = np.asarray(x, dtype=np.float64)
    flat: NDArray[np.float64] = arr.reshape(len(arr), math.prod(arr.shape[1:]))  # also for n = 0
    return flat


def study_rows(dh: NDArray[np.floating], study: Study) -> NDArray[np.float64]:
    """``dh`` flattened to one row per trajectory, or ValueError if it is not the study's (T, C)."""
    flat = flatten(dh)
    width = study.n_steps * study.n_columns
    if flat.shape[1:] != (width,):
        raise ValueError(f"expected {study.n_steps} x {study.n_columns} DH matrices, got {flat.shape[1]} values each")
    return flat


@dataclass(frozen=True, eq=False)
class Structure:
    """The inputs of every step's regressors and how their features are built.

    ``index`` holds the inputs' column numbers within a row (lengths first, then angles,
    each in the order a, d, alpha, theta by joint); ``center`` and ``scale`` (T, m) their
    medians and IQRs per step; ``pairs`` the kinematic second-order angle terms as pairs
    of angle positions; ``hessian`` (T, 3m, m) the taylor forms, already halved and
    normalised so that each ``q_k`` is O(1) over the pool.
    """

    kind: StructureKind
    columns: tuple[str, ...]  # the DH matrix's columns
    n_steps: int
    inputs: tuple[str, ...]
    index: NDArray[np.intp]
    n_lengths: int
    center: NDArray[np.float64]
    scale: NDArray[np.float64]
    pairs: tuple[tuple[int, int], ...] = ()
    hessian: NDArray[np.float64] | None = None

    @property
    def n_inputs(self) -> int:
        return len(self.inputs)

    @property
    def n_angles(self) -> int:
        return self.n_inputs - self.n_lengths

    @property
    def n_features(self) -> int:
        """Features per regressor, without the bias term."""
        m, lengths, angles = self.n_inputs, self.n_lengths, self.n_angles
        if self.kind == "taylor":
            return m + 3
        if self.kind == "linear":
            return m
        return m + lengths * angles + len(self.pairs)

    @cached_property
    def flat_index(self) -> NDArray[np.intp]:
        """(T, m) indices of step t's inputs in a flattened (T·C) DH matrix (built once: a
        single trajectory's design costs a few µs, and this was one of its larger parts)."""
        width = len(self.columns)
        return np.asarray(np.arange(self.n_steps)[:, None] * width + self.index[None, :], dtype=np.intp)

    def feature_names(self) -> list[str]:
        lengths, angles = self.inputs[: self.n_lengths], self.inputs[self.n_lengths :]
        names = list(self.inputs)
        if self.kind == "taylor":
            return [*names, "q_x", "q_y", "q_z"]
        if self.kind == "linear":
            return names
        names += [f"{a}*{b}" for a in lengths for b in angles]
        names += [f"{angles[i]}*{angles[j]}" for i, j in self.pairs]
        return names

    def describe(self) -> dict[str, Any]:
        """What a manifest records: plain JSON."""
        return {"kind": self.kind, "inputs": list(self.inputs), "features": self.feature_names()}

    # -- features -------------------------------------------------------------------------
    def row_features(self, flat: NDArray[np.float64]) -> NDArray[np.float64]:
        """Row-major features (n, T, n_features) from flattened DH matrices (n, T·C)."""
        scaled = (flat[:, self.flat_index] - self.center) / self.scale
        lengths, angles = scaled[..., : self.n_lengths], scaled[..., self.n_lengths :]
        if self.kind == "linear":
            return np.asarray(scaled)
        if self.kind == "taylor":
            return np.concatenate([scaled, self._forms_row(scaled)], axis=-1)
        products = (lengths[..., :, None] * angles[..., None, :]).reshape(*lengths.shape[:-1], -1)
        parts = [lengths, angles, products]
        parts += [(angles[..., i] * angles[..., j])[..., None] for i, j in self.pairs]
        return np.concatenate(parts, axis=-1)

    def _forms_row(self, scaled: NDArray[np.float64]) -> NDArray[np.float64]:
        assert self.hessian is not None
        m = self.n_inputs
        h = self.hessian.reshape(self.n_steps, 3, m, m)
        return np.asarray(np.einsum("nti,tkij,ntj->ntk", scaled, h, scaled))

    def design(self, flat: NDArray[np.float64], sigma0: float, steps: slice | None = None) -> NDArray[np.float64]:
        """Feature-major designs Ψᵀ = [σ0; features] of shape (S, 1 + n_features, k), of the
        ``steps`` (default all T).

        The same element-wise arithmetic as :meth:`row_features`, laid out so that every
        feature is one contiguous vector of the k trajectories. A few trajectories' taylor
        forms (k ≤ :data:`_STACKED`, the single request) are one stacked product over the
        steps instead of a Python loop over them, whatever T is.
        """
        steps = steps or slice(0, self.n_steps)
        k, m, n_len = len(flat), self.n_inputs, self.n_lengths
        index, center, scale = self.flat_index[steps], self.center[steps], self.scale[steps]
        n_steps = len(index)
        psi = np.empty((n_steps, 1 + self.n_features, k))
        psi[:, 0] = sigma0
        base = psi[:, 1 : 1 + m]
        np.subtract(flat[:, index.ravel()].T.reshape(n_steps, m, k), center[..., None], out=base)
        np.divide(base, scale[..., None], out=base)
        if self.kind == "linear":
            return psi
        if self.kind == "taylor":
            assert self.hessian is not None
            hessian = self.hessian[steps]
            if k <= _STACKED:
                forms_all = np.matmul(hessian, base).reshape(n_steps, 3, m, k)
                np.einsum("takj,tkj->taj", forms_all, base, out=psi[:, 1 + m :])
                return psi
            forms = np.empty((3 * m, k))
            for t in range(n_steps):
                np.matmul(hessian[t], base[t], out=forms)
                np.einsum("akj,kj->aj", forms.reshape(3, m, k), base[t], out=psi[t, 1 + m :])
            return psi
        lengths, angles = base[:, :n_len], base[:, n_len:]
        row = 1 + m
        width = n_len * self.n_angles
        if width:  # none where no length moves the output (the rotation vectors)
            np.multiply(lengths[:, :, None], angles[:, None], out=psi[:, row : row + width].reshape(n_steps, n_len, -1, k))
        row += width
        for i, j in self.pairs:
            np.multiply(angles[:, i], angles[:, j], out=psi[:, row])
            row += 1
        return psi


# --- derivation ------------------------------------------------------------------------------


def _derivatives(
    study: Study, center: NDArray[np.float64], scale: NDArray[np.float64], index: list[int], target: Target
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Jacobian (T, 3, m) and Hessian (T, 3, m, m) of the DH model in scaled units at ``center``.

    ``center`` is the (T, C) median matrix; one unit of input i is ``scale[t, i]``.
    """
    m, steps = len(index), study.n_steps
    pairs = [(i, j) for i in range(m) for j in range(i, m)]
    signs = ((1, 1), (1, -1), (-1, 1), (-1, -1))
    rows = np.repeat(center[None], 1 + 2 * m + 4 * len(pairs), axis=0)  # (R, T, C)
    r = 1
    for i in range(m):
        for sign in (1, -1):
            rows[r, :, index[i]] += sign * scale[:, i]
            r += 1
    for i, j in pairs:
        for a, b in signs:
            rows[r, :, index[i]] += a * scale[:, i]
            rows[r, :, index[j]] += b * scale[:, j]
            r += 1
    f = study.target(target, rows)  # (R, T, 3)
    f0, single, double = f[0], f[1 : 1 + 2 * m].reshape(m, 2, steps, 3), f[1 + 2 * m :].reshape(-1, 4, steps, 3)
    jac = ((single[:, 0] - single[:, 1]) / 2).transpose(1, 2, 0)  # (T, 3, m)
    hess = np.empty((steps, 3, m, m))
    for p, (i, j) in enumerate(pairs):
        if i == j:
            value = single[i, 0] - 2 * f0 + single[i, 1]
        else:
            value = (double[p, 0] - double[p, 1] - double[p, 2] + double[p, 3]) / 4
        hess[:, :, i, j] = hess[:, :, j, i] = value
    return jac, hess


def _candidate_inputs(chain: PreprocessingChain, study: Study) -> list[int]:
    """Columns that vary in the pool, lengths first then angles, each in the sampler's draw
    order (a, d, alpha, theta, origins, tool, by joint)."""
    varying = np.asarray((chain.input_filter_.mad_ > 0).reshape(study.n_steps, study.n_columns).any(axis=0), dtype=bool)
    picked = [j for j, v in enumerate(varying) if v]
    return sorted(picked, key=lambda j: (study.column_info[j].angle, study.column_info[j].draw_key))


def derive_structure(
    kind: StructureKind,
    chain: PreprocessingChain,
    study: Study,
    angle_squares: AngleSquares = "none",
    target: Target = "position_mm",
) -> Structure:
    """The structure of ``kind`` for a chain fitted on a pool of ``study``'s DH matrices,
    for the outputs ``target`` (the positions, or the rotation vectors: the inputs that move
    the orientation are the angles)."""
    steps, width = study.n_steps, study.n_columns
    candidates = _candidate_inputs(chain, study)
    median = chain.scaler_.center_.reshape(steps, width)
    iqr = chain.scaler_.scale_.reshape(steps, width)
    jac, hess = _derivatives(study, median, iqr[:, candidates], candidates, target)
    moves = (np.abs(jac).max(axis=(0, 1)) > _MOVES_MM) | (np.abs(hess).max(axis=(0, 1, 2)) > _MOVES_MM)
    keep = [k for k, m in enumerate(moves) if m or kind == "linear"]
    index = [candidates[k] for k in keep]
    jac, hess = jac[:, :, keep], hess[:, :, keep][:, :, :, keep]
    names = tuple(study.columns[i] for i in index)
    n_lengths = sum(1 for i in index if not study.column_info[i].angle)
    center, scale = median[:, index], iqr[:, index]
    if kind == "taylor":
        m = len(index)
        norm = 0.5 * np.sqrt(np.sum(hess * hess, axis=(2, 3)))  # (T, 3): typical |q| at unit inputs
        forms = 0.5 * hess / np.where(norm > 0, norm, 1.0)[..., None, None]
        return Structure(kind, study.columns, steps, names, np.array(index, dtype=np.intp), n_lengths,
                         center, scale, hessian=np.ascontiguousarray(forms.reshape(steps, 3 * m, m)))  # fmt: skip
    n_angles = len(index) - n_lengths
    all_pairs = [(i, i) for i in range(n_angles)] + [(i, j) for i in range(n_angles) for j in range(i + 1, n_angles)]
    if angle_squares == "all":
        pairs = all_pairs
    elif angle_squares == "largest" and all_pairs:
        # the Taylor coefficient of each term: ½ H_ii for a square, H_ij for a product
        size = [np.abs(hess[:, :, n_lengths + i, n_lengths + j]).max() * (0.5 if i == j else 1.0) for i, j in all_pairs]
        pairs = [all_pairs[int(np.argmax(size))]]
    else:
        pairs = []
    return Structure(kind, study.columns, steps, names, np.array(index, dtype=np.intp), n_lengths, center, scale,
                     tuple(pairs))  # fmt: skip


# Residual degrees of freedom for a usable noise estimate and Student-t interval
# (t_0.975,8 = 2.31 against 1.96; the residual std within [0.52, 1.45] of the truth with
# 95 % probability). The kinematic basis is chosen only while it leaves this many in the
# label budget (beyond that its length × angle products outgrow what the labels can
# identify, and the taylor basis, inputs + 3 whatever the arm, takes over), and the
# taylor regressors estimate their residual once they have this many.
MIN_DOF = 8


def choose_features(
    chain: PreprocessingChain,
    study: Study,
    angle_squares: AngleSquares,
    max_labels: int,
    target: Target = "position_mm",
) -> StructureKind:
    """``auto``: kinematic if its coefficients (bias included) fit ``max_labels − 8``, else taylor."""
    size = 1 + derive_structure("kinematic", chain, study, angle_squares, target).n_features
    return "kinematic" if size <= max_labels - MIN_DOF else "taylor"
